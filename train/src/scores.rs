//! Feasibility scores of recorded actions against the observations around them: the paper's
//! appendix figure "Feasibility score visualization" (the score of frame t's action against
//! the observations of the frames six steps before and after, at 10 Hz).

use std::sync::Arc;

use burn::prelude::*;
use futures::StreamExt;
use touchline_transforms::{EpochPlan, NoiseMode, PairSampler};

use crate::batch::{ActionColumn, TrainBatch};
use crate::cpm::{Cpm, CpmConfig};
use crate::error::{Result, TrainError, invalid};
use crate::nn::values_of;

/// The scores of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeScores {
    /// The episode's position in the sampler's episodes.
    pub episode: u32,
    /// Frames scored (every frame of the episode).
    pub frames: u32,
    /// The observation offsets, in frames.
    pub offsets: Vec<i32>,
    /// `scores[t][k]`: the action of frame `t` against the observation of frame
    /// `t + offsets[k]` (`NaN` where that frame is outside the episode).
    pub scores: Vec<Vec<f32>>,
}

impl EpisodeScores {
    /// The mean score per offset over the frames where it exists.
    pub fn mean_by_offset(&self) -> Vec<f64> {
        (0..self.offsets.len())
            .map(|k| {
                let values: Vec<f64> = self
                    .scores
                    .iter()
                    .filter_map(|row| row.get(k).copied())
                    .filter(|v| v.is_finite())
                    .map(f64::from)
                    .collect();
                values.iter().sum::<f64>() / values.len().max(1) as f64
            })
            .collect()
    }
}

/// Offsets of `steps` observations before and after at `hz` on an episode clock of `fps`
/// (the appendix: 6 at 10 Hz).
pub fn window_offsets(steps: i32, hz: f64, fps: f64) -> Vec<i32> {
    let stride = (fps / hz).round().max(1.0) as i32;
    (-steps..=steps).map(|k| k * stride).collect()
}

/// Scores every frame (of `frames`) of the `episode`-th episode of `sampler` (its spec unnoised, or the
/// scores would be of noised actions) against the observations at `offsets`. `O` and `a` of
/// every frame are computed once; the scores are their dot products.
pub async fn episode_scores(
    cpm: &Cpm,
    config: &CpmConfig,
    sampler: &Arc<PairSampler>,
    (episode, frames): (u32, u32),
    offsets: &[i32],
    batch_size: usize,
    device: &Device,
) -> Result<EpisodeScores> {
    if sampler.spec().noise.mode != NoiseMode::None {
        return Err(invalid(
            "score spec noise",
            "mode \"none\" (recorded actions, unnoised)",
            format!("{:?}", sampler.spec().noise.mode),
        ));
    }
    let plan = Arc::new(EpochPlan::every_frame(episode, frames));
    let ranges: Vec<_> = (0..frames as usize)
        .step_by(batch_size.max(1))
        .map(|start| start..(start + batch_size.max(1)).min(frames as usize))
        .collect();
    let mut stream = sampler.stream(Arc::clone(&plan), ranges, 2);
    let (mut o_all, mut a_all) = (Vec::new(), Vec::new());
    while let Some(batch) = stream.next().await {
        let batch = batch.map_err(TrainError::from)?;
        let t = TrainBatch::from_record_batch(&batch, config, ActionColumn::Clean, 1, device)?;
        o_all.push(cpm.observe(&t.observation));
        a_all.push(cpm.act(t.actions));
    }
    if o_all.is_empty() {
        return Err(invalid("episode", "at least one frame", 0));
    }
    let o = Tensor::cat(o_all, 0);
    let a = Tensor::cat(a_all, 0);
    // similarity[i][j] = O_i . a_j.
    let similarity = values_of(o.matmul(a.transpose()), "episode similarities")?;
    let n = frames as i64;
    let scores = (0..n)
        .map(|t| {
            offsets
                .iter()
                .map(|&dt| {
                    let obs = t + i64::from(dt);
                    if (0..n).contains(&obs) {
                        similarity.get((obs * n + t) as usize).copied().unwrap_or(f32::NAN)
                    } else {
                        f32::NAN
                    }
                })
                .collect()
        })
        .collect();
    Ok(EpisodeScores {
        episode,
        frames,
        offsets: offsets.to_vec(),
        scores,
    })
}

/// The observation window of a score: `steps` observations before and after each frame at
/// `hz` (the appendix: 6 at 10 Hz), on each episode's own frame clock.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ScoreWindow {
    /// Observation steps on each side.
    pub steps: i32,
    /// Their rate (Hz).
    pub hz: f64,
}

impl ScoreWindow {
    /// The window's steps, `-steps..=steps`.
    pub fn step_list(&self) -> Vec<i32> {
        (-self.steps..=self.steps).collect()
    }

    /// The frame offsets of the steps on a clock of `fps` (a 30 fps episode at 10 Hz: 3
    /// frames per step; a 59.94 fps one: 6).
    pub fn offsets(&self, fps: f64) -> Vec<i32> {
        window_offsets(self.steps, self.hz, fps)
    }
}

/// What [`score_store`] did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ScoreReport {
    /// The version holding the scores.
    pub version: u64,
    /// Episodes scored.
    pub episodes: usize,
    /// Rows written (one per frame).
    pub rows: usize,
    /// The window's observation steps (`-steps..=steps` at `hz`); each episode's rows hold
    /// them as frame offsets on its own clock.
    pub steps: Vec<i32>,
    /// The steps' rate (Hz).
    pub hz: f64,
    /// Mean score per step over every scored frame.
    pub mean_by_step: Vec<f64>,
}

/// Scores every selected episode of `spec` (noise off) with `cpm` over `window` (each
/// episode's offsets from its own frame rate) and commits them as the store's `scores` table
/// (replacing the previous scores) in a new version; `checkpoint` names the model in every
/// row.
pub async fn score_store(
    store: &touchline_store::Store,
    cpm: &Cpm,
    config: &CpmConfig,
    mut spec: touchline_transforms::PairSpec,
    window: ScoreWindow,
    checkpoint: &str,
    device: &Device,
) -> Result<ScoreReport> {
    spec.noise.mode = NoiseMode::None;
    let snapshot = store.snapshot(None).await?;
    let frames: std::collections::HashMap<_, _> = snapshot
        .episodes()
        .await?
        .into_iter()
        .map(|e| (e.id, (e.frame_count, e.fps)))
        .collect();
    let steps = window.step_list();
    let sampler = Arc::new(PairSampler::new(snapshot, spec).await?);
    let mut txn = store.begin().await?;
    txn.replace_table(&touchline_store::TableName::Scores);
    let (mut rows, mut sums, mut counts) = (0usize, vec![0f64; steps.len()], vec![0usize; steps.len()]);
    let ids = sampler.episode_ids();
    for (index, id) in ids.iter().enumerate() {
        let (n, fps) = frames.get(id).copied().unwrap_or((0, 0.0));
        if n == 0 {
            continue;
        }
        let offsets = window.offsets(fps);
        let scores = episode_scores(cpm, config, &sampler, (index as u32, n), &offsets, 64, device).await?;
        for row in &scores.scores {
            for (k, &s) in row.iter().enumerate() {
                if let (true, Some(sum), Some(count)) = (s.is_finite(), sums.get_mut(k), counts.get_mut(k)) {
                    *sum += f64::from(s);
                    *count += 1;
                }
            }
        }
        rows += scores.scores.len();
        let batch = touchline_store::scores_to_batch(&[touchline_store::EpisodeScores {
            episode: id,
            offsets: &offsets,
            scores: &scores.scores,
            checkpoint,
        }])?;
        txn.write_table(touchline_store::TableName::Scores, &[batch]).await?;
    }
    let outcome = txn
        .commit(format!(
            "feasibility scores of {} episodes by checkpoint {checkpoint}",
            ids.len()
        ))
        .await?;
    let version = match outcome {
        touchline_store::CommitOutcome::Committed { version } => version,
        touchline_store::CommitOutcome::AlreadyPresent { version, .. } => version,
    };
    Ok(ScoreReport {
        version,
        episodes: ids.len(),
        rows,
        steps,
        hz: window.hz,
        mean_by_step: sums.iter().zip(&counts).map(|(s, &c)| s / c.max(1) as f64).collect(),
    })
}
