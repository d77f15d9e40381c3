//! The one error type of touchline-video: every variant names the file.

use std::path::PathBuf;

/// What can go wrong reading, decoding or encoding a video; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// Reading the video file failed.
    #[error("{}", path.display())]
    Io {
        /// The file or object concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// Not a readable MP4: `reason`.
    #[error("{}: not a readable MP4: {reason}", path.display())]
    Container {
        /// The file or object concerned.
        path: PathBuf,
        /// Why, in words.
        reason: String,
    },

    /// No video track (tracks: `tracks`).
    #[error("{}: no video track (tracks: {tracks})", path.display())]
    NoVideoTrack {
        /// The file or object concerned.
        path: PathBuf,
        /// Tracks.
        tracks: String,
    },

    #[error(
        "{}: the video is {codec}, which touchline decodes through FFmpeg, and `{binary}` cannot be run ({reason}); install FFmpeg (Debian/Ubuntu: apt-get install ffmpeg; macOS: brew install ffmpeg) or set `[ingest.tacumi] ffmpeg` in touchline.toml to its path",
        path.display()
    )]
    /// Ffmpeg missing.
    FfmpegMissing {
        /// The file or object concerned.
        path: PathBuf,
        /// The codec.
        codec: String,
        /// Binary.
        binary: String,
        /// Why, in words.
        reason: String,
    },

    /// Ffmpeg: `reason`.
    #[error("{}: ffmpeg: {reason}", path.display())]
    Ffmpeg {
        /// The file or object concerned.
        path: PathBuf,
        /// Why, in words.
        reason: String,
    },

    /// `what`: expected `expected`, got `got`.
    #[error("{}: {what}: expected {expected}, got {got}", path.display())]
    Unsupported {
        /// The file or object concerned.
        path: PathBuf,
        /// What was being read or written.
        what: String,
        /// What was expected.
        expected: String,
        /// What was found.
        got: String,
    },

    /// Sample `sample` (byte `offset`): `reason`.
    #[error("{}: sample {sample} (byte {offset}): {reason}", path.display())]
    Sample {
        /// The file or object concerned.
        path: PathBuf,
        /// The sample index.
        sample: usize,
        /// The byte offset.
        offset: u64,
        /// Why, in words.
        reason: String,
    },

    /// AV1 decoder: `reason`.
    #[error("{}: AV1 decoder: {reason}", path.display())]
    Decode {
        /// The file or object concerned.
        path: PathBuf,
        /// Why, in words.
        reason: String,
    },

    #[error(
        "{}: no frame at {requested:.6} s (nearest {nearest}; tolerance {tolerance_s} s; the video holds {frames} frames over {duration_s:.3} s)",
        path.display()
    )]
    /// A requested frame time has no frame within the tolerance.
    Timestamp {
        /// The file or object concerned.
        path: PathBuf,
        /// The requested time (s).
        requested: f64,
        /// The nearest frame there is.
        nearest: String,
        /// The tolerance (s).
        tolerance_s: f64,
        /// Frames there are.
        frames: usize,
        /// The video length (s).
        duration_s: f64,
    },

    /// Encoding: `reason`.
    #[error("{}: encoding: {reason}", path.display())]
    Encode {
        /// The file or object concerned.
        path: PathBuf,
        /// Why, in words.
        reason: String,
    },
}

impl VideoError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        VideoError::Io {
            path: path.into(),
            source,
        }
    }
}

/// Result alias of touchline-video.
pub type Result<T, E = VideoError> = std::result::Result<T, E>;
