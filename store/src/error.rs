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

    #[error("{path}: object store")]
    ObjectStore {
        path: String,
        #[source]
        source: object_store::Error,
    },

    #[error("{path}: parquet")]
    Parquet {
        path: String,
        #[source]
        source: parquet::errors::ParquetError,
    },

    #[error("{context}: arrow")]
    Arrow {
        context: String,
        #[source]
        source: arrow::error::ArrowError,
    },

    #[error("{}", path.display())]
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

/// An error and its causes on one line, each said once: `what failed: why: why`. A cause
/// whose text the line already holds (errors that print their own source, as object_store's
/// and io's wrappers do) is skipped, so nothing is printed twice.
pub fn error_line(error: &(dyn std::error::Error + 'static)) -> String {
    let mut line = error.to_string();
    let mut cause = error.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !text.is_empty() && !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_line_says_each_cause_once() {
        // object_store's errors print their source in their own message too.
        let io = std::io::Error::new(std::io::ErrorKind::PermissionDenied, "permission denied");
        let inner = object_store::Error::Generic {
            store: "LocalFileSystem",
            source: Box::new(io),
        };
        let error = StoreError::object_store("_versions/1.json", inner);
        let line = error_line(&error);
        assert!(line.starts_with("_versions/1.json: object store: "), "{line}");
        assert_eq!(line.matches("permission denied").count(), 1, "{line}");
        // A chain whose parts are new is joined in order.
        let io = StoreError::Io {
            path: "data/x.parquet".into(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "gone"),
        };
        assert_eq!(error_line(&io), "data/x.parquet: gone");
    }
}
