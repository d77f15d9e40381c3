//! The demo's one error type: the stage's own error, or a thread of it that did not return.

use std::path::PathBuf;

/// Why the demo stopped (a source that fails to ingest does not stop it: it is reported in
/// [`crate::DemoReport::failures`]).
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The simulator could not write the sample recordings.
    #[error("simulating into {path}: {source}")]
    Simulate {
        /// Where the recordings go.
        path: PathBuf,
        /// Why.
        source: touchline_sim::SimError,
    },
    /// Reading or writing the store.
    #[error(transparent)]
    Store(#[from] touchline_store::StoreError),
    /// Quality, statistics or pairs.
    #[error(transparent)]
    Transforms(#[from] touchline_transforms::TransformError),
    /// The comparison table.
    #[error(transparent)]
    Analytics(#[from] touchline_analytics::AnalyticsError),
    /// Training or scoring the CPM.
    #[error(transparent)]
    Train(#[from] touchline_train::TrainError),
    /// The recording or the dashboard.
    #[error(transparent)]
    Viz(#[from] touchline_viz::VizError),
    /// A stage's thread ended without an answer (it panicked).
    #[error("{stage}: the thread ended without an answer: {reason}")]
    Thread {
        /// The stage.
        stage: &'static str,
        /// The join error, in words.
        reason: String,
    },
    /// A file of the demo's output directory.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// The demo's results.
pub type Result<T> = std::result::Result<T, DemoError>;
