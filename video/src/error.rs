//! The one error type of touchline-video: every variant names the file.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{}: not a readable MP4: {reason}", path.display())]
    Container { path: PathBuf, reason: String },

    #[error("{}: no video track (tracks: {tracks})", path.display())]
    NoVideoTrack { path: PathBuf, tracks: String },

    #[error(
        "{}: the video is {codec}, which touchline decodes through FFmpeg, and `{binary}` cannot be run ({reason}); install FFmpeg (Debian/Ubuntu: apt-get install ffmpeg; macOS: brew install ffmpeg) or set `[ingest.tacumi] ffmpeg` in touchline.toml to its path",
        path.display()
    )]
    FfmpegMissing {
        path: PathBuf,
        codec: String,
        binary: String,
        reason: String,
    },

    #[error("{}: ffmpeg: {reason}", path.display())]
    Ffmpeg { path: PathBuf, reason: String },

    #[error("{}: {what}: expected {expected}, got {got}", path.display())]
    Unsupported {
        path: PathBuf,
        what: String,
        expected: String,
        got: String,
    },

    #[error("{}: sample {sample} (byte {offset}): {reason}", path.display())]
    Sample {
        path: PathBuf,
        sample: usize,
        offset: u64,
        reason: String,
    },

    #[error("{}: AV1 decoder: {reason}", path.display())]
    Decode { path: PathBuf, reason: String },

    #[error(
        "{}: no frame at {requested:.6} s (nearest {nearest}; tolerance {tolerance_s} s; the video holds {frames} frames over {duration_s:.3} s)",
        path.display()
    )]
    Timestamp {
        path: PathBuf,
        requested: f64,
        nearest: String,
        tolerance_s: f64,
        frames: usize,
        duration_s: f64,
    },

    #[error("{}: encoding: {reason}", path.display())]
    Encode { path: PathBuf, reason: String },
}

impl VideoError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        VideoError::Io {
            path: path.into(),
            source,
        }
    }
}

pub type Result<T, E = VideoError> = std::result::Result<T, E>;
