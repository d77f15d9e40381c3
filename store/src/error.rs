//! The one error type of the store.

use std::path::PathBuf;

/// Everything that can go wrong in the store. Each variant names the file (object path),
/// table, episode or field concerned, and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{location}: not a touchline store (no _versions/ manifests); run `touchline store init` first")]
    NotAStore { location: String },

    #[error("{location}: a touchline store already exists here (latest version {version})")]
    AlreadyInitialized { location: String, version: u64 },

    #[error("{path}: manifest does not parse: {reason}")]
    ManifestParse { path: String, reason: String },

    #[error("version {version} does not exist (latest is {latest})")]
    VersionNotFound { version: u64, latest: u64 },

    #[error("{path}: data file referenced by version {version} is missing")]
    MissingDataFile { path: String, version: u64 },

    #[error("{path}: corrupt Parquet file: {reason}")]
    CorruptDataFile { path: String, reason: String },

    #[error("{path}: schema of table `{table}` does not match: expected {expected}, found {found}")]
    SchemaMismatch {
        path: String,
        table: String,
        expected: String,
        found: String,
    },

    #[error("{path}: {what} mismatch: manifest says {expected}, file has {got}")]
    IntegrityMismatch {
        path: String,
        what: &'static str,
        expected: String,
        got: String,
    },

    #[error("commit conflict at version {version}: {reason}")]
    CommitConflict { version: u64, reason: String },

    #[error("invalid {field}: expected {expected}, got {got}")]
    InvalidValue {
        field: &'static str,
        expected: String,
        got: String,
    },

    #[error("table `{table}`: column `{column}` expected {expected}")]
    BadColumn {
        table: String,
        column: String,
        expected: String,
    },

    #[error("episode {episode} is not in version {version}")]
    EpisodeNotFound { episode: String, version: u64 },

    #[error("episode {episode}: frame {frame} out of range (episode has {frames} frames)")]
    FrameOutOfRange { episode: String, frame: u32, frames: u64 },

    #[error("table `{table}` does not exist in version {version}")]
    UnknownTable { table: String, version: u64 },

    #[error("table {table} has no column {column}")]
    UnknownColumn { table: String, column: String },

    #[error("{path}: object store: {source}")]
    ObjectStore {
        path: String,
        #[source]
        source: object_store::Error,
    },

    #[error("{path}: parquet: {source}")]
    Parquet {
        path: String,
        #[source]
        source: parquet::errors::ParquetError,
    },

    #[error("{context}: arrow: {source}")]
    Arrow {
        context: String,
        #[source]
        source: arrow::error::ArrowError,
    },

    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Result alias of the store.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

impl StoreError {
    pub(crate) fn object_store(path: impl Into<String>, source: object_store::Error) -> Self {
        StoreError::ObjectStore {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn arrow(context: impl Into<String>, source: arrow::error::ArrowError) -> Self {
        StoreError::Arrow {
            context: context.into(),
            source,
        }
    }

    pub(crate) fn invalid(field: &'static str, expected: impl Into<String>, got: impl Into<String>) -> Self {
        StoreError::InvalidValue {
            field,
            expected: expected.into(),
            got: got.into(),
        }
    }
}
