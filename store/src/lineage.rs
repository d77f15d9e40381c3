//! What used a store's episodes: checkpoints and exports register themselves with the store
//! they read (`lineage/<id>.json`, one small object each), so that the store can say which
//! checkpoints saw an episode, and a checkpoint or export can say which episodes, sources and
//! uploads it came from.
//!
//! A registration is not a commit: training a checkpoint does not move the store's version,
//! and the registry is outside `_versions/` and `data/`, so `gc` never removes it. The same
//! checkpoint directory or export registered again (a run that saved a later step) replaces
//! its record; the id is the sha256 of the kind and location.

use chrono::{DateTime, Utc};
use futures::TryStreamExt as _;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStoreExt as _, PutPayload};
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};

use crate::error::{Result, StoreError};
use crate::ids::EpisodeId;
use crate::manifest::SourceRecord;
use crate::store::{Snapshot, Store};

/// The registry's prefix in the store.
pub const LINEAGE_DIR: &str = "lineage";

/// What a checkpoint or an export records of the data it was made from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Lineage {
    /// The store's location (a path, `s3://...`, or a service's URL for runs trained over
    /// HTTP).
    pub store: String,
    /// The store version read.
    pub version: u64,
    /// The episodes used, as resolved on that version (the spec's filter, the export's
    /// selection).
    pub episodes: Vec<EpisodeId>,
    /// sha256 of the pair spec as run (JSON), for checkpoints.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spec_sha256: Option<String>,
}

/// What made a registration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UseKind {
    /// `touchline train cpm`.
    Checkpoint,
    /// `touchline import cpm` (trained elsewhere, from this store's batches).
    ImportedCheckpoint,
    /// `touchline export lerobot`.
    LerobotExport,
    /// `touchline export umi`.
    UmiExport,
    /// `touchline export cpm` (the PyTorch export of a checkpoint).
    CpmExport,
}

impl UseKind {
    /// The kind's name, as the JSON has it.
    pub fn as_str(self) -> &'static str {
        match self {
            UseKind::Checkpoint => "checkpoint",
            UseKind::ImportedCheckpoint => "imported_checkpoint",
            UseKind::LerobotExport => "lerobot_export",
            UseKind::UmiExport => "umi_export",
            UseKind::CpmExport => "cpm_export",
        }
    }
}

/// One checkpoint or export registered with the store.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UseRecord {
    /// The record's id: 16 hex of sha256(kind, location).
    pub id: String,
    /// What made it.
    pub kind: UseKind,
    /// Where the checkpoint or export is (an absolute path as its writer saw it).
    pub location: String,
    /// When it was registered.
    pub registered_at: DateTime<Utc>,
    /// A word on it (`step 1200`), for listings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
    /// The data it was made from.
    pub lineage: Lineage,
}

impl UseRecord {
    /// A record of `kind` at `location`, registered now.
    pub fn new(kind: UseKind, location: impl Into<String>, lineage: Lineage) -> Self {
        let location = location.into();
        UseRecord {
            id: use_id(kind, &location),
            kind,
            location,
            registered_at: Utc::now(),
            detail: None,
            lineage,
        }
    }

    /// Whether it used `episode`.
    pub fn used(&self, episode: &EpisodeId) -> bool {
        self.lineage.episodes.contains(episode)
    }
}

/// 16 hex of sha256 over the kind and the location: the same checkpoint registered twice is
/// one record.
pub fn use_id(kind: UseKind, location: &str) -> String {
    let digest = Sha256::digest(format!("{}\n{location}", kind.as_str()).as_bytes());
    hex::encode(digest).chars().take(16).collect()
}

/// Where an episode came from and what used it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeLineage {
    /// The episode.
    pub episode: EpisodeId,
    /// The version read.
    pub version: u64,
    /// Whether it is deleted in that version (it stays in the lineage).
    pub deleted: bool,
    /// The recording it was ingested from (its upload, where it came through the service).
    pub source: Option<SourceRecord>,
    /// The checkpoints and exports registered with this store that used it, oldest first.
    pub used_by: Vec<UseRecord>,
}

fn key(id: &str) -> String {
    format!("{LINEAGE_DIR}/{id}.json")
}

impl Store {
    /// Registers (or replaces) `record` in the store's lineage registry.
    pub async fn register_use(&self, record: &UseRecord) -> Result<()> {
        if record.id.len() != 16 || !record.id.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(StoreError::InvalidValue {
                field: "lineage id",
                expected: "16 hex digits (use_id)".into(),
                got: record.id.clone(),
            });
        }
        let key = key(&record.id);
        let json = serde_json::to_vec_pretty(record).map_err(|e| StoreError::ManifestParse {
            path: key.clone(),
            reason: e.to_string(),
        })?;
        self.objects()
            .put(&ObjectPath::from(key.as_str()), PutPayload::from(json))
            .await
            .map_err(|e| StoreError::object_store(key, e))?;
        Ok(())
    }

    /// Every checkpoint and export registered, oldest first. A record that does not parse
    /// is an error naming it (a registry is small and written only by touchline).
    pub async fn uses(&self) -> Result<Vec<UseRecord>> {
        let prefix = ObjectPath::from(LINEAGE_DIR);
        let listed: Vec<_> = self
            .objects()
            .list(Some(&prefix))
            .try_collect()
            .await
            .map_err(|e| StoreError::object_store(LINEAGE_DIR, e))?;
        let mut records = Vec::with_capacity(listed.len());
        for meta in listed {
            let key = meta.location.to_string();
            if !key.ends_with(".json") {
                continue;
            }
            let bytes = self
                .objects()
                .get(&meta.location)
                .await
                .map_err(|e| StoreError::object_store(key.clone(), e))?
                .bytes()
                .await
                .map_err(|e| StoreError::object_store(key.clone(), e))?;
            let record: UseRecord = serde_json::from_slice(&bytes).map_err(|e| StoreError::ManifestParse {
                path: key.clone(),
                reason: format!("a lineage record: {e}"),
            })?;
            records.push(record);
        }
        records.sort_by(|a, b| (a.registered_at, &a.id).cmp(&(b.registered_at, &b.id)));
        Ok(records)
    }

    /// The checkpoints and exports registered that used `episode`, oldest first.
    pub async fn uses_of(&self, episode: &EpisodeId) -> Result<Vec<UseRecord>> {
        Ok(self.uses().await?.into_iter().filter(|u| u.used(episode)).collect())
    }
}

impl Snapshot {
    /// Where `episode` came from and what used it; a deleted episode has its lineage too.
    pub async fn lineage(&self, episode: &EpisodeId) -> Result<EpisodeLineage> {
        let record = self.as_recorded().episode(episode).await?;
        let source = self.manifest().source(&record.source_sha256).cloned();
        Ok(EpisodeLineage {
            episode: episode.clone(),
            version: self.version(),
            deleted: self.is_deleted(episode),
            source,
            used_by: self.store().uses_of(episode).await?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_stable_and_distinguish_kind_and_location() {
        let a = use_id(UseKind::Checkpoint, "/runs/a");
        assert_eq!(a, use_id(UseKind::Checkpoint, "/runs/a"));
        assert_eq!(a.len(), 16);
        assert_ne!(a, use_id(UseKind::Checkpoint, "/runs/b"));
        assert_ne!(a, use_id(UseKind::LerobotExport, "/runs/a"));
    }

    #[test]
    fn records_round_trip_through_json_with_their_kind_named() {
        let record = UseRecord::new(
            UseKind::LerobotExport,
            "/exports/x",
            Lineage {
                store: "/store".into(),
                version: 7,
                episodes: vec![EpisodeId::new("tacumi-000000000000-000").unwrap()],
                spec_sha256: None,
            },
        );
        let json = serde_json::to_value(&record).unwrap();
        assert_eq!(json["kind"], "lerobot_export");
        assert!(json["lineage"].get("spec_sha256").is_none());
        let back: UseRecord = serde_json::from_value(json).unwrap();
        assert_eq!(back, record);
        assert!(back.used(&record.lineage.episodes[0]));
    }
}
