//! The one error type of exports.

use std::path::PathBuf;

/// Everything that can go wrong writing an export. Each variant names the file, episode or
/// field concerned and what was expected; nothing is left at the output path on any of them.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// Reading the store failed.
    #[error(transparent)]
    Store(#[from] touchline_store::StoreError),

    /// The output directory exists and holds files.
    #[error("{path}: exists and is not empty; choose another --out or pass --overwrite")]
    OutputExists {
        /// The output directory.
        path: PathBuf,
    },

    /// `--overwrite` names something that is not an earlier export of this format.
    #[error("{path}: --overwrite replaces only an earlier export, and this is not {expected}; choose another --out")]
    NotAnExport {
        /// The output path.
        path: PathBuf,
        /// What an earlier export would be.
        expected: &'static str,
    },

    /// The output path is the store, holds it, or lies inside it.
    #[error("{path}: holds or lies inside the store at {store}; export somewhere else")]
    OutputIsStore {
        /// The output path.
        path: PathBuf,
        /// The store's directory.
        store: PathBuf,
    },

    /// An export's record of its lineage does not read.
    #[error("{path}: {field}: {reason}")]
    BadLineage {
        /// The export's file.
        path: PathBuf,
        /// The entry or key.
        field: &'static str,
        /// Why, in words.
        reason: String,
    },

    /// A file or directory of the export could not be written.
    #[error("{path}: {action}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The cause.
        source: std::io::Error,
    },

    /// A Parquet file of the export could not be written.
    #[error("{path}: writing Parquet: {reason}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The writer's message.
        reason: String,
    },

    /// Two selected episodes have layouts one LeRobot dataset cannot hold together.
    #[error(
        "episodes {first} and {second} cannot be in one LeRobot dataset: {what} differ ({first_has} vs {second_has}); narrow the selection (--where)"
    )]
    MixedLayouts {
        /// The first episode of the selection with its layout.
        first: String,
        /// An episode whose layout differs.
        second: String,
        /// What differs (state names, image keys, ...).
        what: &'static str,
        /// The first's value.
        first_has: String,
        /// The second's value.
        second_has: String,
    },

    /// An episode's frame clock is not a whole number of hertz (LeRobot's `fps` is an integer).
    #[error(
        "episode {episode}: fps {fps} is not a whole number of frames per second, which LeRobot's info.json requires"
    )]
    FractionalFps {
        /// The episode.
        episode: String,
        /// Its frame rate.
        fps: f64,
    },

    /// An episode's rows disagree with its episodes row.
    #[error("episode {episode}, {field}: expected {expected}, got {got}")]
    Inconsistent {
        /// The episode.
        episode: String,
        /// The table or column.
        field: String,
        /// What the episodes table promised.
        expected: String,
        /// What the rows hold.
        got: String,
    },

    /// An image could not be encoded or decoded.
    #[error("episode {episode}, stream {stream}, frame {frame}: {reason}")]
    Image {
        /// The episode.
        episode: String,
        /// The media stream.
        stream: String,
        /// The frame index.
        frame: u32,
        /// What failed.
        reason: String,
    },

    /// A video file of the export could not be written or read back.
    #[error("{}: stream {stream}: {source}", path.display())]
    Video {
        /// The video file.
        path: PathBuf,
        /// The media stream.
        stream: String,
        /// What failed (boxed: the video error is large beside the others).
        source: Box<touchline_video::VideoError>,
    },
}

impl ExportError {
    pub(crate) fn io(path: impl Into<PathBuf>, action: &'static str) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| ExportError::Io { path, action, source }
    }
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, ExportError>;
