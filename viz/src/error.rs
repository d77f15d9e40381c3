//! The one error type of the viz crate.

use std::path::PathBuf;

/// What can go wrong while building a recording or a page; each names what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// Reading the store failed.
    #[error(transparent)]
    Store(#[from] touchline_store::StoreError),

    /// A stored table did not hold what its schema promises.
    #[error("table {table}, episode {episode}: column {column}: expected {expected}")]
    Column {
        /// The table.
        table: String,
        /// The episode.
        episode: String,
        /// The column.
        column: &'static str,
        /// What was expected.
        expected: &'static str,
    },

    /// Computing the quality metrics failed.
    #[error(transparent)]
    Transform(#[from] touchline_transforms::TransformError),

    /// Aggregating the metrics failed.
    #[error("quality aggregate: {0}")]
    Analytics(String),

    /// The Rerun SDK refused to open or write the recording.
    #[error("rerun recording {target}: {reason}")]
    Rerun {
        /// The file or address.
        target: String,
        /// Why, in words.
        reason: String,
    },

    /// An image could not be encoded for the recording.
    #[error("episode {episode}, stream {stream}, frame {frame}: encoding the image: {reason}")]
    Image {
        /// The episode.
        episode: String,
        /// The media stream.
        stream: String,
        /// The frame index.
        frame: u32,
        /// Why, in words.
        reason: String,
    },

    /// A file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },

    /// The reader of a streamed recording went away (its bytes could no longer be handed
    /// out); the rest was not written.
    #[error("the reader of the recording went away; the rest was not written")]
    ReaderGone,

    /// Nothing matched the selection.
    #[error("no episode of version {version} matches {selection}")]
    NothingSelected {
        /// The store version.
        version: u64,
        /// The selection, in words.
        selection: String,
    },
}

impl VizError {
    pub(crate) fn rerun(target: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        VizError::Rerun {
            target: target.into(),
            reason: reason.to_string(),
        }
    }
}

impl From<re_sdk::RecordingStreamError> for VizError {
    fn from(e: re_sdk::RecordingStreamError) -> Self {
        VizError::rerun("the recording stream", e)
    }
}

/// The viz crate's result.
pub type Result<T> = std::result::Result<T, VizError>;
