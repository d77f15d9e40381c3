//! The one error type of the simulator: every variant names the file it was writing.

use std::path::PathBuf;

/// What went wrong writing a sample recording.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Creating or writing a file or folder.
    #[error("{}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },

    /// Encoding one part of a file (Parquet, JSON, zip, MCAP, JPEG XL).
    #[error("{}: {what}", path.display())]
    Encode {
        /// The file being written.
        path: PathBuf,
        /// What was being encoded.
        what: &'static str,
        /// The encoder's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },

    /// Encoding a video stream.
    #[error("{}: video stream {stream}", path.display())]
    Video {
        /// The video file.
        path: PathBuf,
        /// The LeRobot feature of the stream.
        stream: &'static str,
        /// The encoder's error.
        #[source]
        source: Box<touchline_video::VideoError>,
    },
}

/// The simulator's result.
pub type Result<T, E = SimError> = std::result::Result<T, E>;

impl SimError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn encode(
        path: impl Into<PathBuf>,
        what: &'static str,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        SimError::Encode {
            path: path.into(),
            what,
            source: source.into(),
        }
    }
}
