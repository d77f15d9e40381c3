//! A read-only view of one version: its episodes, frames, media and projections, read through the store handle.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use arrow::array::RecordBatch;
use parquet::arrow::arrow_reader::{RowSelection, RowSelector};

use super::*;
use crate::edits::EpisodeCuration;
use crate::error::{Result, StoreError};
use crate::ids::{EpisodeId, FrameIndex, StreamName, TableName};
use crate::manifest::{DataFile, Manifest, TableState};
use crate::records::{
    ARM_COLUMNS, ArmState, EpisodeRecord, FrameRecord, MediaRecord, VideoSampleRecord, arms_from_batch,
    episodes_from_batch, frames_from_batch, joints_from_batch, media_from_batch, video_from_batch,
};

/// A decoding error of rows read from `file`, named with the file: values that do not
/// parse (a norm-inf quaternion) mean the file is not what was written.
pub(super) fn in_file<T>(file: &DataFile, decoded: Result<T>) -> Result<T> {
    decoded.map_err(|e| match e {
        StoreError::InvalidValue { .. } | StoreError::BadColumn { .. } => StoreError::CorruptDataFile {
            path: file.path.clone(),
            reason: e.to_string(),
        },
        other => other,
    })
}

/// Selects the given (sorted, unique) rows of a file.
pub(super) fn select_rows(rows: &[u64], total: u64) -> RowSelection {
    let mut selectors = Vec::with_capacity(rows.len() * 2 + 1);
    let mut cursor = 0u64;
    for &row in rows {
        if row > cursor {
            selectors.push(RowSelector::skip((row - cursor) as usize));
        }
        selectors.push(RowSelector::select(1));
        cursor = row + 1;
    }
    if total > cursor {
        selectors.push(RowSelector::skip((total - cursor) as usize));
    }
    RowSelection::from(selectors)
}

/// Selects one episode's contiguous rows of a file.
pub(super) fn episode_rows(file: &DataFile, at: &Located) -> RowSelection {
    let mut selectors = Vec::with_capacity(3);
    if at.first_row > 0 {
        selectors.push(RowSelector::skip(at.first_row as usize));
    }
    selectors.push(RowSelector::select(at.rows as usize));
    let rest = file.rows.saturating_sub(at.first_row + at.rows);
    if rest > 0 {
        selectors.push(RowSelector::skip(rest as usize));
    }
    RowSelection::from(selectors)
}

/// Where an episode's rows are in one table.
#[derive(Debug, Clone)]
pub(super) struct Located {
    file: usize,
    first_row: u64,
    rows: u64,
}

/// One frame with the media of every requested stream.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSample {
    /// The frame's row.
    pub frame: FrameRecord,
    /// Its media rows, per requested stream that has one.
    pub media: Vec<(StreamName, MediaRecord)>,
}

/// A read-only view of one version. Everything read through it belongs to that version,
/// whatever is committed meanwhile.
#[derive(Clone)]
pub struct Snapshot {
    pub(super) store: Store,
    pub(super) manifest: Arc<Manifest>,
    pub(super) index: Arc<BTreeMap<TableName, HashMap<EpisodeId, Located>>>,
    /// Whether reads apply the version's episode edits (see [`Snapshot::as_recorded`]).
    pub(super) curated: bool,
}

impl std::fmt::Debug for Snapshot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Snapshot")
            .field("version", &self.manifest.version)
            .finish()
    }
}

impl Snapshot {
    pub(super) fn new(store: Store, manifest: Arc<Manifest>) -> Self {
        let index = manifest
            .tables
            .iter()
            .map(|(table, state)| {
                let spans = state
                    .files
                    .iter()
                    .enumerate()
                    .flat_map(|(file, data)| {
                        data.episodes.iter().map(move |span| {
                            (
                                span.episode.clone(),
                                Located {
                                    file,
                                    first_row: span.first_row,
                                    rows: span.rows,
                                },
                            )
                        })
                    })
                    .collect();
                (table.clone(), spans)
            })
            .collect();
        Snapshot {
            store,
            manifest,
            index: Arc::new(index),
            curated: true,
        }
    }

    /// The same version as written, without its episode edits: deleted episodes readable,
    /// fields as ingested. For stages that rewrite the episodes table (metrics), `verify`
    /// and `restore`; every other reader keeps the curated view.
    pub fn as_recorded(&self) -> Snapshot {
        Snapshot {
            curated: false,
            ..self.clone()
        }
    }

    /// What the edits of `episode` add up to in this version (none where it was never edited).
    pub fn curation(&self, episode: &EpisodeId) -> Option<&EpisodeCuration> {
        self.manifest.episode_edits.get(episode)
    }

    /// Whether reads of this snapshot leave `episode` out (a tombstone in a curated view).
    pub fn is_deleted(&self, episode: &EpisodeId) -> bool {
        self.curated && self.curation(episode).is_some_and(|c| c.deleted)
    }

    /// The episodes deleted in this version, with their curation.
    pub fn deleted_episodes(&self) -> impl Iterator<Item = (&EpisodeId, &EpisodeCuration)> {
        self.manifest.episode_edits.iter().filter(|(_, c)| c.deleted)
    }

    /// Records as read from the table, made what this view shows: deleted ones left out,
    /// edited fields applied (as written where the view is [`Snapshot::as_recorded`]).
    pub fn curate(&self, records: Vec<EpisodeRecord>) -> Vec<EpisodeRecord> {
        if !self.curated || self.manifest.episode_edits.is_empty() {
            return records;
        }
        records
            .into_iter()
            .filter_map(|mut record| match self.curation(&record.id) {
                Some(c) if c.deleted => None,
                Some(c) => {
                    c.apply(&mut record);
                    Some(record)
                }
                None => Some(record),
            })
            .collect()
    }

    fn deleted_error(&self, episode: &EpisodeId) -> Option<StoreError> {
        if !self.is_deleted(episode) {
            return None;
        }
        let last = self.curation(episode).and_then(|c| {
            c.history
                .iter()
                .rev()
                .find(|e| e.edit == crate::edits::EpisodeEdit::Delete)
        });
        Some(StoreError::EpisodeDeleted {
            episode: episode.to_string(),
            version: self.version(),
            deleted_in: last.map_or(self.version(), |e| e.version),
            reason: last.and_then(|e| e.reason.clone()),
        })
    }

    /// The version this snapshot reads.
    pub fn version(&self) -> u64 {
        self.manifest.version
    }

    /// Its manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The store it reads.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Names of the media streams that have a table in this version.
    pub fn media_streams(&self) -> Vec<StreamName> {
        self.manifest
            .tables
            .keys()
            .filter_map(|t| match t {
                TableName::Media(stream) => Some(stream.clone()),
                _ => None,
            })
            .collect()
    }

    /// Names of the streams whose recorded video samples this version keeps.
    pub fn video_streams(&self) -> Vec<StreamName> {
        self.manifest
            .tables
            .keys()
            .filter_map(|t| match t {
                TableName::Video(stream) => Some(stream.clone()),
                _ => None,
            })
            .collect()
    }

    fn table(&self, table: &TableName) -> Result<(&TableState, &HashMap<EpisodeId, Located>)> {
        match (self.manifest.tables.get(table), self.index.get(table)) {
            (Some(state), Some(index)) => Ok((state, index)),
            _ => Err(StoreError::UnknownTable {
                table: table.to_string(),
                version: self.version(),
            }),
        }
    }

    /// Every batch of a table, file by file.
    pub async fn scan_table(&self, table: &TableName) -> Result<Vec<RecordBatch>> {
        let Some(state) = self.manifest.tables.get(table) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for file in &state.files {
            let batches = self.store.read_file(&table.to_string(), file, None).await?;
            out.extend(self.without_deleted(file, batches)?);
        }
        Ok(out)
    }

    /// A whole file's batches without the rows of deleted episodes (found by the file's
    /// episode spans, so no column is decoded for it).
    fn without_deleted(&self, file: &DataFile, batches: Vec<RecordBatch>) -> Result<Vec<RecordBatch>> {
        rows_without(file, batches, |e| self.is_deleted(e))
    }

    /// All episodes of this version.
    pub async fn episodes(&self) -> Result<Vec<EpisodeRecord>> {
        let Some(state) = self.manifest.tables.get(&TableName::Episodes) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for file in &state.files {
            for batch in self.store.read_file("episodes", file, None).await? {
                out.extend(in_file(file, episodes_from_batch(&batch))?);
            }
        }
        Ok(self.curate(out))
    }

    /// The episode row of `episode`.
    pub async fn episode(&self, episode: &EpisodeId) -> Result<EpisodeRecord> {
        if let Some(deleted) = self.deleted_error(episode) {
            return Err(deleted);
        }
        let batches = self.scan_episode(&TableName::Episodes, episode).await?;
        batches
            .iter()
            .map(episodes_from_batch)
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .flatten()
            .next()
            .map(|mut record| {
                if let Some(c) = self.curation(episode).filter(|_| self.curated) {
                    c.apply(&mut record);
                }
                record
            })
            .ok_or_else(|| self.not_found(episode))
    }

    fn not_found(&self, episode: &EpisodeId) -> StoreError {
        StoreError::EpisodeNotFound {
            episode: episode.to_string(),
            version: self.version(),
        }
    }

    fn locate(&self, table: &TableName, episode: &EpisodeId) -> Result<(&DataFile, Located)> {
        if let Some(deleted) = self.deleted_error(episode) {
            return Err(deleted);
        }
        let (state, index) = self.table(table)?;
        let located = index.get(episode).ok_or_else(|| self.not_found(episode))?;
        let file = state.files.get(located.file).ok_or_else(|| self.not_found(episode))?;
        Ok((file, located.clone()))
    }

    /// Whether `table` exists in this snapshot and holds rows of `episode`.
    pub fn has_rows(&self, table: &TableName, episode: &EpisodeId) -> bool {
        self.locate(table, episode).is_ok()
    }

    /// The rows of one episode in one table, reading only the pages that hold them.
    pub async fn scan_episode(&self, table: &TableName, episode: &EpisodeId) -> Result<Vec<RecordBatch>> {
        let (file, at) = self.locate(table, episode)?;
        self.store
            .read_file(&table.to_string(), file, Some(episode_rows(file, &at)))
            .await
    }

    /// All frames of one episode as typed rows.
    pub async fn frames(&self, episode: &EpisodeId) -> Result<Vec<FrameRecord>> {
        let (file, _) = self.locate(&TableName::Frames, episode)?;
        let mut out = Vec::new();
        for batch in self.scan_episode(&TableName::Frames, episode).await? {
            out.extend(in_file(file, frames_from_batch(&batch))?);
        }
        Ok(out)
    }

    /// All media rows of one episode's stream.
    pub async fn media(&self, stream: &StreamName, episode: &EpisodeId) -> Result<Vec<MediaRecord>> {
        let mut out = Vec::new();
        for batch in self.scan_episode(&TableName::Media(stream.clone()), episode).await? {
            out.extend(media_from_batch(&batch)?);
        }
        Ok(out)
    }

    /// The recorded video stream of one episode: its compressed samples in decode order, as
    /// the recorder wrote them; empty where this version holds none for it (image sources,
    /// stores written before layout 6).
    pub async fn video_samples(&self, stream: &StreamName, episode: &EpisodeId) -> Result<Vec<VideoSampleRecord>> {
        let table = TableName::Video(stream.clone());
        if !self.has_rows(&table, episode) {
            return Ok(Vec::new());
        }
        let (file, _) = self.locate(&table, episode)?;
        let mut out = Vec::new();
        for batch in self.scan_episode(&table, episode).await? {
            out.extend(in_file(file, video_from_batch(&batch))?);
        }
        Ok(out)
    }

    /// Takes arbitrary frames with the media of `streams`, reading only the pages that hold them.
    /// Results come back in request order; a frame without a row in a stream gets no entry
    /// for that stream.
    pub async fn take(&self, requests: &[(EpisodeId, FrameIndex)], streams: &[StreamName]) -> Result<Vec<FrameSample>> {
        // Every table's pages are fetched at once: each read waits on its own I/O.
        let frames_table = TableName::Frames;
        let media_tables: Vec<TableName> = streams.iter().map(|s| TableName::Media(s.clone())).collect();
        let (frames, media_rows) = futures::future::try_join(
            self.take_rows(&frames_table, requests, true, None),
            futures::future::try_join_all(
                media_tables
                    .iter()
                    .map(|table| self.take_rows(table, requests, false, None)),
            ),
        )
        .await?;
        // Frames are required: every request has its row (or take_rows failed).
        let frames: Vec<FrameRecord> = frames
            .into_iter()
            .zip(requests)
            .map(|(batch, (episode, frame))| {
                let batch = batch.ok_or_else(|| self.not_found(episode))?;
                frames_from_batch(&batch)?
                    .into_iter()
                    .next()
                    .ok_or_else(|| StoreError::FrameOutOfRange {
                        episode: episode.to_string(),
                        frame: frame.0,
                        frames: 0,
                    })
            })
            .collect::<Result<_>>()?;
        let mut media_per_stream: Vec<(StreamName, Vec<Option<RecordBatch>>)> =
            streams.iter().cloned().zip(media_rows).collect();
        let mut out = Vec::with_capacity(frames.len());
        for (k, frame) in frames.into_iter().enumerate() {
            let mut media = Vec::new();
            for (stream, rows) in &mut media_per_stream {
                if let Some(Some(batch)) = rows.get(k)
                    && let Some(record) = media_from_batch(batch)?.into_iter().next()
                {
                    media.push((stream.clone(), record));
                }
            }
            out.push(FrameSample { frame, media });
        }
        Ok(out)
    }

    /// Takes arbitrary rows of `table`, decoding only `columns`: one single-row batch per
    /// request, in request order, `None` where the episode has no row there (a stream it
    /// lacks). The frames table must hold every requested frame.
    pub async fn take_columns(
        &self,
        table: &TableName,
        requests: &[(EpisodeId, FrameIndex)],
        columns: &[&str],
    ) -> Result<Vec<Option<RecordBatch>>> {
        let required = *table == TableName::Frames;
        self.take_rows(table, requests, required, Some(columns)).await
    }

    /// The rows of one episode in one table, decoding only `columns`.
    pub async fn episode_columns(
        &self,
        table: &TableName,
        episode: &EpisodeId,
        columns: &[&str],
    ) -> Result<Vec<RecordBatch>> {
        let (file, at) = self.locate(table, episode)?;
        self.store
            .read_file_columns(&table.to_string(), file, Some(episode_rows(file, &at)), Some(columns))
            .await
    }

    /// Every frame's arm states of one episode, decoding only the pose columns (no force
    /// fields, joints or wrenches): what action chunks and trajectory metrics need.
    pub async fn arm_tracks(&self, episode: &EpisodeId) -> Result<Vec<Vec<ArmState>>> {
        let (file, _) = self.locate(&TableName::Frames, episode)?;
        let batches = self.episode_columns(&TableName::Frames, episode, &ARM_COLUMNS).await?;
        let mut out = Vec::with_capacity(batches.iter().map(RecordBatch::num_rows).sum());
        for batch in &batches {
            out.extend(in_file(file, arms_from_batch(batch))?);
        }
        Ok(out)
    }

    /// Every frame's joint positions of one episode (`None` where a frame has none),
    /// decoding only that column.
    pub async fn joint_tracks(&self, episode: &EpisodeId) -> Result<Vec<Option<Vec<f32>>>> {
        let batches = self
            .episode_columns(&TableName::Frames, episode, &["joint_positions"])
            .await?;
        let mut out = Vec::with_capacity(batches.iter().map(RecordBatch::num_rows).sum());
        for batch in &batches {
            out.extend(joints_from_batch(batch)?);
        }
        Ok(out)
    }

    /// One single-row batch per request, in request order. Missing rows are errors when
    /// `required` (a data file returning fewer rows than selected is corrupt), otherwise
    /// `None`.
    async fn take_rows(
        &self,
        table: &TableName,
        requests: &[(EpisodeId, FrameIndex)],
        required: bool,
        columns: Option<&[&str]>,
    ) -> Result<Vec<Option<RecordBatch>>> {
        let mut out: Vec<Option<RecordBatch>> = vec![None; requests.len()];
        let (state, _) = match self.table(table) {
            Ok(found) => found,
            Err(e) if required => return Err(e),
            Err(_) => return Ok(out),
        };
        // file -> (row in file, request positions)
        let mut per_file: BTreeMap<usize, BTreeMap<u64, Vec<usize>>> = BTreeMap::new();
        for (position, (episode, frame)) in requests.iter().enumerate() {
            let located = match self.locate(table, episode) {
                Ok((_, located)) => located,
                Err(e) if required => return Err(e),
                Err(_) => continue,
            };
            if u64::from(frame.0) >= located.rows {
                if required {
                    return Err(StoreError::FrameOutOfRange {
                        episode: episode.to_string(),
                        frame: frame.0,
                        frames: located.rows,
                    });
                }
                continue;
            }
            per_file
                .entry(located.file)
                .or_default()
                .entry(located.first_row + u64::from(frame.0))
                .or_default()
                .push(position);
        }
        for (file_index, rows) in per_file {
            let Some(file) = state.files.get(file_index) else {
                continue;
            };
            let wanted: Vec<u64> = rows.keys().copied().collect();
            let batches = self
                .store
                .read_file_columns(&table.to_string(), file, Some(select_rows(&wanted, file.rows)), columns)
                .await?;
            let mut taken = Vec::with_capacity(wanted.len());
            for batch in batches {
                for row in 0..batch.num_rows() {
                    taken.push(batch.slice(row, 1));
                }
            }
            if taken.len() != wanted.len() {
                return Err(StoreError::CorruptDataFile {
                    path: file.path.clone(),
                    reason: format!("{} of {} selected rows came back", taken.len(), wanted.len()),
                });
            }
            for (batch, positions) in taken.into_iter().zip(rows.values()) {
                for &position in positions {
                    if let Some(slot) = out.get_mut(position) {
                        *slot = Some(batch.clone());
                    }
                }
            }
        }
        Ok(out)
    }
}

/// `batches` (the whole of `file`, in order) without the rows of the episodes `drop` names,
/// found by the file's episode spans, so no column is decoded for it.
pub(crate) fn rows_without(
    file: &DataFile,
    batches: Vec<RecordBatch>,
    drop: impl Fn(&EpisodeId) -> bool,
) -> Result<Vec<RecordBatch>> {
    if !file.episodes.iter().any(|s| drop(&s.episode)) {
        return Ok(batches);
    }
    let dropped: Vec<std::ops::Range<u64>> = file
        .episodes
        .iter()
        .filter(|s| drop(&s.episode))
        .map(|s| s.first_row..s.first_row + s.rows)
        .collect();
    let mut out = Vec::with_capacity(batches.len());
    let mut offset = 0u64;
    for batch in batches {
        let rows = batch.num_rows() as u64;
        let mask: arrow::array::BooleanArray = (offset..offset + rows)
            .map(|r| Some(!dropped.iter().any(|d| d.contains(&r))))
            .collect();
        offset += rows;
        let kept = arrow::compute::filter_record_batch(&batch, &mask).map_err(|e| StoreError::CorruptDataFile {
            path: file.path.clone(),
            reason: e.to_string(),
        })?;
        if kept.num_rows() > 0 {
            out.push(kept);
        }
    }
    Ok(out)
}
