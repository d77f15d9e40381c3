//! A transaction: data files written beside the latest version, committed as the next version with one create-if-absent.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use arrow::array::RecordBatch;
use chrono::Utc;

use super::*;
use crate::edits::{EditEntry, EpisodeEdit};
use crate::error::{Result, StoreError};
use crate::ids::{EpisodeId, TableName};
use crate::manifest::{DataFile, Manifest, Operation, OperationKind, SourceRecord, TableState};
use crate::records::{EpisodeRecord, episodes_to_batch};
use crate::schema::{FORMAT_VERSION, schema_fingerprint, schema_for};
use crate::writer::TableWriter;

/// The result of a commit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CommitOutcome {
    /// The new version.
    Committed {
        /// The version created.
        version: u64,
    },
    /// The source was already ingested (by this or a concurrent writer) at `version`;
    /// nothing was committed.
    AlreadyPresent {
        /// The version it landed in.
        version: u64,
        /// Its sha256.
        sha256: String,
    },
}

/// Changes staged on a base version. Data files are written as they are added; nothing is
/// visible until [`Transaction::commit`] creates the next manifest.
pub struct Transaction {
    pub(super) store: Store,
    pub(super) base: Arc<Manifest>,
    pub(super) added: BTreeMap<TableName, Vec<DataFile>>,
    pub(super) removed: BTreeMap<TableName, BTreeSet<String>>,
    pub(super) sources: Vec<SourceRecord>,
    pub(super) attachments: BTreeMap<String, serde_json::Value>,
    pub(super) edits: Vec<PendingEdit>,
    pub(super) purged: BTreeSet<EpisodeId>,
    pub(super) merges: Vec<(String, Vec<String>, serde_json::Value)>,
}

/// An edit staged for some episodes, applied on whichever version the commit lands on.
#[derive(Debug, Clone)]
pub(super) struct PendingEdit {
    episodes: Vec<EpisodeId>,
    edit: EpisodeEdit,
    author: Option<String>,
    reason: Option<String>,
}

impl std::fmt::Debug for Transaction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Transaction")
            .field("base", &self.base.version)
            .field("added", &self.added.values().map(Vec::len).sum::<usize>())
            .finish()
    }
}

impl Transaction {
    /// The version these changes are staged on.
    pub fn base_version(&self) -> u64 {
        self.base.version
    }

    /// Its manifest.
    pub fn base(&self) -> &Manifest {
        &self.base
    }

    /// A streaming writer for a new data file of `table`; hand it back to [`Self::finish_file`].
    pub fn table_writer(&self, table: TableName) -> Result<TableWriter> {
        TableWriter::new(table, self.store.local_root())
    }

    /// Uploads a finished writer's file and stages it.
    pub async fn finish_file(&mut self, writer: TableWriter) -> Result<()> {
        let table = writer.table().clone();
        let file = writer.finish(self.store.objects()).await?;
        if file.rows > 0 {
            self.added.entry(table).or_default().push(file);
        }
        Ok(())
    }

    /// Bytes of the data files this transaction has added so far.
    pub fn added_bytes(&self) -> u64 {
        self.added.values().flatten().map(|f| f.size).sum()
    }

    /// Writes `batches` as one new data file of `table`.
    pub async fn write_table(&mut self, table: TableName, batches: &[RecordBatch]) -> Result<()> {
        let mut writer = self.table_writer(table)?;
        for batch in batches {
            writer.write(batch)?;
        }
        self.finish_file(writer).await
    }

    /// Writes episode rows.
    pub async fn write_episodes(&mut self, episodes: &[EpisodeRecord]) -> Result<()> {
        self.write_table(TableName::Episodes, &[episodes_to_batch(episodes)?])
            .await
    }

    /// Drops every file the base version has for `table` (to be replaced by files written in
    /// this transaction). If a concurrent commit removed one of them, the commit conflicts.
    pub fn replace_table(&mut self, table: &TableName) {
        let files = self
            .base
            .tables
            .get(table)
            .map(|t| t.files.iter().map(|f| f.path.clone()).collect())
            .unwrap_or_default();
        self.removed.insert(table.clone(), files);
    }

    /// Drops the files `paths` of `table` from the new version (compaction writes their
    /// live rows anew). A file a concurrent commit removed already makes the commit conflict.
    pub fn remove_files(&mut self, table: &TableName, paths: impl IntoIterator<Item = String>) {
        self.removed.entry(table.clone()).or_default().extend(paths);
    }

    /// Marks deleted `episodes` as purged: compaction dropped some of their rows, so they
    /// can no longer be restored. Each must still be deleted in the version the commit lands
    /// on (a concurrent restore is a conflict).
    pub fn purge_episodes(&mut self, episodes: impl IntoIterator<Item = EpisodeId>) {
        self.purged.extend(episodes);
    }

    /// Records the source these changes came from; a commit of a source already in the
    /// store does nothing and says so.
    pub fn record_source(&mut self, source: SourceRecord) {
        self.sources.push(source);
    }

    /// Attaches a named JSON document to the new version (replacing one of the same name).
    pub fn attach(&mut self, name: impl Into<String>, value: serde_json::Value) {
        self.attachments.insert(name.into(), value);
    }

    /// Sets `value` at `path` (object keys) inside the attachment `name` of whichever
    /// version the commit lands on, keeping the rest of it: concurrent writers of different
    /// keys never lose each other's.
    pub fn merge_attachment(
        &mut self,
        name: impl Into<String>,
        path: impl IntoIterator<Item = String>,
        value: serde_json::Value,
    ) {
        self.merges.push((name.into(), path.into_iter().collect(), value));
    }

    /// Stages `edit` for `episodes` (each must be in the version the commit lands on): no data
    /// file is written; the manifest records what the episode's edits add up to, and every
    /// snapshot of it applies them. On a lost race the edit re-applies itself on the winner's
    /// version, so two editors never lose each other's edits.
    pub fn edit_episodes(
        &mut self,
        episodes: Vec<EpisodeId>,
        edit: EpisodeEdit,
        author: Option<String>,
        reason: Option<String>,
    ) -> Result<()> {
        edit.check()?;
        self.edits.push(PendingEdit {
            episodes,
            edit,
            author,
            reason,
        });
        Ok(())
    }

    /// Commits: creates manifest `base + 1` if absent. On a lost race, an append re-applies
    /// itself on the winner's version; a rewrite whose replaced files are gone fails with
    /// [`StoreError::CommitConflict`]. Data files of a failed commit are left for `gc`.
    pub async fn commit(self, message: impl Into<String>) -> Result<CommitOutcome> {
        let message = message.into();
        let mut base = self.base.clone();
        let attempts = self.store.inner.options.commit_retries;
        for _ in 0..attempts {
            for source in &self.sources {
                if let Some(existing) = base.source(&source.sha256) {
                    return Ok(CommitOutcome::AlreadyPresent {
                        version: existing.added_in,
                        sha256: source.sha256.clone(),
                    });
                }
            }
            let next = self.apply(&base, &message)?;
            if self.store.put_manifest(&next).await? {
                tracing::info!(version = next.version, %message, "committed");
                return Ok(CommitOutcome::Committed { version: next.version });
            }
            let latest = self.store.latest_version().await?;
            self.store
                .inner
                .lost_races
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            tracing::debug!(lost_to = latest, "commit lost a race; re-applying");
            base = Arc::new(self.store.manifest(latest).await?);
        }
        Err(StoreError::CommitConflict {
            version: base.version + 1,
            reason: format!("gave up after {attempts} attempts against concurrent writers"),
        })
    }

    fn apply(&self, base: &Manifest, message: &str) -> Result<Manifest> {
        let version = base.version + 1;
        let mut tables = base.tables.clone();
        for (table, paths) in &self.removed {
            let Some(state) = tables.get_mut(table) else {
                if paths.is_empty() {
                    continue;
                }
                return Err(StoreError::CommitConflict {
                    version,
                    reason: format!("table {table} was removed by version {}", base.version),
                });
            };
            for path in paths {
                if !state.files.iter().any(|f| &f.path == path) {
                    return Err(StoreError::CommitConflict {
                        version,
                        reason: format!(
                            "{path} of table {table}, which this commit replaces, was already replaced by version {}",
                            base.version
                        ),
                    });
                }
            }
            state.files.retain(|f| !paths.contains(&f.path));
        }
        for (table, files) in &self.added {
            let state = tables.entry(table.clone()).or_insert_with(|| TableState {
                schema_fingerprint: schema_fingerprint(&schema_for(table)),
                files: Vec::new(),
            });
            // The files added are of this build's layout; earlier files beside them read on.
            state.schema_fingerprint = schema_fingerprint(&schema_for(table));
            let existing: BTreeSet<&EpisodeId> = state
                .files
                .iter()
                .flat_map(|f| f.episodes.iter().map(|s| &s.episode))
                .collect();
            for file in files {
                if let Some(span) = file.episodes.iter().find(|s| existing.contains(&s.episode)) {
                    return Err(StoreError::CommitConflict {
                        version,
                        reason: format!("episode {} already has rows in table {table}", span.episode),
                    });
                }
            }
            state.files.extend(files.iter().cloned().map(|mut f| {
                f.added_in = version;
                f
            }));
        }
        let kind = if !self.removed.is_empty() {
            OperationKind::Rewrite
        } else if self.added.is_empty() && self.sources.is_empty() && !self.edits.is_empty() {
            OperationKind::Edit
        } else {
            OperationKind::Append
        };
        let mut episode_edits = self.apply_edits(base, &tables, version)?;
        for episode in &self.purged {
            match episode_edits.get_mut(episode) {
                Some(curation) if curation.deleted => {
                    curation.purged_in.get_or_insert(version);
                }
                _ => {
                    return Err(StoreError::CommitConflict {
                        version,
                        reason: format!(
                            "episode {episode}, whose rows this compaction drops, is not deleted in version {} (restored meanwhile): compact again",
                            base.version
                        ),
                    });
                }
            }
        }
        let mut sources = base.sources.clone();
        sources.extend(self.sources.iter().cloned().map(|mut s| {
            s.added_in = version;
            s
        }));
        let mut attachments = base.attachments.clone();
        attachments.extend(self.attachments.clone());
        for (name, path, value) in &self.merges {
            let slot = attachments.entry(name.clone()).or_insert(serde_json::Value::Null);
            set_at(slot, path, value.clone());
        }
        Ok(Manifest {
            format_version: FORMAT_VERSION,
            version,
            parent: Some(base.version),
            committed_at: Utc::now(),
            operation: Operation {
                kind,
                message: message.to_owned(),
            },
            tables,
            sources,
            attachments,
            episode_edits,
        })
    }

    /// The base's episode edits with this commit's applied; an episode the version does not
    /// hold is a conflict naming it.
    fn apply_edits(
        &self,
        base: &Manifest,
        tables: &BTreeMap<TableName, TableState>,
        version: u64,
    ) -> Result<BTreeMap<EpisodeId, crate::edits::EpisodeCuration>> {
        let mut out = base.episode_edits.clone();
        if self.edits.is_empty() {
            return Ok(out);
        }
        let stored: BTreeSet<&EpisodeId> = tables
            .get(&TableName::Episodes)
            .map(|t| {
                t.files
                    .iter()
                    .flat_map(|f| f.episodes.iter().map(|s| &s.episode))
                    .collect()
            })
            .unwrap_or_default();
        let at = Utc::now();
        for pending in &self.edits {
            for episode in &pending.episodes {
                if !stored.contains(episode) {
                    return Err(StoreError::CommitConflict {
                        version,
                        reason: format!(
                            "episode {episode}, which this edit changes, is not in version {}",
                            base.version
                        ),
                    });
                }
                let curation = out.entry(episode.clone()).or_default();
                if pending.edit == EpisodeEdit::Restore
                    && let Some(purged) = curation.purged_in
                {
                    return Err(StoreError::EditRefused {
                        edit: "restore",
                        version: base.version,
                        reason: format!(
                            "episode {episode}'s rows were removed by store compact in version {purged}: it can no longer be restored"
                        ),
                    });
                }
                curation.record(EditEntry {
                    version,
                    at,
                    author: pending.author.clone(),
                    reason: pending.reason.clone(),
                    edit: pending.edit.clone(),
                });
            }
        }
        Ok(out)
    }
}

/// Sets `value` at `path` (object keys) under `slot`, making objects of what is not one.
fn set_at(slot: &mut serde_json::Value, path: &[String], value: serde_json::Value) {
    match path.split_first() {
        None => *slot = value,
        Some((key, rest)) => {
            if !slot.is_object() {
                *slot = serde_json::Value::Object(serde_json::Map::new());
            }
            if let Some(object) = slot.as_object_mut() {
                set_at(
                    object.entry(key.clone()).or_insert(serde_json::Value::Null),
                    rest,
                    value,
                );
            }
        }
    }
}
