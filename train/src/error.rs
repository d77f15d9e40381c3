//! The one error type of touchline-train.

use std::path::PathBuf;

/// What can go wrong in the CPM, its weights, training and guidance.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Bad arguments to a guidance step.
    #[error(transparent)]
    Guidance(#[from] crate::guidance::GuidanceError),
    /// A weights file could not be read or parsed.
    #[error("{path}: {reason}")]
    WeightsFile {
        /// The file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A tensor the model needs is not in the weights file.
    #[error("{path}: no tensor `{tensor}` (expected by `{parameter}`)")]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The name looked up.
        tensor: String,
        /// The model parameter it loads.
        parameter: String,
    },
    /// A tensor has another shape or dtype than the parameter it loads.
    #[error("{path}: tensor `{tensor}` has {got}, expected {expected}")]
    TensorMismatch {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// What the parameter needs.
        expected: String,
        /// What the file holds.
        got: String,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("{field}: expected {expected}, got {got}")]
    InvalidConfig {
        /// The setting.
        field: &'static str,
        /// What it must be.
        expected: String,
        /// What it was.
        got: String,
    },
    /// A batch does not fit the model (a column missing, a shape or a type other than the
    /// model was built for).
    #[error("batch column `{column}`: expected {expected}, got {got}")]
    Batch {
        /// The Arrow column.
        column: String,
        /// What the model needs.
        expected: String,
        /// What the batch holds.
        got: String,
    },
    /// A checkpoint could not be written or read.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The checkpoint folder or file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// The store or the sampler refused.
    #[error(transparent)]
    Transform(#[from] touchline_transforms::TransformError),
    /// The service answered an error or could not be reached (an [`crate::HttpSource`]).
    #[error("the service: {0}")]
    Service(#[from] touchline_client::ClientError),
    /// The store refused.
    #[error(transparent)]
    Store(#[from] touchline_store::StoreError),
    /// File I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// The result of this crate's operations.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;

pub(crate) fn invalid(field: &'static str, expected: impl Into<String>, got: impl ToString) -> TrainError {
    TrainError::InvalidConfig {
        field,
        expected: expected.into(),
        got: got.to_string(),
    }
}
