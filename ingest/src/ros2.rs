//! ROS 2 message decoding from the schema text carried in the recording.

pub mod cdr;
pub mod msgdef;

pub use cdr::{CdrError, Value, decode, from_json};
pub use msgdef::{MessageSet, MsgDefError, parse};
