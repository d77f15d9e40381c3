//! The Rust client of the touchline service, and the wire types it shares with the server.
//! A training job streams pair batches (`POST /v1/batches`, decoded as Arrow record batches as
//! they arrive); a collector uploads a recording, whole or resumably, and waits for its ingest
//! job; a curator asks for an export ([`ExportRequest`]) and downloads its tar. The server
//! (`touchline-api`) parses the same [`BatchRequest`] and answers the same [`JobRow`],
//! [`UploadAccepted`] and [`ExportRow`], so the two cannot drift apart.
//!
//! ```no_run
//! # async fn run() -> touchline_client::Result<()> {
//! use futures::StreamExt as _;
//! use touchline_client::{BatchRequest, Client, Cursor};
//!
//! let client = Client::new("http://127.0.0.1:8080", "reader-token")?;
//! let request = BatchRequest { cursor: Cursor { epoch: 0, ..Cursor::default() }, ..Default::default() };
//! let mut batches = client.batches(&request).await?;
//! while let Some(batch) = batches.next().await {
//!     println!("{} pairs", batch?.num_rows());
//! }
//! # Ok(()) }
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod client;
mod error;
mod wire;

pub use client::{Client, UploadOptions};
pub use error::{ClientError, Result};
pub use wire::{
    ARROW_STREAM, BatchRequest, Cursor, ExportEncode, ExportFormat, ExportImageSize, ExportRequest, ExportRow,
    ExportState, JobRow, JobState, UploadAccepted, UploadRow, UploadState,
};
