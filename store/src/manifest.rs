//! Manifests: one JSON document per version, naming every data file of the snapshot.

use std::collections::BTreeMap;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};

use crate::edits::EpisodeCuration;
use crate::error::{Result, StoreError};
use crate::ids::{CollectionSystem, EpisodeId, TableName};

/// Folder of the manifests, relative to the store root.
pub const VERSIONS_DIR: &str = "_versions";
/// Folder of the data files, relative to the store root.
pub const DATA_DIR: &str = "data";
/// A local store's folder for the spool files of writers in flight (removed by `gc` once
/// older than its grace period: a killed writer's).
pub(crate) const STAGING_DIR: &str = "_staging";

/// Object path of the manifest of `version`. Zero-padded so that names sort by version.
pub fn manifest_path(version: u64) -> String {
    format!("{VERSIONS_DIR}/{version:020}.json")
}

/// The version a manifest file name stands for, if it is one.
pub(crate) fn parse_manifest_name(name: &str) -> Option<u64> {
    let digits = name.strip_suffix(".json")?;
    (digits.len() == 20 && digits.bytes().all(|b| b.is_ascii_digit()))
        .then(|| digits.parse().ok())
        .flatten()
}

/// What a commit did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OperationKind {
    /// The empty first version.
    Init,
    /// Files added, none removed: rebases on a newer version after a lost race.
    Append,
    /// Files replaced (e.g. the episodes table rewritten with metrics): fails on a lost race
    /// if a file it replaces is gone.
    Rewrite,
    /// Episodes edited (deleted, restored, relabelled, tagged), no file added or removed:
    /// re-applies itself on a newer version after a lost race, as an append does.
    Edit,
}

/// What a commit did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Operation {
    /// Init, append or rewrite.
    pub kind: OperationKind,
    /// One line for `store log`.
    pub message: String,
}

/// The rows of one episode inside a data file: rows `first_row .. first_row + rows`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpan {
    /// The episode.
    pub episode: EpisodeId,
    /// Its first row in the file.
    pub first_row: u64,
    /// Its rows.
    pub rows: u64,
}

/// One immutable Parquet file of a table.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DataFile {
    /// Object path relative to the store root.
    pub path: String,
    /// Bytes.
    pub size: u64,
    /// sha256 of the file's bytes, checked by `verify`.
    pub sha256: String,
    /// Rows in the file.
    pub rows: u64,
    /// Version whose commit added the file.
    pub added_in: u64,
    /// Where each episode's rows sit, so reads of one episode or one frame skip the others.
    pub episodes: Vec<EpisodeSpan>,
}

/// One table of a version: its data files.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TableState {
    /// The fingerprint of the schema the files were written with.
    pub schema_fingerprint: String,
    /// The data files, in commit order.
    pub files: Vec<DataFile>,
}

/// An ingested source: what makes re-ingesting the same bytes a no-op.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceRecord {
    /// sha256 over the recording's files (its identity).
    pub sha256: String,
    /// Display name (the file or folder name).
    pub name: String,
    /// The system that recorded it.
    pub system: CollectionSystem,
    /// The episodes it became.
    pub episodes: Vec<EpisodeId>,
    /// The version it was ingested in.
    pub added_in: u64,
    /// Its bytes as ingested (none: a build before sizes were recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bytes: Option<u64>,
    /// The service upload it came in (none: ingested from the command line, or by a build
    /// before uploads were recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upload: Option<UploadOrigin>,
}

/// The service upload a recording came in.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UploadOrigin {
    /// The upload's id (`GET /v1/uploads/{id}`).
    pub id: String,
    /// The name of the token that uploaded it.
    pub uploader: String,
}

/// A whole snapshot of the store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version of the tables ([`crate::FORMAT_VERSION`]).
    pub format_version: u32,
    /// This manifest's version.
    pub version: u64,
    /// The version it was committed on (none for version 0).
    pub parent: Option<u64>,
    /// When it was committed.
    pub committed_at: DateTime<Utc>,
    /// What the commit did.
    pub operation: Operation,
    /// Every table of the snapshot with its files.
    pub tables: BTreeMap<TableName, TableState>,
    /// Every recording ingested up to this version.
    #[serde(default)]
    pub sources: Vec<SourceRecord>,
    /// Named JSON documents attached to the version by later stages (e.g. statistics).
    #[serde(default)]
    pub attachments: BTreeMap<String, serde_json::Value>,
    /// Per edited episode, what its edits add up to in this version (a tombstone, fields
    /// set, tags, history): applied by every read of a snapshot (layout 8).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub episode_edits: BTreeMap<EpisodeId, EpisodeCuration>,
}

impl Manifest {
    /// Parses a manifest read from `path`, checking that it is the version its name says.
    pub fn parse(path: &str, bytes: &[u8], expected_version: u64) -> Result<Self> {
        let manifest: Manifest = serde_json::from_slice(bytes).map_err(|e| StoreError::ManifestParse {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        if manifest.version != expected_version {
            return Err(StoreError::ManifestParse {
                path: path.to_owned(),
                reason: format!(
                    "expected version {expected_version}, document says {}",
                    manifest.version
                ),
            });
        }
        if manifest.format_version > crate::schema::FORMAT_VERSION {
            return Err(StoreError::ManifestParse {
                path: path.to_owned(),
                reason: format!(
                    "format version {} is newer than this build understands ({})",
                    manifest.format_version,
                    crate::schema::FORMAT_VERSION
                ),
            });
        }
        Ok(manifest)
    }

    /// The manifest as stored (pretty JSON).
    pub fn to_json(&self) -> Result<Vec<u8>> {
        serde_json::to_vec_pretty(self).map_err(|e| StoreError::ManifestParse {
            path: manifest_path(self.version),
            reason: e.to_string(),
        })
    }

    /// Every data file referenced by this version.
    pub fn all_files(&self) -> impl Iterator<Item = (&TableName, &DataFile)> {
        self.tables
            .iter()
            .flat_map(|(table, state)| state.files.iter().map(move |f| (table, f)))
    }

    /// Rows of `table` in this version (0 where it has none).
    pub fn table_rows(&self, table: &TableName) -> u64 {
        self.tables
            .get(table)
            .map_or(0, |t| t.files.iter().map(|f| f.rows).sum())
    }

    /// The recording with this sha256, if ingested.
    pub fn source(&self, sha256: &str) -> Option<&SourceRecord> {
        self.sources.iter().find(|s| s.sha256 == sha256)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_names_sort_and_parse() {
        assert_eq!(manifest_path(7), "_versions/00000000000000000007.json");
        assert_eq!(parse_manifest_name("00000000000000000007.json"), Some(7));
        assert_eq!(parse_manifest_name("7.json"), None);
        assert_eq!(parse_manifest_name("00000000000000000007.json#1"), None);
        assert!(manifest_path(10) > manifest_path(9));
    }

    #[test]
    fn truncated_manifest_is_a_parse_error_naming_the_file() {
        let err = Manifest::parse("_versions/x.json", br#"{"format_version": 1, "vers"#, 3);
        match err {
            Err(StoreError::ManifestParse { path, reason }) => {
                assert_eq!(path, "_versions/x.json");
                assert!(reason.contains("EOF"), "{reason}");
            }
            other => panic!("expected ManifestParse, got {other:?}"),
        }
    }
}
