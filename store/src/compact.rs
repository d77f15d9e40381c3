//! `store compact`: the files whose rows are mostly those of deleted episodes rewritten
//! without them, as one commit. Earlier versions keep the old files (until `gc`'s retention
//! lets them go); the deleted episodes whose rows were dropped are marked purged and can no
//! longer be restored.

use std::collections::BTreeSet;
use std::time::Duration;

use chrono::{DateTime, Utc};
use serde::Serialize;

use crate::edits::{EpisodeCuration, EpisodeEdit};
use crate::error::Result;
use crate::ids::{EpisodeId, TableName};
use crate::manifest::DataFile;
use crate::store::{CommitOutcome, Store};

/// What to compact.
#[derive(Debug, Clone)]
pub struct CompactRequest {
    /// Rewrite a file when at least this fraction of its rows belong to deleted episodes.
    pub min_deleted_fraction: f64,
    /// Only episodes deleted at least this long ago (a window in which a delete is undone
    /// by a restore).
    pub older_than: Duration,
    /// Say what would be rewritten; commit nothing.
    pub dry_run: bool,
}

/// The documented defaults: files half of whose rows are deleted, deletes a week old.
pub const DEFAULT_MIN_DELETED_FRACTION: f64 = 0.5;
/// A week.
pub const DEFAULT_COMPACT_AFTER: Duration = Duration::from_secs(7 * 24 * 3600);

impl Default for CompactRequest {
    fn default() -> Self {
        CompactRequest {
            min_deleted_fraction: DEFAULT_MIN_DELETED_FRACTION,
            older_than: DEFAULT_COMPACT_AFTER,
            dry_run: false,
        }
    }
}

/// One file rewritten.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CompactedFile {
    /// Its table.
    pub table: String,
    /// The file replaced.
    pub path: String,
    /// Its rows.
    pub rows: u64,
    /// The deleted episodes' rows dropped from it.
    pub dropped_rows: u64,
    /// Its bytes.
    pub bytes: u64,
}

/// What a compaction did (or, for a dry run, would do).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CompactReport {
    /// The version compacted.
    pub base_version: u64,
    /// The version committed (none: a dry run, or nothing to rewrite).
    pub committed: Option<u64>,
    /// The files rewritten.
    pub files: Vec<CompactedFile>,
    /// Deleted episodes whose rows were dropped (no longer restorable).
    pub purged: Vec<String>,
    /// Deleted episodes left alone: deleted more recently than `older_than`.
    pub too_recent: usize,
    /// Bytes of the files replaced, and of the files written instead.
    pub bytes_before: u64,
    /// Bytes written.
    pub bytes_after: u64,
    /// Whether this was a dry run.
    pub dry_run: bool,
}

/// When the episode was last deleted.
fn deleted_at(curation: &EpisodeCuration) -> Option<DateTime<Utc>> {
    curation
        .history
        .iter()
        .rev()
        .find(|e| e.edit == EpisodeEdit::Delete)
        .map(|e| e.at)
}

/// The rows of `file` that belong to `purgeable` episodes.
fn dropped_rows(file: &DataFile, purgeable: &BTreeSet<EpisodeId>) -> u64 {
    file.episodes
        .iter()
        .filter(|s| purgeable.contains(&s.episode))
        .map(|s| s.rows)
        .sum()
}

/// Rewrites the files of the latest version whose rows are mostly deleted episodes' (by
/// `request.min_deleted_fraction`) without those rows, as one commit.
pub async fn compact(store: &Store, request: &CompactRequest) -> Result<CompactReport> {
    let snapshot = store.snapshot(None).await?;
    let cutoff = Utc::now() - chrono::Duration::from_std(request.older_than).unwrap_or(chrono::Duration::MAX);
    let mut purgeable = BTreeSet::new();
    let mut too_recent = 0;
    for (id, curation) in snapshot.deleted_episodes() {
        match deleted_at(curation) {
            Some(at) if at <= cutoff => {
                purgeable.insert(id.clone());
            }
            _ => too_recent += 1,
        }
    }
    let mut candidates: Vec<(TableName, DataFile, u64)> = Vec::new();
    for (table, state) in &snapshot.manifest().tables {
        for file in &state.files {
            let dropped = dropped_rows(file, &purgeable);
            if dropped > 0 && dropped as f64 >= request.min_deleted_fraction * file.rows as f64 {
                candidates.push((table.clone(), file.clone(), dropped));
            }
        }
    }
    let purged: BTreeSet<EpisodeId> = candidates
        .iter()
        .flat_map(|(_, file, _)| file.episodes.iter().map(|s| &s.episode))
        .filter(|e| purgeable.contains(*e))
        .cloned()
        .collect();
    let mut report = CompactReport {
        base_version: snapshot.version(),
        committed: None,
        files: candidates
            .iter()
            .map(|(table, file, dropped)| CompactedFile {
                table: table.to_string(),
                path: file.path.clone(),
                rows: file.rows,
                dropped_rows: *dropped,
                bytes: file.size,
            })
            .collect(),
        purged: purged.iter().map(ToString::to_string).collect(),
        too_recent,
        bytes_before: candidates.iter().map(|(_, f, _)| f.size).sum(),
        bytes_after: 0,
        dry_run: request.dry_run,
    };
    if request.dry_run || candidates.is_empty() {
        return Ok(report);
    }
    let mut txn = store.begin().await?;
    for (table, file, _) in &candidates {
        let name = table.to_string();
        let batches = store.read_file(&name, file, None).await?;
        let kept = crate::store::rows_without(file, batches, |e| purgeable.contains(e))?;
        // A file of deleted episodes only is dropped, not replaced by an empty one.
        if kept.iter().any(|b| b.num_rows() > 0) {
            let mut writer = txn.table_writer(table.clone())?;
            for batch in &kept {
                writer.write(&crate::schema::conform(table, batch)?)?;
            }
            let before = txn.added_bytes();
            txn.finish_file(writer).await?;
            report.bytes_after += txn.added_bytes() - before;
        }
        txn.remove_files(table, [file.path.clone()]);
    }
    txn.purge_episodes(purged);
    let message = format!(
        "store compact: {} files rewritten without the rows of {} deleted episodes ({} -> {} bytes)",
        report.files.len(),
        report.purged.len(),
        report.bytes_before,
        report.bytes_after
    );
    if let CommitOutcome::Committed { version } = txn.commit(message).await? {
        report.committed = Some(version);
    }
    Ok(report)
}
