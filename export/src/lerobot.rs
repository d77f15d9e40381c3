//! `export_lerobot`: a selection of a store version as a LeRobot v3.0 dataset.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, Int64Array, ListArray, RecordBatch, StringArray};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;
use touchline_store::{CpuTask, EpisodeRecord, Snapshot, TableName, UseKind, spawn_cpu};

use crate::error::{ExportError, Result};
use crate::layout::{
    AV1_MIN_PSNR_DB, AV1_QUANTIZER, CHUNKS_SIZE, Encode, EpisodeBatch, EpisodeRows, ImageSize, Layout, VideoFeature,
    frame_size, keeps_recorded,
};
use crate::options::{ExportOptions, ExportReport, lineage_of, register, select_episodes};
use crate::output::{OutputKind, check_out, dir_bytes, publish, staging_dir};
use crate::stats::{FeatureStats, StatsShape, count_pixels, sample_indices};
use crate::video::{ClosedFile, Placed, StreamVideos, VIDEO_FILE_MB};

/// lerobot's `DEFAULT_DATA_FILE_SIZE_IN_MB`: a data file is closed once it is this large.
const DATA_FILE_MB: u64 = 100;

/// Writes the selected episodes of `snapshot` as a LeRobot v3.0 dataset at `options.out`:
/// under a temporary name beside it, renamed into place once every file is written, so an
/// export that fails or is killed leaves nothing that looks like a dataset. `progress` is
/// called with (episodes written, episodes selected).
pub async fn export_lerobot(
    snapshot: &Snapshot,
    options: &ExportOptions,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
) -> Result<ExportReport> {
    let started = Instant::now();
    let all = snapshot.episodes().await?;
    let selected = select_episodes(&all, snapshot.version(), options)?;
    let refs: Vec<&EpisodeRecord> = selected.iter().collect();
    // Poses where the frames have them (the first frame of the first episode tells: a frame
    // has poses for all of its arms or for none).
    let posed = match selected.first() {
        Some(e) => snapshot
            .arm_tracks(&e.id)
            .await?
            .first()
            .is_some_and(|arms| arms.iter().all(|a| a.base_from_ee.is_some())),
        None => false,
    };
    let mut layout = Layout::of(&refs, posed)?;
    if options.image_size == ImageSize::Original {
        choose_videos(snapshot, &selected, &mut layout).await?;
    }
    let mut notes = Vec::new();
    if options.encode == Encode::Av1 {
        notes.extend(choose_encoded(snapshot, &selected, &mut layout, options.image_size).await?);
    }
    check_out(&options.out, options.overwrite, OutputKind::Dataset, snapshot.store())?;
    let staging = staging_dir(&options.out)?;
    let result = write_dataset(snapshot, options, &selected, &mut layout, &staging, notes, progress).await;
    let (frames, tasks, notes) = match result {
        Ok(done) => done,
        Err(e) => {
            // Nothing half-written stays behind.
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    let lineage = lineage_of(snapshot, &selected);
    let lineage_file = staging.join(LINEAGE_FILE);
    if let Err(e) = write_json(&lineage_file, &json!({ "lineage": &lineage })) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    let bytes = dir_bytes(&staging);
    publish(&staging, &options.out)?;
    let mut notes = notes;
    register(snapshot, UseKind::LerobotExport, &options.out, &lineage, &mut notes).await;
    let robot_type = robot_type(&selected);
    Ok(ExportReport {
        out: options.out.clone(),
        version: snapshot.version(),
        episodes: selected.len(),
        frames,
        bytes,
        seconds: started.elapsed().as_secs_f64(),
        tasks,
        robot_type,
        features: layout
            .features()
            .as_object()
            .map(|o| o.keys().cloned().collect())
            .unwrap_or_default(),
        notes,
        lineage,
    })
}

/// Where a LeRobot export records the store, version and episodes it was made from (a file
/// of its own: lerobot reads `info.json` and would not expect touchline's keys there).
pub const LINEAGE_FILE: &str = "meta/touchline.json";

/// The streams whose recordings every selected episode kept become video features (the
/// recorded stream re-muxed); the others stay image features.
async fn choose_videos(snapshot: &Snapshot, selected: &[EpisodeRecord], layout: &mut Layout) -> Result<()> {
    let streams = layout.streams.clone();
    for (s, stream) in streams.iter().enumerate() {
        let table = TableName::Video(stream.clone());
        if selected.is_empty() || !selected.iter().all(|e| snapshot.has_rows(&table, &e.id)) {
            continue;
        }
        let Some(first) = selected.first() else { continue };
        let samples = snapshot.video_samples(stream, &first.id).await?;
        let feature = samples.first().and_then(|f| VideoFeature::of(&f.sample_entry));
        if let Some(slot) = layout.videos.get_mut(s) {
            *slot = feature;
        }
    }
    Ok(())
}

/// The smallest side rav1e encodes (its configuration refuses less).
const MIN_AV1_SIDE: u32 = 16;

/// `--encode av1`: the streams that are not re-muxed become video features the export
/// encodes, at the size of the first episode's frames (the encoder takes even sizes of at
/// least 16 pixels a side only: another stream stays an image feature, and a note says so).
async fn choose_encoded(
    snapshot: &Snapshot,
    selected: &[EpisodeRecord],
    layout: &mut Layout,
    size: ImageSize,
) -> Result<Vec<String>> {
    let mut notes = Vec::new();
    let Some(first) = selected.first() else {
        return Ok(notes);
    };
    let streams = layout.streams.clone();
    for (s, stream) in streams.iter().enumerate() {
        if layout.videos.get(s).is_some_and(Option::is_some) {
            continue;
        }
        let rows = snapshot.media(stream, &first.id).await?;
        let Some(row) = rows.first() else { continue };
        let (h, w) = frame_size(row, keeps_recorded(&rows, size));
        // rav1e takes even sizes of at least 16 pixels a side.
        let refused = if h % 2 == 1 || w % 2 == 1 {
            Some("an odd size")
        } else if h < MIN_AV1_SIDE || w < MIN_AV1_SIDE {
            Some("smaller than 16 x 16")
        } else {
            None
        };
        if let Some(why) = refused {
            notes.push(format!(
                "{}: {h} x {w} pixels (height x width) is {why}, which the AV1 encoder does not take; written as PNG images",
                Layout::image_key(stream)
            ));
            continue;
        }
        if let Some(slot) = layout.videos.get_mut(s) {
            *slot = Some(VideoFeature::encoded(h, w));
        }
    }
    Ok(notes)
}

fn robot_type(selected: &[EpisodeRecord]) -> Option<String> {
    let first = selected.first().and_then(|e| e.robot_type.clone());
    selected
        .iter()
        .all(|e| e.robot_type == first)
        .then_some(first)
        .flatten()
}

/// One data file being written.
struct DataFile {
    path: PathBuf,
    chunk: u64,
    file: u64,
    writer: ArrowWriter<File>,
}

/// Where each episode went, for meta/episodes.
struct EpisodeMeta {
    record: EpisodeRecord,
    index: i64,
    task: String,
    length: i64,
    chunk: u64,
    file: u64,
    from: i64,
    /// Where each video feature's frames went (feature key, place).
    videos: Vec<(String, Placed)>,
}

/// A closed video file and its episodes' statistics as decoded (`None`: no decoder here).
type DecodedStats = (ClosedFile, Option<Vec<FeatureStats>>);

/// A stream's episode being encoded: the stream's position, its feature key, and the task
/// that gives its files back with where the episode went.
type Encoding = (
    usize,
    String,
    CpuTask<(StreamVideos, Result<(Placed, Option<ClosedFile>)>)>,
);

/// The dataset being written: what the metadata files need once every episode is in.
struct DatasetWriter<'a> {
    root: &'a Path,
    layout: &'a mut Layout,
    first_episode: String,
    tasks: Vec<String>,
    metas: Vec<EpisodeMeta>,
    stats: Vec<(String, StatsShape, Vec<FeatureStats>)>,
    data: Option<DataFile>,
    next_file: u64,
    frames: i64,
    /// Streams written from the training copies (no recorded bytes lerobot reads).
    from_training: Vec<String>,
    /// Per stream of the layout, its video files where it is a video feature.
    videos: Vec<Option<StreamVideos>>,
    /// Video features whose statistics came from the training copies (no decoder here).
    video_stats_from_training: Vec<String>,
    /// Per encoded video feature: its frames and what the PSNR check saw, over its files.
    encoded_quality: std::collections::BTreeMap<String, (usize, touchline_video::EncodeQuality)>,
    /// Closed video files whose statistics are being decoded, in the order they closed.
    pending_stats: Vec<CpuTask<Result<DecodedStats>>>,
}

/// What an encoded feature's PSNR check saw, for its note: "; every frame at least 40 dB ...".
fn quality_note(q: &touchline_video::EncodeQuality) -> String {
    let db = |x: f64| {
        if x.is_finite() {
            format!("{x:.1} dB")
        } else {
            "exact".to_owned()
        }
    };
    let regrouped = match q.regrouped {
        0 => "none encoded again".to_owned(),
        n => format!(
            "{n} pair{} of frames encoded again, down to quantizer {}",
            if n == 1 { "" } else { "s" },
            q.lowest_quantizer
        ),
    };
    format!(
        "; every frame at least {AV1_MIN_PSNR_DB} dB PSNR against the store's frames (worst {}, mean {}; {regrouped})",
        db(q.worst_psnr_db),
        db(q.mean_psnr_db)
    )
}

impl DatasetWriter<'_> {
    fn task_index(&mut self, task: &str) -> i64 {
        let index = match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_owned());
                self.tasks.len() - 1
            }
        };
        index as i64
    }

    /// Reads one episode, builds its batch off the runtime, and appends it to the current
    /// data file (a new one once that holds `DATA_FILE_MB`).
    async fn episode(&mut self, snapshot: &Snapshot, e: &EpisodeRecord, ordinal: usize, size: ImageSize) -> Result<()> {
        let task_index = self.task_index(&e.task);
        let frames = snapshot.frames(&e.id).await?;
        if frames.len() != e.frame_count as usize {
            return Err(ExportError::Inconsistent {
                episode: e.id.to_string(),
                field: "frames rows".into(),
                expected: e.frame_count.to_string(),
                got: frames.len().to_string(),
            });
        }
        let mut media = Vec::with_capacity(self.layout.streams.len());
        let mut videos = Vec::new();
        let mut encoding = Vec::new();
        for s in 0..self.layout.streams.len() {
            let Some(stream) = self.layout.streams.get(s).cloned() else {
                continue;
            };
            let wanted = self.layout.videos.get(s).cloned().flatten();
            let Some(wanted) = wanted else {
                media.push(snapshot.media(&stream, &e.id).await?);
                continue;
            };
            media.push(Vec::new());
            if wanted.encoded {
                encoding.extend(self.start_encoding(snapshot, e, s, &wanted, &frames, size).await?);
                continue;
            }
            videos.extend(self.remux(snapshot, e, s, &wanted).await?);
        }
        let rows = EpisodeRows {
            episode: e.clone(),
            frames,
            media,
            episode_index: ordinal as i64,
            first_index: self.frames,
            task_index,
        };
        let layout = self.layout.clone();
        let built: EpisodeBatch = spawn_cpu("export episode", move || rows.into_batch(&layout, size)).await??;
        for (s, key, task) in encoding {
            let (files, placed) = task.await?;
            if let Some(slot) = self.videos.get_mut(s) {
                *slot = Some(files);
            }
            let (placed, closed) = placed?;
            videos.push((key, placed));
            if let Some(closed) = closed {
                self.start_video_stats(closed);
            }
        }
        self.check_images(e, &built)?;
        for (key, shape, s) in built.stats {
            match self.stats.iter_mut().find(|(k, _, _)| *k == key) {
                Some((_, _, parts)) => parts.push(s),
                None => self.stats.push((key, shape, vec![s])),
            }
        }
        let mut current = match self.data.take() {
            Some(open) if file_mb(&open) < DATA_FILE_MB => open,
            full => {
                if let Some(full) = full {
                    close(full)?;
                }
                self.next_file += 1;
                open_data(self.root, self.next_file - 1, built.batch.schema())?
            }
        };
        current
            .writer
            .write(&built.batch)
            .map_err(|err| parquet_error(&current.path, err))?;
        // One row group per episode, so lerobot's episode filter reads only its own.
        current
            .writer
            .flush()
            .map_err(|err| parquet_error(&current.path, err))?;
        let length = built.batch.num_rows() as i64;
        self.metas.push(EpisodeMeta {
            record: e.clone(),
            index: ordinal as i64,
            task: e.task.clone(),
            length,
            chunk: current.chunk,
            file: current.file,
            from: self.frames,
            videos,
        });
        self.frames += length;
        self.data = Some(current);
        Ok(())
    }

    /// Appends an episode's recorded samples of stream `s` to the stream's open video file,
    /// once its frames are known to have the video's size; gives where the episode went.
    async fn remux(
        &mut self,
        snapshot: &Snapshot,
        e: &EpisodeRecord,
        s: usize,
        wanted: &VideoFeature,
    ) -> Result<Option<(String, Placed)>> {
        let Some(stream) = self.layout.streams.get(s).cloned() else {
            return Ok(None);
        };
        let samples = snapshot.video_samples(&stream, &e.id).await?;
        let got = samples.first().and_then(|f| VideoFeature::of(&f.sample_entry));
        if got.as_ref().map(|g| (g.height, g.width)) != Some((wanted.height, wanted.width)) {
            return Err(ExportError::MixedLayouts {
                first: self.first_episode.clone(),
                second: e.id.to_string(),
                what: "video frame sizes",
                first_has: format!("{stream} {}x{}", wanted.height, wanted.width),
                second_has: got.map_or_else(
                    || format!("{stream}: no readable sample entry"),
                    |g| format!("{stream} {}x{}", g.height, g.width),
                ),
            });
        }
        let fps = self.layout.fps;
        let Some(Some(files)) = self.videos.get_mut(s) else {
            return Ok(None);
        };
        let (placed, closed) = files.append(&e.id, samples, e.frame_count as usize, fps)?;
        if let Some(closed) = closed {
            self.start_video_stats(closed);
        }
        Ok(Some((Layout::image_key(&stream), placed)))
    }

    /// Starts encoding an episode's frames of stream `s` (`--encode av1`) off the runtime,
    /// once its frames are known to have the video's size: the task gives the stream's files
    /// back with where the episode went.
    async fn start_encoding(
        &mut self,
        snapshot: &Snapshot,
        e: &EpisodeRecord,
        s: usize,
        wanted: &VideoFeature,
        frames: &[touchline_store::FrameRecord],
        size: ImageSize,
    ) -> Result<Option<Encoding>> {
        let Some(stream) = self.layout.streams.get(s).cloned() else {
            return Ok(None);
        };
        let rows = snapshot.media(&stream, &e.id).await?;
        let recorded = keeps_recorded(&rows, size);
        let got = rows.first().map(|r| frame_size(r, recorded));
        if got != Some((wanted.height, wanted.width)) {
            return Err(ExportError::MixedLayouts {
                first: self.first_episode.clone(),
                second: e.id.to_string(),
                what: "video frame sizes",
                first_has: format!("{stream} {}x{}", wanted.height, wanted.width),
                second_has: got.map_or_else(|| format!("{stream}: no frames"), |(h, w)| format!("{stream} {h}x{w}")),
            });
        }
        if !recorded && !self.from_training.contains(&stream.to_string()) {
            self.from_training.push(stream.to_string());
        }
        let Some(mut files) = self.videos.get_mut(s).and_then(Option::take) else {
            return Ok(None);
        };
        let (id, fps) = (e.id.clone(), self.layout.fps);
        let timestamps: Vec<f64> = frames.iter().map(|f| f.timestamp_s).collect();
        // Each stream's encoder on its own core, beside the episode's data batch.
        let task = spawn_cpu("export video encoding", move || {
            let placed = files.encode(&id, &timestamps, &rows, size, fps);
            (files, placed)
        });
        Ok(Some((s, Layout::image_key(&stream), task)))
    }

    /// Every stream's images have one size across the dataset (the first episode's).
    fn check_images(&mut self, e: &EpisodeRecord, built: &EpisodeBatch) -> Result<()> {
        for &(s, (h, w), original) in &built.images {
            let (h, w) = (&h, &w);
            let stream = self.layout.streams.get(s).map(ToString::to_string).unwrap_or_default();
            match self.layout.image_sizes.get(s).copied().flatten() {
                None => {
                    if let Some(slot) = self.layout.image_sizes.get_mut(s) {
                        *slot = Some((*h, *w));
                    }
                }
                Some(first) if first != (*h, *w) => {
                    return Err(ExportError::MixedLayouts {
                        first: self.first_episode.clone(),
                        second: e.id.to_string(),
                        what: "image sizes",
                        first_has: format!("{stream} {}x{}", first.0, first.1),
                        second_has: format!("{stream} {h}x{w}"),
                    });
                }
                Some(_) => {}
            }
            if !original && !self.from_training.contains(&stream) {
                self.from_training.push(stream);
            }
        }
        Ok(())
    }

    /// Starts decoding a closed video file's sampled frames for lerobot's statistics (CPU
    /// work, each file on its own: the streams' files decode side by side, and beside the
    /// episodes still being written).
    fn start_video_stats(&mut self, closed: ClosedFile) {
        if let Some((frames, quality)) = closed.quality {
            let key = Layout::image_key(&closed.stream);
            let merged = match self.encoded_quality.get(&key) {
                Some(&(before, seen)) => (before + frames, seen.merge(quality, (before, frames))),
                None => (frames, quality),
            };
            self.encoded_quality.insert(key, merged);
        }
        self.pending_stats.push(spawn_cpu("export video statistics", move || {
            let stats = closed.stats();
            stats.map(|s| (closed, s))
        }));
    }

    /// Takes the statistics of a file's episodes: as decoded from the file, or where this
    /// build has no decoder for its codec, from the training copies.
    async fn video_stats(
        &mut self,
        snapshot: &Snapshot,
        closed: ClosedFile,
        decoded: Option<Vec<FeatureStats>>,
    ) -> Result<()> {
        let key = Layout::image_key(&closed.stream);
        let parts = match decoded {
            Some(parts) => parts,
            None => {
                if !self.video_stats_from_training.contains(&key) {
                    self.video_stats_from_training.push(key.clone());
                }
                let mut parts = Vec::new();
                for e in &closed.episodes {
                    let rows = snapshot.media(&closed.stream, &e.episode).await?;
                    parts.extend(training_copy_stats(&rows));
                }
                parts
            }
        };
        match self.stats.iter_mut().find(|(k, _, _)| *k == key) {
            Some((_, _, all)) => all.extend(parts),
            None => self.stats.push((key, StatsShape::Image, parts)),
        }
        Ok(())
    }

    /// Closes every stream's open video file and takes its statistics.
    async fn finish_videos(&mut self, snapshot: &Snapshot) -> Result<()> {
        let mut closed = Vec::new();
        for files in self.videos.iter_mut().flatten() {
            closed.extend(files.finish()?);
        }
        for file in closed {
            self.start_video_stats(file);
        }
        // In the order the files were closed, so that each stream's episodes aggregate in
        // episode order.
        for task in std::mem::take(&mut self.pending_stats) {
            let (closed, decoded) = task.await??;
            self.video_stats(snapshot, closed, decoded).await?;
        }
        Ok(())
    }

    /// Closes the data file and writes the metadata: episodes, tasks, info, stats.
    fn finish(mut self, selected: &[EpisodeRecord], notes: &mut Vec<String>) -> Result<(u64, Vec<String>)> {
        if let Some(open) = self.data.take() {
            close(open)?;
        }
        for (stream, video) in self.layout.streams.iter().zip(&self.layout.videos) {
            if let Some(v) = video.as_ref().filter(|v| v.encoded) {
                let key = Layout::image_key(stream);
                let quality = self
                    .encoded_quality
                    .get(&key)
                    .map(|(_, q)| quality_note(q))
                    .unwrap_or_default();
                notes.push(format!(
                    "{key}: encoded as AV1 in process (rav1e, quantizer {AV1_QUANTIZER}, yuv444p, a keyframe every 2 frames), {} x {} pixels (width x height){quality}",
                    v.width,
                    v.height
                ));
            } else if let Some(v) = video {
                notes.push(format!(
                    "{}: the recorded {} stream re-muxed as recorded (no re-encoding), {} x {} pixels (width x height)",
                    Layout::image_key(stream),
                    v.codec,
                    v.width,
                    v.height
                ));
            }
        }
        for key in &self.video_stats_from_training {
            notes.push(format!(
                "{key}: statistics from the store's training copies (this build cannot decode the stream's codec)"
            ));
        }
        for stream in &self.from_training {
            let encoded = self
                .layout
                .streams
                .iter()
                .zip(&self.layout.videos)
                .any(|(s, v)| s.as_str() == stream && v.as_ref().is_some_and(|v| v.encoded));
            notes.push(format!(
                "observation.images.{stream}: the store keeps no recorded image bytes lerobot reads for it; written from the training copies{}",
                if encoded { "" } else { " as PNG" }
            ));
        }
        write_episodes(self.root, &self.metas)?;
        write_tasks(self.root, &self.tasks)?;
        write_info(self.root, self.layout, selected, self.frames, self.tasks.len())?;
        let stats: serde_json::Map<String, serde_json::Value> = self
            .stats
            .iter()
            .filter_map(|(key, shape, parts)| FeatureStats::aggregate(parts).map(|s| (key.clone(), s.to_json(*shape))))
            .collect();
        write_json(&self.root.join("meta/stats.json"), &serde_json::Value::Object(stats))?;
        Ok((self.frames as u64, self.tasks))
    }
}

async fn write_dataset(
    snapshot: &Snapshot,
    options: &ExportOptions,
    selected: &[EpisodeRecord],
    layout: &mut Layout,
    root: &Path,
    mut notes: Vec<String>,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
) -> Result<(u64, Vec<String>, Vec<String>)> {
    if matches!(layout.vectors, crate::layout::Vectors::Recorded { .. }) {
        // A recorded float64 vector stays float64 (the pass reads the frames table only).
        for e in selected {
            layout.widen_for(&snapshot.frames(&e.id).await?);
        }
        notes.push(if layout.recorded_action() {
            "observation.state and action: the source's vectors as recorded".into()
        } else {
            "observation.state: the source's vector as recorded; the source recorded no action, so action = state"
                .into()
        });
    } else {
        notes.push("observation.state and action: built from the stored poses/joints (docs/EXPORT.md); no action was recorded, so action = state".into());
    }
    if let Some(e) = selected.iter().find(|e| (e.fps - f64::from(layout.fps)).abs() > 1e-9) {
        notes.push(format!(
            "fps: {} Hz recorded (episode {}), written as {} (LeRobot's fps is an integer); timestamp keeps the recorded clock",
            e.fps, e.id, layout.fps
        ));
    }
    let mut writer = DatasetWriter {
        root,
        layout,
        first_episode: selected.first().map(|e| e.id.to_string()).unwrap_or_default(),
        tasks: Vec::new(),
        metas: Vec::new(),
        stats: Vec::new(),
        data: None,
        next_file: 0,
        frames: 0,
        from_training: Vec::new(),
        videos: Vec::new(),
        video_stats_from_training: Vec::new(),
        encoded_quality: std::collections::BTreeMap::new(),
        pending_stats: Vec::new(),
    };
    writer.videos = writer
        .layout
        .streams
        .iter()
        .zip(&writer.layout.videos)
        .map(|(stream, video)| {
            video
                .as_ref()
                .map(|_| StreamVideos::new(root, &Layout::image_key(stream), stream))
        })
        .collect();
    for (k, e) in selected.iter().enumerate() {
        writer.episode(snapshot, e, k, options.image_size).await?;
        progress(k + 1, selected.len());
    }
    writer.finish_videos(snapshot).await?;
    let (frames, tasks) = writer.finish(selected, &mut notes)?;
    Ok((frames, tasks, notes))
}

/// lerobot's statistics of an episode's frames from the store's training copies.
fn training_copy_stats(rows: &[touchline_store::MediaRecord]) -> Option<FeatureStats> {
    let samples = sample_indices(rows.len());
    let mut counts = [[0u64; 256]; 3];
    for row in samples.iter().filter_map(|&k| rows.get(k)) {
        let image = &row.image;
        count_pixels(
            &mut counts,
            image.pixels(),
            image.height() as usize,
            image.width() as usize,
        );
    }
    FeatureStats::of_u8_counts(&counts, samples.len() as u64)
}

fn file_mb(open: &DataFile) -> u64 {
    (open.writer.bytes_written() + open.writer.in_progress_size()) as u64 / (1024 * 1024)
}

fn parquet_error(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::Parquet {
        path: path.to_owned(),
        reason: e.to_string(),
    }
}

fn open_data(root: &Path, ordinal: u64, schema: arrow::datatypes::SchemaRef) -> Result<DataFile> {
    let (chunk, file) = (ordinal / CHUNKS_SIZE, ordinal % CHUNKS_SIZE);
    let path = root.join(format!("data/chunk-{chunk:03}/file-{file:03}.parquet"));
    let writer = parquet_writer(&path, schema)?;
    Ok(DataFile {
        path,
        chunk,
        file,
        writer,
    })
}

fn parquet_writer(path: &Path, schema: arrow::datatypes::SchemaRef) -> Result<ArrowWriter<File>> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(ExportError::io(parent, "creating a directory"))?;
    }
    let file = File::create(path).map_err(ExportError::io(path, "creating a file"))?;
    // Snappy, as lerobot (pandas/pyarrow's default) writes: the images are PNG already.
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by(format!("touchline {}", env!("CARGO_PKG_VERSION")))
        .build();
    ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| parquet_error(path, e))
}

fn close(open: DataFile) -> Result<()> {
    open.writer
        .close()
        .map(|_| ())
        .map_err(|e| parquet_error(&open.path, e))
}

fn write_batch(path: &Path, batch: &RecordBatch) -> Result<()> {
    let mut writer = parquet_writer(path, batch.schema())?;
    writer.write(batch).map_err(|e| parquet_error(path, e))?;
    writer.close().map(|_| ()).map_err(|e| parquet_error(path, e))
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(ExportError::io(parent, "creating a directory"))?;
    }
    let text = serde_json::to_string_pretty(value).map_err(|e| ExportError::Io {
        path: path.to_owned(),
        action: "serialising JSON",
        source: std::io::Error::other(e),
    })?;
    std::fs::write(path, text).map_err(ExportError::io(path, "writing"))
}

/// meta/episodes/chunk-000/file-000.parquet: lerobot's columns, then touchline's own
/// (`touchline/...`: the store's episode id, system, operator, validity, quality metrics),
/// which lerobot loads beside its own and otherwise ignores.
fn write_episodes(root: &Path, metas: &[EpisodeMeta]) -> Result<()> {
    let int =
        |f: &dyn Fn(&EpisodeMeta) -> i64| -> ArrayRef { Arc::new(Int64Array::from_iter_values(metas.iter().map(f))) };
    let text = |f: &dyn Fn(&EpisodeRecord) -> Option<String>| -> ArrayRef {
        Arc::new(StringArray::from_iter(metas.iter().map(|m| f(&m.record))))
    };
    let metric = |f: &dyn Fn(&EpisodeRecord) -> Option<f64>| -> ArrayRef {
        Arc::new(Float64Array::from_iter(metas.iter().map(|m| f(&m.record))))
    };
    let tasks = ListArray::try_new(
        Arc::new(Field::new("item", DataType::Utf8, true)),
        OffsetBuffer::from_lengths(metas.iter().map(|_| 1)),
        Arc::new(StringArray::from_iter_values(metas.iter().map(|m| m.task.as_str()))),
        None,
    )
    .map_err(|e| parquet_error(&root.join("meta/episodes"), e))?;
    let mut columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", int(&|m| m.index)),
        ("tasks", Arc::new(tasks)),
        ("length", int(&|m| m.length)),
        ("data/chunk_index", int(&|m| m.chunk as i64)),
        ("data/file_index", int(&|m| m.file as i64)),
        ("dataset_from_index", int(&|m| m.from)),
        ("dataset_to_index", int(&|m| m.from + m.length)),
        ("meta/episodes/chunk_index", int(&|_| 0)),
        ("meta/episodes/file_index", int(&|_| 0)),
        ("touchline/episode_id", text(&|e| Some(e.id.to_string()))),
        ("touchline/system", text(&|e| Some(e.system.to_string()))),
        ("touchline/operator", text(&|e| e.operator.clone())),
        ("touchline/source_name", text(&|e| Some(e.source_name.clone()))),
        ("touchline/source_sha256", text(&|e| Some(e.source_sha256.clone()))),
        ("touchline/invalid_reason", text(&|e| e.invalid_reason.clone())),
        (
            "touchline/valid",
            Arc::new(BooleanArray::from_iter(metas.iter().map(|m| Some(m.record.valid)))),
        ),
        (
            "touchline/success",
            Arc::new(BooleanArray::from_iter(metas.iter().map(|m| m.record.success))),
        ),
    ];
    type Metric = fn(&touchline_store::EpisodeQuality) -> f64;
    let metrics: [(&str, Metric); 10] = [
        ("touchline/lost_fraction", |q| q.lost_fraction),
        ("touchline/interpolated_fraction", |q| q.interpolated_fraction),
        ("touchline/longest_gap_s", |q| q.longest_gap_s),
        ("touchline/speed_outliers", |q| f64::from(q.speed_outliers)),
        ("touchline/hampel_outliers", |q| f64::from(q.hampel_outliers)),
        ("touchline/jerk_rms", |q| q.jerk_rms),
        ("touchline/sparc", |q| q.sparc),
        ("touchline/idle_fraction", |q| q.idle_fraction),
        ("touchline/gripper_noise_mm", |q| q.gripper_noise_mm),
        ("touchline/path_length_m", |q| q.path_length_m),
    ];
    for (name, f) in metrics {
        columns.push((name, metric(&|e| e.quality.as_ref().map(f))));
    }
    // lerobot's per-video-feature columns: which file, and where in it the episode is.
    let keys: Vec<String> = metas
        .first()
        .map(|m| m.videos.iter().map(|(k, _)| k.clone()).collect())
        .unwrap_or_default();
    let mut video_columns: Vec<(String, ArrayRef)> = Vec::new();
    for (v, key) in keys.iter().enumerate() {
        let placed = |m: &EpisodeMeta| m.videos.get(v).map(|(_, p)| *p);
        let index = |f: fn(&Placed) -> u64| -> ArrayRef {
            Arc::new(Int64Array::from_iter(
                metas.iter().map(|m| placed(m).map(|p| f(&p) as i64)),
            ))
        };
        let time = |f: fn(&Placed) -> f64| -> ArrayRef {
            Arc::new(Float64Array::from_iter(metas.iter().map(|m| placed(m).map(|p| f(&p)))))
        };
        video_columns.push((format!("videos/{key}/chunk_index"), index(|p| p.chunk)));
        video_columns.push((format!("videos/{key}/file_index"), index(|p| p.file)));
        video_columns.push((format!("videos/{key}/from_timestamp"), time(|p| p.from_s)));
        video_columns.push((format!("videos/{key}/to_timestamp"), time(|p| p.to_s)));
    }
    let mut columns: Vec<(String, ArrayRef)> = columns.into_iter().map(|(n, a)| (n.to_owned(), a)).collect();
    // After lerobot's own columns, before touchline's.
    let at = columns
        .iter()
        .position(|(n, _)| n.starts_with("touchline/"))
        .unwrap_or(columns.len());
    columns.splice(at..at, video_columns);
    let schema = Schema::new(
        columns
            .iter()
            .map(|(name, array)| Field::new(name.as_str(), array.data_type().clone(), true))
            .collect::<Vec<_>>(),
    );
    let batch = RecordBatch::try_new(Arc::new(schema), columns.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| parquet_error(&root.join("meta/episodes"), e))?;
    write_batch(&root.join("meta/episodes/chunk-000/file-000.parquet"), &batch)
}

/// meta/tasks.parquet as pandas writes lerobot's tasks frame: `task_index`, indexed by the
/// task text (the `pandas` schema metadata makes `pd.read_parquet` restore that index).
fn write_tasks(root: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "touchline", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("__index_level_0__", DataType::Utf8, true),
    ])
    .with_metadata([("pandas".to_owned(), pandas.to_string())].into());
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks.iter())),
        ],
    )
    .map_err(|e| parquet_error(&root.join("meta/tasks.parquet"), e))?;
    write_batch(&root.join("meta/tasks.parquet"), &batch)
}

fn write_info(root: &Path, layout: &Layout, selected: &[EpisodeRecord], frames: i64, tasks: usize) -> Result<()> {
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": robot_type(selected),
        "total_episodes": selected.len(),
        "total_frames": frames,
        "total_tasks": tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": layout.fps,
        "splits": {"train": format!("0:{}", selected.len())},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": layout.features(),
    });
    write_json(&root.join("meta/info.json"), &info)
}

#[cfg(test)]
mod tests {
    use super::*;
    use touchline_store::Store;
    use touchline_testkit::{SMALL, Shape, stage, synthetic};

    /// The dtype of each image feature of the export's info.json.
    fn dtypes(out: &std::path::Path) -> Vec<(String, String)> {
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
        let mut found: Vec<(String, String)> = info["features"]
            .as_object()
            .unwrap()
            .iter()
            .filter(|(k, _)| k.starts_with("observation.images."))
            .map(|(k, f)| (k.clone(), f["dtype"].as_str().unwrap().to_owned()))
            .collect();
        found.sort();
        found
    }

    async fn export_av1(side: u32) -> (ExportReport, Vec<(String, String)>) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::builder(dir.path().join("store"))
            .init_if_missing()
            .open()
            .await
            .unwrap();
        let shape = Shape {
            image_side: side,
            ..SMALL
        };
        let mut txn = store.begin().await.unwrap();
        stage(&mut txn, &[synthetic("ep-0", &shape, 0)]).await.unwrap();
        txn.commit("one episode").await.unwrap();
        let options = ExportOptions {
            out: dir.path().join("dataset"),
            encode: Encode::Av1,
            ..Default::default()
        };
        let report = export_lerobot(&store.snapshot(None).await.unwrap(), &options, &|_, _| {})
            .await
            .unwrap();
        let found = dtypes(&options.out);
        (report, found)
    }

    /// `--encode av1` encodes streams of even size from 16 x 16 and leaves a stream of odd or
    /// smaller size as PNG images (it failed the export before), with a note naming it and
    /// its size.
    #[tokio::test]
    async fn an_odd_size_stream_stays_png_under_av1_with_a_note() {
        let (report, found) = export_av1(9).await;
        assert_eq!(
            found,
            vec![
                ("observation.images.left_tactile".to_owned(), "image".to_owned()),
                ("observation.images.wrist_cam".to_owned(), "image".to_owned()),
            ]
        );
        for key in ["observation.images.left_tactile", "observation.images.wrist_cam"] {
            let note = format!(
                "{key}: 9 x 9 pixels (height x width) is an odd size, which the AV1 encoder does not take; written as PNG images"
            );
            assert!(report.notes.contains(&note), "{:?}", report.notes);
        }
        let (report, found) = export_av1(8).await;
        assert!(found.iter().all(|(_, dtype)| dtype == "image"), "{found:?}");
        let note = "observation.images.wrist_cam: 8 x 8 pixels (height x width) is smaller than 16 x 16, which the AV1 encoder does not take; written as PNG images";
        assert!(report.notes.iter().any(|n| n == note), "{:?}", report.notes);
        let (report, found) = export_av1(16).await;
        assert_eq!(found.len(), 2);
        assert!(found.iter().all(|(_, dtype)| dtype == "video"), "{found:?}");
        assert!(
            !report.notes.iter().any(|n| n.contains("odd size")),
            "{:?}",
            report.notes
        );
    }
}
