//! The one error type of the store.

use std::path::PathBuf;

/// Everything that can go wrong in the store. Each variant names the file (object path),
/// table, episode or field concerned, and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Not a touchline store (no _versions/ manifests); run `touchline store init` first.
    #[error("{location}: not a touchline store (no _versions/ manifests); run `touchline store init` first")]
    NotAStore {
        /// Where the store is.
        location: String,
    },

    /// The S3 server does not honour create-if-absent (`If-None-Match: *`), which commits rely on.
    #[error(
        "{location}: the S3 server does not honour conditional puts (If-None-Match: *), so two commits could both write one version; refusing to use it ({got}). use AWS S3 or a server that implements them (docs/SCALING.md)"
    )]
    NoConditionalPut {
        /// Where the store is.
        location: String,
        /// What the probe saw.
        got: String,
    },

    /// A touchline store already exists here (latest version `version`).
    #[error("{location}: a touchline store already exists here (latest version {version})")]
    AlreadyInitialized {
        /// Where the store is.
        location: String,
        /// The store version.
        version: u64,
    },

    /// An episode selection (`--where`) does not parse.
    #[error("the selection {expression:?} at character {position}: expected {expected}, got {got}")]
    Query {
        /// The selection as given.
        expression: String,
        /// Where (1-based character).
        position: usize,
        /// What was expected there.
        expected: String,
        /// What came.
        got: String,
    },

    /// An episode selection selects nothing.
    #[error("the selection {expression:?} selects none of the {episodes} episodes of version {version}")]
    EmptySelection {
        /// The selection as given.
        expression: String,
        /// The store version.
        version: u64,
        /// Episodes it was evaluated on.
        episodes: usize,
    },

    /// A CPU task (`task`) stopped without a result.
    #[error("the CPU task {task:?} stopped without a result: {reason}")]
    CpuTask {
        /// What the task was doing.
        task: &'static str,
        /// Why, in words.
        reason: String,
    },

    /// Manifest does not parse: `reason`.
    #[error("{path}: manifest does not parse: {reason}")]
    ManifestParse {
        /// The file or object concerned.
        path: String,
        /// Why, in words.
        reason: String,
    },

    /// Version `version` is older than the store's retention: gc has let it go.
    #[error(
        "version {version} has expired: gc let the versions before {before} go on {at} (retention {retention_days} days); read version {before} or later"
    )]
    VersionExpired {
        /// The version asked for.
        version: u64,
        /// The first version still retained.
        before: u64,
        /// When gc decided it.
        at: String,
        /// The retention it applied.
        retention_days: f64,
    },

    /// Version `version` does not exist (latest is `latest`).
    #[error("version {version} does not exist (latest is {latest})")]
    VersionNotFound {
        /// The store version.
        version: u64,
        /// The latest version there is.
        latest: u64,
    },

    /// Data file referenced by version `version` is missing.
    #[error("{path}: data file referenced by version {version} is missing")]
    MissingDataFile {
        /// The file or object concerned.
        path: String,
        /// The store version.
        version: u64,
    },

    /// Corrupt Parquet file: `reason`.
    #[error("{path}: corrupt Parquet file: {reason}")]
    CorruptDataFile {
        /// The file or object concerned.
        path: String,
        /// Why, in words.
        reason: String,
    },

    /// Schema of table `table` does not match: expected `expected`, found `found`.
    #[error("{path}: schema of table `{table}` does not match: expected {expected}, found {found}")]
    SchemaMismatch {
        /// The file or object concerned.
        path: String,
        /// The table.
        table: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },

    /// A row read back differs from the row written: its checksum does not match.
    #[error("{path}: {row} does not match its checksum (the file changed after it was written)")]
    RowChecksum {
        /// The data file.
        path: String,
        /// Which row (its episode and frame).
        row: String,
    },

    /// A value read back differs from the value written: the CRC-32 stored beside it in the
    /// file does not match (any read that decodes the column, projections included).
    #[error(
        "{path}: column `{column}` of table `{table}` at {row} does not match its checksum (written {expected:08x}, read {got:08x}): the file changed after it was written"
    )]
    ValueChecksum {
        /// The data file.
        path: String,
        /// The table.
        table: String,
        /// The column whose value changed.
        column: String,
        /// Which row: its episode and frame, and its row in the file.
        row: String,
        /// The CRC-32 written beside the value.
        expected: u32,
        /// The CRC-32 of the value as read.
        got: u32,
    },

    /// `what` mismatch: manifest says `expected`, file has `got`.
    #[error("{path}: {what} mismatch: manifest says {expected}, file has {got}")]
    IntegrityMismatch {
        /// The file or object concerned.
        path: String,
        /// What was being read or written.
        what: &'static str,
        /// What was expected.
        expected: String,
        /// What was found.
        got: String,
    },

    /// Commit conflict at version `version`: `reason`.
    #[error("commit conflict at version {version}: {reason}")]
    CommitConflict {
        /// The store version.
        version: u64,
        /// Why, in words.
        reason: String,
    },

    /// Invalid `field`: expected `expected`, got `got`.
    #[error("invalid {field}: expected {expected}, got {got}")]
    InvalidValue {
        /// The field or setting.
        field: &'static str,
        /// What was expected.
        expected: String,
        /// What was found.
        got: String,
    },

    /// Table `table`: column `column` expected `expected`.
    #[error("table `{table}`: column `{column}` expected {expected}")]
    BadColumn {
        /// The table.
        table: String,
        /// The column.
        column: String,
        /// What was expected.
        expected: String,
    },

    /// Episode `episode` is not in version `version`.
    #[error("episode {episode} is not in version {version}")]
    EpisodeNotFound {
        /// The episode.
        episode: String,
        /// The store version.
        version: u64,
    },

    /// The edit `edit` on version `version` is refused: `reason`.
    #[error("episodes {edit} on version {version} refused: {reason}")]
    EditRefused {
        /// The edit's name (`delete`, `set task`).
        edit: &'static str,
        /// The version the selection was made on.
        version: u64,
        /// Why, and what to do instead.
        reason: String,
    },

    /// Episode `episode` was deleted (a tombstone) in version `deleted_in`.
    #[error("episode {episode} was deleted in version {deleted_in}{}; `touchline episodes restore --episodes {episode}` brings it back, `--version` reads earlier versions", reason.as_ref().map(|r| format!(" ({r})")).unwrap_or_default())]
    EpisodeDeleted {
        /// The episode.
        episode: String,
        /// The version read.
        version: u64,
        /// The version whose edit deleted it.
        deleted_in: u64,
        /// The reason the edit gave.
        reason: Option<String>,
    },

    /// Episode `episode`: frame `frame` out of range (episode has `frames` frames).
    #[error("episode {episode}: frame {frame} out of range (episode has {frames} frames)")]
    FrameOutOfRange {
        /// The episode.
        episode: String,
        /// The frame index.
        frame: u32,
        /// Frames there are.
        frames: u64,
    },

    /// Table `table` does not exist in version `version`.
    #[error("table `{table}` does not exist in version {version}")]
    UnknownTable {
        /// The table.
        table: String,
        /// The store version.
        version: u64,
    },

    /// Table `table` has no column `column`.
    #[error("table {table} has no column {column}")]
    UnknownColumn {
        /// The table.
        table: String,
        /// The column.
        column: String,
    },

    /// An object-store operation failed.
    #[error("{path}: object store")]
    ObjectStore {
        /// The file or object concerned.
        path: String,
        /// The underlying error.
        #[source]
        source: object_store::Error,
    },

    /// Reading or writing a Parquet file failed.
    #[error("{path}: parquet")]
    Parquet {
        /// The file or object concerned.
        path: String,
        /// The underlying error.
        #[source]
        source: parquet::errors::ParquetError,
    },

    /// Building or reading Arrow arrays failed.
    #[error("{context}: arrow")]
    Arrow {
        /// What was being done.
        context: String,
        /// The underlying error.
        #[source]
        source: arrow::error::ArrowError,
    },

    /// A local file operation failed.
    #[error("{}", path.display())]
    Io {
        /// The file or object concerned.
        path: PathBuf,
        /// The underlying error.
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
