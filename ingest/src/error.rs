//! The one error type of ingest: every variant names the file and what was expected.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{}: not a valid MCAP file at byte {offset}: {reason}", path.display())]
    Mcap { path: PathBuf, offset: u64, reason: String },

    #[error("{}: topic {topic}: unsupported message encoding `{encoding}` (touchline reads cdr with ros2msg schemas, and json)", path.display())]
    UnsupportedEncoding {
        path: PathBuf,
        topic: String,
        encoding: String,
    },

    #[error("{}: topic {topic}, message {index}", path.display())]
    Decode {
        path: PathBuf,
        topic: String,
        index: usize,
        #[source]
        source: crate::mcap_file::DecodeError,
    },

    /// Compressed or encoded bytes (a Blosc or zstd chunk, an image) that did not decode.
    #[error("{}: {what}", path.display())]
    Codec {
        path: PathBuf,
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },

    #[error("{}: no {what} found (looked for {expected}); available: {available}", path.display())]
    Missing {
        path: PathBuf,
        what: &'static str,
        expected: String,
        available: String,
    },

    #[error("{}: field {field}: expected {expected}, got {got}", path.display())]
    Field {
        path: PathBuf,
        field: String,
        expected: String,
        got: String,
    },

    #[error("{}: episode {episode} has no frames", path.display())]
    EmptyEpisode { path: PathBuf, episode: String },

    #[error("{}: not a {expected} recording: {reason}", path.display())]
    WrongSystem {
        path: PathBuf,
        expected: &'static str,
        reason: String,
    },

    #[error("{}: cannot tell which collection system wrote this (expected a LeRobot folder with meta/info.json, a UMI replay buffer .zarr/.zarr.zip or camera_trajectory.csv, or ROS 2 .mcap bags)", path.display())]
    UnknownSource { path: PathBuf },

    #[error("{}: archive entry `{entry}` escapes the archive (absolute or `..` path)", path.display())]
    UnsafeArchivePath { path: PathBuf, entry: String },

    /// A video stream that cannot be read (the video error names the file).
    #[error("video stream {stream}")]
    Video {
        stream: String,
        #[source]
        source: Box<touchline_video::VideoError>,
    },

    #[error("{}: image {what}: {reason}", path.display())]
    Image {
        path: PathBuf,
        what: String,
        reason: String,
    },

    #[error("{}: {context}: {reason}", path.display())]
    Format {
        path: PathBuf,
        context: String,
        reason: String,
    },

    #[error("{}", path.display())]
    Transform {
        path: PathBuf,
        #[source]
        source: touchline_transforms::TransformError,
    },

    /// The blocking task that read the recording stopped without an answer (it panicked or
    /// the runtime shut down).
    #[error("{}: the reader task stopped", path.display())]
    Worker {
        path: PathBuf,
        #[source]
        source: tokio::task::JoinError,
    },

    #[error(transparent)]
    Store(#[from] touchline_store::StoreError),
}

pub type Result<T, E = IngestError> = std::result::Result<T, E>;

impl IngestError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        IngestError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn field(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        expected: impl Into<String>,
        got: impl Into<String>,
    ) -> Self {
        IngestError::Field {
            path: path.into(),
            field: field.into(),
            expected: expected.into(),
            got: got.into(),
        }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, context: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        IngestError::Format {
            path: path.into(),
            context: context.into(),
            reason: reason.to_string(),
        }
    }

    pub(crate) fn codec(
        path: impl Into<PathBuf>,
        what: impl Into<String>,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        IngestError::Codec {
            path: path.into(),
            what: what.into(),
            source: source.into(),
        }
    }

    pub(crate) fn video(stream: impl Into<String>, source: touchline_video::VideoError) -> Self {
        IngestError::Video {
            stream: stream.into(),
            source: Box::new(source),
        }
    }

    pub(crate) fn transform(path: impl Into<PathBuf>, source: touchline_transforms::TransformError) -> Self {
        IngestError::Transform {
            path: path.into(),
            source,
        }
    }
}
