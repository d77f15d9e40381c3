//! `touchline merge`: the episodes of another store brought into this one as one commit.
//!
//! The other store is read as curated (its deleted episodes stay behind; its relabels are
//! the merged episodes' values, its tags and notes come along as edits of the merge commit).
//! A source this store already holds is recognised by its sha256 and adds nothing, so a merge
//! twice is a no-op. Each table's rows of the merged episodes are copied into new files of
//! this store (their checksums recomputed; files of an earlier layout read with the columns
//! appended since as nulls), the image streams renamed through the stream map.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use serde::Serialize;

use crate::curate::EpisodeSelection;
use crate::edits::EpisodeEdit;
use crate::error::{Result, StoreError};
use crate::ids::{EpisodeId, StreamName, TableName};
use crate::manifest::SourceRecord;
use crate::records::EpisodeRecord;
use crate::store::{CommitOutcome, Snapshot, Store};
use crate::writer::TableWriter;

/// What to merge and how.
#[derive(Debug, Clone, Default)]
pub struct MergeRequest {
    /// Which of the other store's episodes (default: all of its live episodes).
    pub selection: EpisodeSelection,
    /// Image streams renamed on the way in: `old -> new` (the other store's name first).
    pub streams: BTreeMap<StreamName, StreamName>,
    /// Tasks renamed on the way in: `old -> new`.
    pub tasks: BTreeMap<String, String>,
    /// Who merges (the tags' and notes' edits name them).
    pub author: Option<String>,
    /// Say what would be merged; commit nothing.
    pub dry_run: bool,
}

/// What a merge did (or, for a dry run, would do).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MergeReport {
    /// The other store.
    pub from: String,
    /// Its version read.
    pub from_version: u64,
    /// This store's version the merge was made on.
    pub base_version: u64,
    /// The version committed (none: a dry run, or nothing new).
    pub committed: Option<u64>,
    /// The episodes merged (or to be merged).
    pub episodes: Vec<String>,
    /// Sources merged.
    pub sources: usize,
    /// Episodes left out because this store holds their source already.
    pub already_present: Vec<String>,
    /// Rows copied per table of this store.
    pub rows: BTreeMap<String, u64>,
    /// Whether this was a dry run.
    pub dry_run: bool,
}

fn refused(field: &'static str, expected: impl Into<String>, got: impl Into<String>) -> StoreError {
    StoreError::InvalidValue {
        field,
        expected: expected.into(),
        got: got.into(),
    }
}

/// The episodes of `other` that `request` picks and `target` does not hold yet, with the
/// sources they come from; refuses selections and maps that cannot apply.
struct Plan {
    episodes: Vec<EpisodeRecord>,
    sources: Vec<SourceRecord>,
    already: Vec<String>,
}

async fn plan(target: &Snapshot, other: &Snapshot, request: &MergeRequest) -> Result<Plan> {
    let live = other.episodes().await?;
    let picked = request.selection.select(&live, other.version())?;
    let streams: BTreeSet<&StreamName> = live.iter().flat_map(|e| e.media_streams.iter()).collect();
    for old in request.streams.keys() {
        if !streams.contains(old) {
            return Err(refused(
                "--map-stream",
                format!(
                    "a stream of the other store ({})",
                    streams.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
                ),
                old.to_string(),
            ));
        }
    }
    let mine: HashMap<EpisodeId, EpisodeRecord> = target
        .as_recorded()
        .episodes()
        .await?
        .into_iter()
        .map(|e| (e.id.clone(), e))
        .collect();
    let (mut episodes, mut already) = (Vec::new(), Vec::new());
    let mut sources: BTreeMap<String, SourceRecord> = BTreeMap::new();
    for record in picked {
        if target.manifest().source(&record.source_sha256).is_some() {
            already.push(record.id.to_string());
            continue;
        }
        if let Some(existing) = mine.get(&record.id) {
            // The same id from other bytes: two recordings cannot share an identity.
            return Err(refused(
                "episode_id",
                format!(
                    "an id this store does not hold ({} is from source {})",
                    existing.id, existing.source_name
                ),
                format!("{} from source {}", record.id, record.source_name),
            ));
        }
        let mut record = record.clone();
        rename_streams(&mut record, &request.streams)?;
        if let Some(task) = request.tasks.get(&record.task) {
            record.task.clone_from(task);
        }
        let source = other.manifest().source(&record.source_sha256).cloned().ok_or_else(|| {
            refused(
                "sources",
                "a source record for every episode of the other store",
                format!("none for {} ({})", record.id, record.source_sha256),
            )
        })?;
        let entry = sources.entry(source.sha256.clone()).or_insert_with(|| SourceRecord {
            episodes: Vec::new(),
            ..source
        });
        entry.episodes.push(record.id.clone());
        episodes.push(record);
    }
    Ok(Plan {
        episodes,
        sources: sources.into_values().collect(),
        already,
    })
}

/// Applies the stream map to one episode; two of its streams may not become one.
fn rename_streams(record: &mut EpisodeRecord, map: &BTreeMap<StreamName, StreamName>) -> Result<()> {
    let renamed: Vec<StreamName> = record
        .media_streams
        .iter()
        .map(|s| map.get(s).cloned().unwrap_or_else(|| s.clone()))
        .collect();
    let distinct: BTreeSet<&StreamName> = renamed.iter().collect();
    if distinct.len() != renamed.len() {
        return Err(refused(
            "--map-stream",
            format!("distinct stream names for episode {}", record.id),
            renamed.iter().map(ToString::to_string).collect::<Vec<_>>().join(", "),
        ));
    }
    record.media_streams = renamed;
    Ok(())
}

/// This store's table for the other store's `table`, with streams renamed.
fn renamed_table(table: &TableName, map: &BTreeMap<StreamName, StreamName>) -> TableName {
    let rename = |s: &StreamName| map.get(s).cloned().unwrap_or_else(|| s.clone());
    match table {
        TableName::Media(s) => TableName::Media(rename(s)),
        TableName::Video(s) => TableName::Video(rename(s)),
        TableName::Embeddings { stream, encoder } => TableName::Embeddings {
            stream: rename(stream),
            encoder: encoder.clone(),
        },
        other => other.clone(),
    }
}

/// Merges `other`'s episodes into `target` as one commit (docs/CURATION.md, "Merge").
pub async fn merge_store(target: &Store, other: &Snapshot, request: &MergeRequest) -> Result<MergeReport> {
    let base = target.snapshot(None).await?;
    let plan = plan(&base, other, request).await?;
    let mut report = MergeReport {
        from: other.store().location().to_owned(),
        from_version: other.version(),
        base_version: base.version(),
        committed: None,
        episodes: plan.episodes.iter().map(|e| e.id.to_string()).collect(),
        sources: plan.sources.len(),
        already_present: plan.already,
        rows: BTreeMap::new(),
        dry_run: request.dry_run,
    };
    if request.dry_run || plan.episodes.is_empty() {
        return Ok(report);
    }
    let mut txn = target.begin().await?;
    // One writer per table of this store: the merged rows of a table go into one new file.
    let mut writers: BTreeMap<TableName, TableWriter> = BTreeMap::new();
    for (table, _) in other
        .manifest()
        .tables
        .iter()
        .filter(|(t, _)| **t != TableName::Episodes)
    {
        let into = renamed_table(table, &request.streams);
        for episode in &plan.episodes {
            if !other.has_rows(table, &episode.id) {
                continue;
            }
            let writer = match writers.entry(into.clone()) {
                std::collections::btree_map::Entry::Occupied(slot) => slot.into_mut(),
                std::collections::btree_map::Entry::Vacant(slot) => slot.insert(txn.table_writer(into.clone())?),
            };
            for batch in other.scan_episode(table, &episode.id).await? {
                let batch = crate::schema::conform(&into, &batch)?;
                *report.rows.entry(into.to_string()).or_default() += batch.num_rows() as u64;
                writer.write(&batch)?;
            }
        }
    }
    for (_, writer) in writers {
        txn.finish_file(writer).await?;
    }
    txn.write_episodes(&plan.episodes).await?;
    report
        .rows
        .insert(TableName::Episodes.to_string(), plan.episodes.len() as u64);
    for source in plan.sources {
        txn.record_source(source);
    }
    carry_curation(&mut txn, other, &plan.episodes, request)?;
    let message = format!(
        "merge {} version {} ({} episodes from {} sources)",
        report.from,
        report.from_version,
        report.episodes.len(),
        report.sources
    );
    match txn.commit(message).await? {
        CommitOutcome::Committed { version } => report.committed = Some(version),
        // A concurrent merge of the same store won: nothing new to add.
        CommitOutcome::AlreadyPresent { .. } => {}
    }
    Ok(report)
}

/// The other store's tags and notes of the merged episodes, as edits of the merge commit
/// (their other edits are already the merged rows' values).
fn carry_curation(
    txn: &mut crate::store::Transaction,
    other: &Snapshot,
    episodes: &[EpisodeRecord],
    request: &MergeRequest,
) -> Result<()> {
    let mut by_tags: BTreeMap<Vec<crate::edits::Tag>, Vec<EpisodeId>> = BTreeMap::new();
    for episode in episodes {
        let Some(curation) = other.curation(&episode.id) else {
            continue;
        };
        if !curation.tags.is_empty() {
            by_tags
                .entry(curation.tags.iter().cloned().collect())
                .or_default()
                .push(episode.id.clone());
        }
        if let Some(note) = &curation.note {
            txn.edit_episodes(
                vec![episode.id.clone()],
                EpisodeEdit::Note { note: note.clone() },
                request.author.clone(),
                Some("merged".into()),
            )?;
        }
    }
    for (tags, ids) in by_tags {
        txn.edit_episodes(
            ids,
            EpisodeEdit::Tag {
                add: tags,
                remove: Vec::new(),
            },
            request.author.clone(),
            Some("merged".into()),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(name: &str) -> StreamName {
        StreamName::new(name).unwrap()
    }

    #[test]
    fn streams_rename_in_their_tables_and_may_not_collide() {
        let map = BTreeMap::from([(stream("cam0"), stream("wrist"))]);
        assert_eq!(
            renamed_table(&TableName::Media(stream("cam0")), &map),
            TableName::Media(stream("wrist"))
        );
        assert_eq!(renamed_table(&TableName::Frames, &map), TableName::Frames);
        assert_eq!(
            renamed_table(
                &TableName::Embeddings {
                    stream: stream("cam0"),
                    encoder: stream("dinov2")
                },
                &map
            ),
            TableName::Embeddings {
                stream: stream("wrist"),
                encoder: stream("dinov2")
            }
        );
        let mut record = EpisodeRecord {
            media_streams: vec![stream("cam0"), stream("wrist")],
            ..touchline_record()
        };
        let err = rename_streams(&mut record, &map).unwrap_err().to_string();
        assert!(err.contains("--map-stream") && err.contains("wrist, wrist"), "{err}");
        let mut record = EpisodeRecord {
            media_streams: vec![stream("cam0"), stream("tactile")],
            ..touchline_record()
        };
        rename_streams(&mut record, &map).unwrap();
        assert_eq!(record.media_streams, vec![stream("wrist"), stream("tactile")]);
    }

    fn touchline_record() -> EpisodeRecord {
        EpisodeRecord {
            id: EpisodeId::new("tacumi-000000000000-000").unwrap(),
            system: crate::ids::CollectionSystem::TacUmi,
            task: "wipe".into(),
            operator: None,
            source_sha256: "ab".repeat(32),
            source_name: "a".into(),
            fps: 30.0,
            frame_count: 1,
            duration_s: 0.0,
            arms: 1,
            valid: true,
            invalid_reason: None,
            success: None,
            joint_names: vec![],
            force_sensors: vec![],
            media_streams: vec![],
            quality: None,
            joint_quality: None,
            robot_type: None,
            recorded_state_names: None,
            recorded_action_names: None,
            tags: Vec::new(),
        }
    }
}
