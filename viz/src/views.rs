//! What a recording or a page shows of one episode, read from a snapshot once.

use touchline_store::arrow::array::{Array, Float32Array, Int32Array, ListArray, UInt32Array};
use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FrameRecord, MediaRecord, Snapshot, StreamName, TableName,
};
use touchline_transforms::{QualityConfig, analysed_tracking, jump_frames};

use crate::error::{Result, VizError};

/// The stored CPM feasibility scores of one episode (table `scores`).
#[derive(Debug, Clone, PartialEq)]
pub struct StoredScores {
    /// Observation offsets in frames, as scored.
    pub offsets: Vec<i32>,
    /// `(frame, scores[k])`: the frame's recorded action against the observation of frame
    /// `frame + offsets[k]` (NaN outside the episode).
    pub rows: Vec<(u32, Vec<f32>)>,
}

impl StoredScores {
    /// Per offset (frames), the mean score over the frames where that neighbour exists: the
    /// appendix figure's curve, which peaks at 0 for a CPM that learnt the pairing.
    pub fn mean_by_offset(&self) -> Vec<(i32, f64)> {
        self.offsets
            .iter()
            .enumerate()
            .filter_map(|(k, &offset)| {
                let values: Vec<f64> = self
                    .rows
                    .iter()
                    .filter_map(|(_, s)| s.get(k).copied().filter(|v| v.is_finite()))
                    .map(f64::from)
                    .collect();
                (!values.is_empty()).then(|| (offset, values.iter().sum::<f64>() / values.len() as f64))
            })
            .collect()
    }

    /// Per scored frame, the score against its own observation (offset 0), where scored.
    pub fn own(&self) -> Vec<(u32, f32)> {
        let Some(k) = self.offsets.iter().position(|&o| o == 0) else {
            return Vec::new();
        };
        self.rows
            .iter()
            .filter_map(|(f, s)| s.get(k).copied().filter(|v| v.is_finite()).map(|v| (*f, v)))
            .collect()
    }
}

/// One episode as the views draw it: its record, its frames with the tracking states the
/// quality metrics saw, the frames flagged as jumps, its media (when asked) and its scores.
#[derive(Debug, Clone)]
pub struct EpisodeView {
    /// The episode's row (with its quality metrics where computed).
    pub record: EpisodeRecord,
    /// Its frames; `arms[..].tracking` includes the inferred losses of sources without a flag.
    pub frames: Vec<FrameRecord>,
    /// Per frame: arrived by a jump faster than the speed limit.
    pub jumps: Vec<bool>,
    /// Media streams with their rows (empty unless images were asked for).
    pub media: Vec<(StreamName, Vec<MediaRecord>)>,
    /// Stored feasibility scores, where the episode was scored.
    pub scores: Option<StoredScores>,
}

/// Which episodes to read, and how much of each.
#[derive(Debug, Clone, Default)]
pub struct Selection {
    /// Only these episodes (empty: all).
    pub episodes: Vec<EpisodeId>,
    /// Only these systems (empty: all).
    pub systems: Vec<CollectionSystem>,
    /// Only these tasks (empty: all).
    pub tasks: Vec<String>,
    /// Read images for this many episodes per system (the first ones by id): images are
    /// most of a recording's bytes.
    pub image_episodes_per_system: usize,
}

impl Selection {
    fn matches(&self, e: &EpisodeRecord) -> bool {
        (self.episodes.is_empty() || self.episodes.contains(&e.id))
            && (self.systems.is_empty() || self.systems.contains(&e.system))
            && (self.tasks.is_empty() || self.tasks.contains(&e.task))
    }

    fn describe(&self) -> String {
        let mut parts = Vec::new();
        if !self.episodes.is_empty() {
            parts.push(format!(
                "episodes {}",
                join(self.episodes.iter().map(EpisodeId::as_str))
            ));
        }
        if !self.systems.is_empty() {
            parts.push(format!("systems {}", join(self.systems.iter().map(|s| s.as_str()))));
        }
        if !self.tasks.is_empty() {
            parts.push(format!("tasks {}", join(self.tasks.iter().map(String::as_str))));
        }
        if parts.is_empty() {
            "the whole store (it is empty)".into()
        } else {
            parts.join(", ")
        }
    }
}

fn join<'a>(items: impl Iterator<Item = &'a str>) -> String {
    items.collect::<Vec<_>>().join(", ")
}

/// One episode of a recording as planned from the episode table alone, before any of its
/// frames is read: its row, and whether its images are drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedEpisode {
    /// The episode's row.
    pub record: EpisodeRecord,
    /// Its images are read and drawn (`Selection::image_episodes_per_system`).
    pub images: bool,
}

/// The episodes of `snapshot` that `selection` draws, in the recording's order (by system,
/// task and id), each with whether its images are drawn; only the episode table is read, so
/// a caller can count them before reading any frame. An empty result is an error that names
/// the selection, so that a typo in a task is not an empty recording.
pub async fn plan_recording(snapshot: &Snapshot, selection: &Selection) -> Result<Vec<PlannedEpisode>> {
    let mut records: Vec<EpisodeRecord> = snapshot
        .episodes()
        .await?
        .into_iter()
        .filter(|e| selection.matches(e))
        .collect();
    if records.is_empty() {
        return Err(VizError::NothingSelected {
            version: snapshot.version(),
            selection: selection.describe(),
        });
    }
    records.sort_by(|a, b| (a.system, &a.task, &a.id).cmp(&(b.system, &b.task, &b.id)));
    let mut with_images: Vec<(CollectionSystem, usize)> = Vec::new();
    let mut plan = Vec::with_capacity(records.len());
    for record in records {
        let taken = with_images
            .iter()
            .find(|(s, _)| *s == record.system)
            .map_or(0, |(_, n)| *n);
        // An episode without media does not use up its system's share.
        let images = taken < selection.image_episodes_per_system && !record.media_streams.is_empty();
        if images {
            match with_images.iter_mut().find(|(s, _)| *s == record.system) {
                Some((_, n)) => *n += 1,
                None => with_images.push((record.system, 1)),
            }
        }
        plan.push(PlannedEpisode { record, images });
    }
    Ok(plan)
}

/// Reads one episode of `snapshot`: its frames with the tracking states and jumps the
/// quality metrics see, its stored scores, and, with `images`, every media stream's rows.
pub async fn load_view(
    snapshot: &Snapshot,
    record: EpisodeRecord,
    images: bool,
    config: &QualityConfig,
) -> Result<EpisodeView> {
    let mut frames = snapshot.frames(&record.id).await?;
    // The arms move out of the frames for the analysis and back in: no copy.
    let mut arms: Vec<Vec<ArmState>> = frames.iter_mut().map(|f| std::mem::take(&mut f.arms)).collect();
    analysed_tracking(&mut arms, &record, config);
    let jumps = jump_frames(&arms, record.fps, config);
    for (frame, arms) in frames.iter_mut().zip(arms) {
        frame.arms = arms;
    }
    let mut media = Vec::new();
    if images {
        for stream in &record.media_streams {
            media.push((stream.clone(), snapshot.media(stream, &record.id).await?));
        }
    }
    let scores = stored_scores(snapshot, &record.id).await?;
    Ok(EpisodeView {
        record,
        frames,
        jumps,
        media,
        scores,
    })
}

/// Reads the selected episodes of `snapshot` ([`plan_recording`], then [`load_view`] each),
/// all of them into memory: for a recording of bounded size (the CLI's; the service streams
/// with [`crate::stream_rrd`], one episode at a time).
pub async fn load_views(
    snapshot: &Snapshot,
    selection: &Selection,
    config: &QualityConfig,
) -> Result<Vec<EpisodeView>> {
    let plan = plan_recording(snapshot, selection).await?;
    let mut views = Vec::with_capacity(plan.len());
    for PlannedEpisode { record, images } in plan {
        views.push(load_view(snapshot, record, images, config).await?);
    }
    Ok(views)
}

/// The episode's rows of the `scores` table, if the snapshot has any.
pub async fn stored_scores(snapshot: &Snapshot, episode: &EpisodeId) -> Result<Option<StoredScores>> {
    if !snapshot.has_rows(&TableName::Scores, episode) {
        return Ok(None);
    }
    let column = |name: &'static str| VizError::Column {
        table: "scores".into(),
        episode: episode.as_str().to_owned(),
        column: name,
        expected: "the scores schema's type",
    };
    let mut out = StoredScores {
        offsets: Vec::new(),
        rows: Vec::new(),
    };
    for batch in snapshot.scan_episode(&TableName::Scores, episode).await? {
        let frames = batch
            .column_by_name("frame_index")
            .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
            .ok_or_else(|| column("frame_index"))?;
        let list = |name: &'static str| {
            batch
                .column_by_name(name)
                .and_then(|c| c.as_any().downcast_ref::<ListArray>())
                .ok_or_else(|| column(name))
        };
        let (offsets, scores) = (list("observation_offsets")?, list("scores")?);
        for row in 0..batch.num_rows() {
            let o = offsets.value(row);
            let o = o
                .as_any()
                .downcast_ref::<Int32Array>()
                .ok_or_else(|| column("observation_offsets"))?;
            if out.offsets.is_empty() {
                out.offsets = o.values().to_vec();
            }
            let s = scores.value(row);
            let s = s
                .as_any()
                .downcast_ref::<Float32Array>()
                .ok_or_else(|| column("scores"))?;
            out.rows.push((frames.value(row), s.values().to_vec()));
        }
    }
    out.rows.sort_by_key(|(f, _)| *f);
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_scores_are_offset_zero_and_finite() {
        let s = StoredScores {
            offsets: vec![-3, 0, 3],
            rows: vec![
                (0, vec![f32::NAN, 0.2, 0.1]),
                (1, vec![0.3, f32::NAN, 0.1]),
                (2, vec![0.3, 0.4, f32::NAN]),
            ],
        };
        assert_eq!(s.own(), vec![(0, 0.2), (2, 0.4)]);
        let none = StoredScores {
            offsets: vec![-3, 3],
            rows: vec![(0, vec![0.1, 0.2])],
        };
        assert!(none.own().is_empty());
    }
}
