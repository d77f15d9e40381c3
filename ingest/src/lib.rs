//! Ingest of touchline: readers of the three collection systems' recordings.

mod error;
pub mod mcap_file;
pub mod ros2;

pub use error::{IngestError, Result};
