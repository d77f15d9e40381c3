//! The sampler: the selected episodes' tracks read once, the normaliser fitted or given, and each batch assembled from the rows it needs.

use std::collections::BTreeSet;
use std::ops::Range;
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use futures::{Stream, StreamExt};
use touchline_store::{
    ArmState, EpisodeId, EpisodeRecord, FORCE_FIELD_LEN, FrameIndex, Snapshot, StreamName, TableName, TrackingState,
};

use crate::actions::{ActionChunk, absolute_chunk, absolute_state, joint_chunk, observation_frames, relative_chunk};
use crate::error::{Result, TransformError};
use crate::frame_cache::{Cacheable, FrameCache, FrameCacheStats};
use crate::noise::{DdpmSchedule, DrawKey, DrawStream, beta_draw, flow_interpolate, geometric};
use crate::normalize::{DimGroup, FittedNormalizer, Normalizer, NormalizerSpec};
use crate::stats::{DEFAULT_ALPHA, FeatureStats};

use super::columns::*;
use super::plan::*;
use super::spec::*;

/// One selected episode, its arm tracks and the frames usable as `t`.
#[derive(Debug)]
pub(crate) struct EpisodeTrack {
    id: EpisodeId,
    /// Frame rate of the episode's frame clock (frame k is at k / fps).
    fps: f64,
    tracks: Vec<Vec<ArmState>>,
    /// Joint positions per frame, where the spec asks for them.
    joints: Vec<Vec<f32>>,
    anchors: Vec<u32>,
}

/// Draws contrastive pairs from one snapshot. Cheap to clone (clones share the episodes'
/// tracks) and to share between tasks.
#[derive(Debug, Clone)]
pub struct PairSampler(Arc<SamplerState>);

/// What a sampler holds: the snapshot, the selected episodes' tracks, the fitted normaliser.
#[derive(Debug)]
pub struct SamplerState {
    snapshot: Snapshot,
    spec: PairSpec,
    schedule: Option<DdpmSchedule>,
    episodes: Vec<EpisodeTrack>,
    layout: PairLayout,
    normalizer: FittedNormalizer,
    /// Selected episodes left out, and why.
    excluded: Vec<(EpisodeId, String)>,
    schema: SchemaRef,
    cache: FrameCache,
}

impl std::ops::Deref for PairSampler {
    type Target = SamplerState;
    fn deref(&self) -> &SamplerState {
        &self.0
    }
}

/// The action chunk of `spec.action_space` starting at `t`.
pub(crate) fn action_chunk(spec: &PairSpec, episode: &EpisodeTrack, t: usize) -> Result<ActionChunk> {
    match spec.action_space {
        ActionSpace::EePose => relative_chunk(&episode.tracks, t, &spec.chunk),
        ActionSpace::EeAbsolute => absolute_chunk(&episode.tracks, t, &spec.chunk),
        ActionSpace::Joints => joint_chunk(&episode.joints, t, &spec.chunk),
        ActionSpace::JointsRelative => {
            let mut chunk = joint_chunk(&episode.joints, t, &spec.chunk)?;
            let current = episode.joints.get(t).map(Vec::as_slice).unwrap_or_default();
            for step in chunk.values.chunks_mut(chunk.dim.max(1)) {
                for (v, q) in step.iter_mut().zip(current) {
                    *v -= q;
                }
            }
            Ok(chunk)
        }
    }
}

impl PairSampler {
    /// Selects the episodes of `spec.episodes` (in id order) and reads their arm tracks.
    /// All of them must share arms, force sensors and the chosen image streams.
    pub async fn new(snapshot: Snapshot, spec: PairSpec) -> Result<Self> {
        spec.check()?;
        let query = spec.episodes.query()?;
        let mut selected: Vec<EpisodeRecord> = snapshot
            .episodes()
            .await?
            .into_iter()
            .filter(|e| spec.episodes.admits(e, query.as_ref()))
            .collect();
        selected.sort_by(|a, b| a.id.cmp(&b.id));
        if let Some(holdout) = spec.episodes.holdout {
            let count = selected.len();
            selected = selected
                .into_iter()
                .enumerate()
                .filter(|(i, _)| holdout.keeps(*i, count))
                .map(|(_, e)| e)
                .collect();
        }
        let Some(first) = selected.first() else {
            return Err(invalid(
                "episodes",
                "at least one episode matching the filter",
                format!("none in version {} for {:?}", snapshot.version(), spec.episodes),
            ));
        };
        let streams = if spec.streams.is_empty() {
            let mut common: BTreeSet<StreamName> = first.media_streams.iter().cloned().collect();
            for e in &selected {
                common.retain(|s| e.media_streams.contains(s));
            }
            common.into_iter().collect()
        } else {
            spec.streams.clone()
        };
        let force_sensors = if spec.force_fields {
            first.force_sensors.len()
        } else {
            0
        };
        let arms = usize::from(first.arms);
        let need_joints = spec.joints || spec.action_space.uses_joints();
        check_shared_layout(&selected, &spec, &streams, force_sensors, need_joints)?;
        let mut episodes = Vec::with_capacity(selected.len());
        let mut excluded = Vec::new();
        for e in &selected {
            let joint_count = need_joints.then_some(first.joint_names.len());
            match read_episode(&snapshot, &spec, e, arms, joint_count).await? {
                Ok(track) => episodes.push(track),
                Err(why) => excluded.push((e.id.clone(), why)),
            }
        }
        if episodes.is_empty() {
            return Err(invalid(
                "episodes",
                format!("at least one episode longer than min_dt = {} frames", spec.min_dt),
                format!("{} selected, all too short", excluded.len()),
            ));
        }
        let joint_values = episodes.first().and_then(|e| e.joints.first()).map_or(0, Vec::len);
        let groups = dim_groups(spec.action_space, &spec.chunk, arms, joint_values);
        let (spec, episodes, normalizer) = resolve_normalizer(spec, episodes, &groups).await?;
        let joint_names = match need_joints {
            true => with_gripper_names(&first.joint_names, arms, &first.id)?,
            false => Vec::new(),
        };
        let step_dim = match spec.action_space {
            ActionSpace::EePose | ActionSpace::EeAbsolute => spec.chunk.action_dim(arms),
            ActionSpace::Joints | ActionSpace::JointsRelative => joint_names.len(),
        };
        let layout = PairLayout {
            arms,
            action_dim: step_dim,
            state_dim: step_dim,
            force_sensors,
            joint_names,
            embeddings: embedding_shapes(&snapshot, &spec, &streams)?,
            streams,
            image_side: spec.image_side,
        };
        let schedule = match spec.noise.mode {
            NoiseMode::Diffusion => Some(DdpmSchedule::squaredcos_cap_v2(spec.noise.steps)?),
            NoiseMode::None | NoiseMode::Flow => None,
        };
        let ids: Vec<&str> = episodes.iter().map(|e| e.id.as_str()).collect();
        let schema = pair_schema(&spec, &layout, &normalizer, snapshot.version(), &ids)?;
        Ok(PairSampler(Arc::new(SamplerState {
            snapshot,
            spec,
            schedule,
            episodes,
            layout,
            normalizer,
            excluded,
            schema,
            cache: FrameCache::default(),
        })))
    }

    /// The action normaliser fitted on the selected episodes (its parameters are also in the
    /// schema metadata, `touchline.normalizer`).
    pub fn normalizer(&self) -> &FittedNormalizer {
        &self.normalizer
    }

    /// Selected episodes that are not sampled, with the reason (too short for `min_dt`).
    pub fn excluded(&self) -> &[(EpisodeId, String)] {
        &self.excluded
    }

    /// The spec it draws by.
    pub fn spec(&self) -> &PairSpec {
        &self.spec
    }

    /// The shapes of its samples.
    pub fn layout(&self) -> &PairLayout {
        &self.layout
    }

    /// The schema of every batch (the wire format `touchline pairs` writes).
    pub fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    /// Ids of the selected episodes; `PlannedSample::episode` indexes this.
    pub fn episode_ids(&self) -> Vec<EpisodeId> {
        self.episodes.iter().map(|e| e.id.clone()).collect()
    }

    /// The samples of `epoch`.
    pub fn plan(&self, epoch: u32) -> Result<EpochPlan> {
        let anchors: Vec<Vec<u32>> = self.episodes.iter().map(|e| e.anchors.clone()).collect();
        plan_epoch(&anchors, &self.spec, epoch)
    }

    /// The batches (sample ranges) of `rank` of `world` in `plan`.
    pub fn shard(&self, plan: &EpochPlan, rank: usize, world: usize) -> Result<Vec<Range<usize>>> {
        shard_batches(
            plan.samples.len(),
            self.spec.batch_size,
            rank,
            world,
            self.spec.drop_last,
        )
    }

    /// Assembles the samples `range` of `plan` into one batch on the current runtime:
    /// reads the rows it needs (each stream's pages, then its pixels, one stream at a time),
    /// then the actions and noise. [`Self::stream`] runs this on the CPU runtime.
    pub async fn batch(&self, plan: &EpochPlan, range: Range<usize>) -> Result<RecordBatch> {
        let Some(samples) = plan.samples.get(range.clone()) else {
            return Err(invalid(
                "batch range",
                format!("within 0..{}", plan.samples.len()),
                format!("{range:?}"),
            ));
        };
        let requests = self.requests(samples)?;
        let side = self.spec.image_side.unwrap_or(touchline_store::TRAIN_IMAGE_SIDE);
        let mut pixels = Vec::with_capacity(self.layout.streams.len());
        let mut embedded = Vec::new();
        for (slot, (stream, shape)) in self.layout.streams.iter().zip(&self.layout.embeddings).enumerate() {
            match shape {
                Some(shape) => {
                    let table = TableName::Embeddings {
                        stream: stream.clone(),
                        encoder: shape.encoder.clone(),
                    };
                    let len = shape.width * shape.tokens;
                    embedded.push(
                        self.frame_values(slot, &table, &["embedding"], &requests, len, |rows, asked| {
                            embeddings(&table, rows, asked, len)
                        })
                        .await?,
                    );
                }
                None => {
                    let table = TableName::Media(stream.clone());
                    let columns = ["height", "width", "pixels"];
                    pixels.push(
                        self.frame_values(slot, &table, &columns, &requests, image_len(side), |rows, asked| {
                            images(stream, rows, asked, side)
                        })
                        .await?,
                    );
                }
            }
        }
        let forces = if self.layout.force_sensors > 0 {
            let sensors = self.layout.force_sensors;
            let len = sensors * FORCE_FIELD_LEN;
            self.frame_values(
                usize::MAX,
                &TableName::Frames,
                &["force_fields"],
                &requests,
                len,
                |rows, asked| force_fields(sensors, rows, asked),
            )
            .await?
        } else {
            Vec::new()
        };
        self.assemble(plan.epoch, range.start, samples, (pixels, embedded), forces)
    }

    /// Per request, the `len` values of its frame in `table` that `decode` makes of the rows:
    /// from the frame cache where it holds them, the others read in one take (only
    /// `columns`), decoded and kept while the cache's budget allows.
    async fn frame_values<T: Cacheable>(
        &self,
        slot: usize,
        table: &TableName,
        columns: &[&str],
        requests: &[(EpisodeId, FrameIndex)],
        len: usize,
        decode: impl FnOnce(&[Option<RecordBatch>], &[(EpisodeId, FrameIndex)]) -> Result<Vec<T>>,
    ) -> Result<Vec<T>> {
        let found = self.cache.lookup::<T>(slot, requests);
        let missing: Vec<(EpisodeId, FrameIndex)> = requests
            .iter()
            .zip(&found)
            .filter(|(_, found)| found.is_none())
            .map(|(request, _)| request.clone())
            .collect();
        let fresh = if missing.is_empty() {
            Vec::new()
        } else {
            let rows = self.snapshot.take_columns(table, &missing, columns).await?;
            decode(&rows, &missing)?
        };
        if fresh.len() != missing.len() * len {
            return Err(invalid(
                "decoded frame values",
                format!("{len} per frame of {table}"),
                format!("{} for {} frames", fresh.len(), missing.len()),
            ));
        }
        self.cache.keep(slot, &missing, &fresh, len);
        let mut fresh = fresh.chunks_exact(len.max(1));
        let mut out = Vec::with_capacity(requests.len() * len);
        for found in &found {
            match found.as_ref().and_then(T::unwrap) {
                Some(values) => out.extend_from_slice(values),
                None => out.extend_from_slice(fresh.next().unwrap_or_default()),
            }
        }
        Ok(out)
    }

    /// Keeps up to `bytes` of decoded frame values (images at the spec's side, embeddings,
    /// force fields) for later batches: a training run's epochs after the first then read
    /// nothing the cache holds. Off (0) by default: a service stream draws each batch once.
    pub fn set_frame_cache(&self, bytes: usize) {
        self.cache.set_budget(bytes);
    }

    /// What the frame cache did so far.
    pub fn frame_cache_stats(&self) -> FrameCacheStats {
        self.cache.stats()
    }

    /// The (episode, frame) of every observation step of `samples`, sample-major.
    fn requests(&self, samples: &[PlannedSample]) -> Result<Vec<(EpisodeId, FrameIndex)>> {
        let mut requests = Vec::with_capacity(samples.len() * self.spec.chunk.n_obs_steps);
        for planned in samples {
            let episode = self.episode(planned)?;
            for (frame, _) in observation_frames(planned.frame as usize, &self.spec.chunk) {
                requests.push((episode.id.clone(), FrameIndex(frame as u32)));
            }
        }
        Ok(requests)
    }

    fn episode(&self, planned: &PlannedSample) -> Result<&EpisodeTrack> {
        self.episodes.get(planned.episode as usize).ok_or_else(|| {
            invalid(
                "planned episode",
                format!("< {}", self.episodes.len()),
                planned.episode.to_string(),
            )
        })
    }

    /// The batch of `samples` (global indices from `start`) with their images (per stream)
    /// and force fields.
    fn assemble(
        &self,
        epoch: u32,
        start: usize,
        samples: &[PlannedSample],
        (images, embeddings): (Vec<Vec<u8>>, Vec<Vec<f32>>),
        force_fields: Vec<f32>,
    ) -> Result<RecordBatch> {
        let mut parts = self.gather(epoch, start, samples)?;
        // Into the policy's normalised space, where its denoiser (and so our noise) works.
        self.normalizer.apply(&mut parts.action);
        self.normalizer.apply(&mut parts.negative);
        self.add_noise(epoch, start, &mut parts)?;
        parts.images = images;
        parts.embeddings = embeddings;
        parts.force_fields = force_fields;
        let arrays = pair_columns(&self.spec, &self.layout, parts)?
            .into_iter()
            .map(|(_, array)| array)
            .collect();
        RecordBatch::try_new(self.schema.clone(), arrays).map_err(|e| TransformError::Arrow {
            context: "pair batch".into(),
            source: Box::new(e),
        })
    }

    /// Per sample: the observation window's state and joints, the action chunk and the
    /// explicit negative's (not yet normalised or noised).
    fn gather(&self, epoch: u32, start: usize, samples: &[PlannedSample]) -> Result<BatchParts> {
        let spec = &self.spec;
        let (n, n_obs, horizon) = (samples.len(), spec.chunk.n_obs_steps, spec.chunk.horizon);
        let n_joints = self.layout.joint_names.len();
        let per_sample = horizon * self.layout.action_dim;
        let mut parts = BatchParts {
            sample_index: ((start as u64)..(start + n) as u64).collect(),
            group_index: samples.iter().map(|s| s.group).collect(),
            frame_index: samples.iter().map(|s| s.frame).collect(),
            episode_ids: Vec::with_capacity(n),
            timestamps: Vec::with_capacity(n),
            obs_index: Vec::with_capacity(n * n_obs),
            obs_pad: Vec::with_capacity(n * n_obs),
            state: Vec::with_capacity(n * n_obs * self.layout.state_dim),
            obs_joints: Vec::with_capacity(n * n_obs * n_joints),
            action: Vec::with_capacity(n * per_sample),
            action_pad: Vec::with_capacity(n * horizon),
            action_joints: Vec::with_capacity(n * horizon * n_joints),
            negative_dt: Vec::with_capacity(n),
            negative: Vec::with_capacity(n * per_sample),
            ..BatchParts::default()
        };
        for (k, planned) in samples.iter().enumerate() {
            let episode = self.episode(planned)?;
            let t = planned.frame as usize;
            parts.episode_ids.push(episode.id.to_string());
            parts.timestamps.push(t as f64 / episode.fps);
            for (frame, pad) in observation_frames(t, &spec.chunk) {
                let missing = || {
                    invalid(
                        "planned frame",
                        format!("< {} in {}", episode.tracks.len(), episode.id),
                        frame.to_string(),
                    )
                };
                let arms = episode.tracks.get(frame).ok_or_else(missing)?;
                let joints = episode.joints.get(frame).map(Vec::as_slice).unwrap_or_default();
                parts.obs_index.push(frame as u32);
                parts.obs_pad.push(pad);
                match spec.action_space {
                    ActionSpace::EePose | ActionSpace::EeAbsolute => {
                        parts.state.extend(absolute_state(arms, spec.chunk.rotation)?)
                    }
                    ActionSpace::Joints | ActionSpace::JointsRelative => parts.state.extend_from_slice(joints),
                }
                if n_joints > 0 {
                    parts.obs_joints.extend_from_slice(joints);
                }
            }
            if n_joints > 0 {
                parts
                    .action_joints
                    .extend(joint_chunk(&episode.joints, t, &spec.chunk)?.values);
            }
            let chunk = action_chunk(spec, episode, t)?;
            parts.action.extend_from_slice(&chunk.values);
            parts.action_pad.extend_from_slice(&chunk.is_pad);
            let (shifted, dt) = self.negative_frame(episode.tracks.len(), t, (start + k) as u64, epoch);
            parts.negative_dt.push(dt);
            parts.negative.extend(action_chunk(spec, episode, shifted)?.values);
        }
        Ok(parts)
    }

    /// Noise: one decision, one step and one eps per sample, shared by the sample's positive
    /// and its explicit negative so that the noise level is no cue.
    fn add_noise(&self, epoch: u32, start: usize, parts: &mut BatchParts) -> Result<()> {
        let spec = &self.spec;
        let fraction = spec.noise.fraction(epoch);
        let per_sample = spec.chunk.horizon * self.layout.action_dim;
        let n = parts.sample_index.len();
        for (k, (clean, clean_negative)) in parts
            .action
            .chunks(per_sample.max(1))
            .zip(parts.negative.chunks(per_sample.max(1)))
            .take(n)
            .enumerate()
        {
            let key = DrawKey {
                seed: spec.seed,
                epoch,
                sample: (start + k) as u64,
            };
            let noised_here = spec.noise.mode != NoiseMode::None && key.uniform(DrawStream::NoiseOrNot, 0) < fraction;
            if !noised_here {
                parts.noised.extend_from_slice(clean);
                parts.noised_negative.extend_from_slice(clean_negative);
                parts.noise.extend(std::iter::repeat_n(0.0f32, per_sample));
                parts.noise_valid.push(false);
                parts.noise_step.push(None);
                parts.flow_t.push(None);
                continue;
            }
            let step = geometric(
                key.uniform(DrawStream::NoiseStep, 0),
                spec.noise.p,
                spec.noise.steps - 1,
            )?;
            let eps = key.normals(DrawStream::Epsilon, per_sample);
            match (&self.schedule, spec.noise.mode, spec.noise.flow_time) {
                (Some(schedule), NoiseMode::Diffusion, _) => {
                    parts.noised.extend(schedule.add_noise(clean, &eps, step)?);
                    parts
                        .noised_negative
                        .extend(schedule.add_noise(clean_negative, &eps, step)?);
                    parts.flow_t.push(None);
                    parts.noise_step.push(Some(step as i32));
                }
                (_, _, FlowTime::Beta { alpha, beta }) => {
                    // Uniforms 1, 2, ... of the step's stream (0 is the geometric's).
                    let mut index = 0u32;
                    let draw = beta_draw(alpha, beta, &mut || {
                        index += 1;
                        key.uniform(DrawStream::NoiseStep, index)
                    });
                    let t = 0.999 * draw + 0.001;
                    parts.noised.extend(flow_interpolate(clean, &eps, t)?);
                    parts.noised_negative.extend(flow_interpolate(clean_negative, &eps, t)?);
                    parts.flow_t.push(Some(t as f32));
                    parts.noise_step.push(None);
                }
                (_, _, FlowTime::Geometric) => {
                    let t = (step + 1) as f64 / spec.noise.steps as f64;
                    parts.noised.extend(flow_interpolate(clean, &eps, t)?);
                    parts.noised_negative.extend(flow_interpolate(clean_negative, &eps, t)?);
                    parts.flow_t.push(Some(t as f32));
                    parts.noise_step.push(Some(step as i32));
                }
            }
            parts.noise.extend_from_slice(&eps);
            parts.noise_valid.push(true);
        }
        Ok(())
    }

    /// `t + dt` with `|dt| ~ U{min_dt..=max_dt}` and a random sign; the other sign where
    /// that one leaves the episode, the farthest frame where both do.
    fn negative_frame(&self, frames: usize, t: usize, sample: u64, epoch: u32) -> (usize, i32) {
        let key = DrawKey {
            seed: self.spec.seed,
            epoch,
            sample,
        };
        let span = self.spec.max_dt - self.spec.min_dt + 1;
        let magnitude = self.spec.min_dt + below(&key, DrawStream::NegativeOffset, 0, span);
        let forward_first = key.uniform(DrawStream::NegativeOffset, 1) < 0.5;
        let forward = (t + magnitude < frames).then_some(t + magnitude);
        let backward = t.checked_sub(magnitude);
        let chosen = match (forward_first, forward, backward) {
            (true, Some(f), _) | (false, Some(f), None) => f,
            (_, _, Some(b)) => b,
            (_, None, None) => {
                // Both directions leave a short episode: the farthest frame is the hardest
                // negative there is.
                if t >= frames.saturating_sub(1) - t {
                    0
                } else {
                    frames.saturating_sub(1)
                }
            }
        };
        (chosen, chosen as i32 - t as i32)
    }

    /// Every batch of `rank` of `world` in `epoch`, in order (plan, shard and [`Self::stream`]).
    pub fn epoch_stream(
        self: &Arc<Self>,
        epoch: u32,
        rank: usize,
        world: usize,
        concurrency: usize,
    ) -> Result<impl Stream<Item = Result<RecordBatch>> + use<>> {
        let plan = self.plan(epoch)?;
        let batches = self.shard(&plan, rank, world)?;
        Ok(self.stream(Arc::new(plan), batches, concurrency))
    }

    /// Assembles `batches` of `plan` on the CPU runtime (its own threads, one per core or as
    /// [`touchline_store::init_cpu_threads`] set them), up to `concurrency` at a time; yields them in
    /// order. The bytes do not depend on `concurrency` or the number of threads.
    pub fn stream(
        self: &Arc<Self>,
        plan: Arc<EpochPlan>,
        batches: Vec<Range<usize>>,
        concurrency: usize,
    ) -> impl Stream<Item = Result<RecordBatch>> + use<> {
        let sampler = Arc::clone(self);
        futures::stream::iter(batches)
            .map(move |range| {
                let sampler = Arc::clone(&sampler);
                let plan = Arc::clone(&plan);
                // On the CPU runtime's threads, not the caller's (a server's) workers.
                touchline_store::spawn_cpu_future("assembling a pair batch", async move {
                    sampler.batch(&plan, range).await
                })
            })
            .buffered(concurrency.max(1))
            .map(|joined| joined.map_err(TransformError::from).and_then(|r| r))
    }
}

/// Each frame's joint vector with every arm's gripper after that arm's joints: the recorder's
/// order (the fork's `bi_arx5._motors_ft`: `left_joint_1..6, left_gripper, right_joint_1..6,
/// right_gripper`). The store keeps the gripper in the arm state, as recorded.
pub(crate) fn with_grippers(
    joints: Vec<Vec<f32>>,
    tracks: &[Vec<ArmState>],
    episode: &EpisodeId,
) -> Result<Vec<Vec<f32>>> {
    joints
        .into_iter()
        .zip(tracks)
        .enumerate()
        .map(|(k, (q, arms))| {
            if arms.is_empty() || q.len() % arms.len() != 0 {
                return Err(TransformError::EpisodeMismatch {
                    episode: episode.to_string(),
                    field: "joint_positions",
                    expected: format!("the same number of joints per arm ({} arms) at frame {k}", arms.len()),
                    got: q.len().to_string(),
                });
            }
            let per_arm = q.len() / arms.len();
            let mut out = Vec::with_capacity(q.len() + arms.len());
            for (arm, joints) in arms.iter().zip(q.chunks(per_arm.max(1))) {
                out.extend_from_slice(joints);
                out.push(arm.gripper_width);
            }
            Ok(out)
        })
        .collect()
}

/// The names of [`with_grippers`]' values: each arm's joints, then `<prefix>gripper` where the
/// arm's joints share a `<prefix>joint_` stem (`left_joint_1` -> `left_gripper`), else
/// `arm<k>_gripper`.
pub(crate) fn with_gripper_names(names: &[String], arms: usize, episode: &EpisodeId) -> Result<Vec<String>> {
    if arms == 0 || !names.len().is_multiple_of(arms) || names.is_empty() {
        return Err(TransformError::EpisodeMismatch {
            episode: episode.to_string(),
            field: "joint_names",
            expected: format!("the same number of joints for each of {arms} arms"),
            got: format!("{names:?}"),
        });
    }
    let per_arm = names.len() / arms;
    let mut out = Vec::with_capacity(names.len() + arms);
    for (k, arm) in names.chunks(per_arm).enumerate() {
        out.extend(arm.iter().cloned());
        let prefix = arm.first().and_then(|n| n.find("joint").map(|at| &n[..at]));
        out.push(match prefix {
            Some(p) if arm.iter().all(|n| n.starts_with(p)) => format!("{p}gripper"),
            _ => format!("arm{k}_gripper"),
        });
    }
    Ok(out)
}

/// One selected episode's tracks (and joints where `joint_count` is given) with the frames
/// that can anchor a sample; `Ok(Err(why))` where it has none (too short for `min_dt`).
pub(crate) async fn read_episode(
    snapshot: &Snapshot,
    spec: &PairSpec,
    e: &EpisodeRecord,
    arms: usize,
    joint_count: Option<usize>,
) -> Result<std::result::Result<EpisodeTrack, String>> {
    let tracks = snapshot.arm_tracks(&e.id).await?;
    if !spec.action_space.uses_joints() && tracks.iter().flatten().any(|arm| arm.base_from_ee.is_none()) {
        return Err(TransformError::EpisodeMismatch {
            episode: e.id.to_string(),
            field: "end-effector pose",
            expected: "poses for an end-effector action space (recorded in joint space: use `joints`)".into(),
            got: "arms without poses".into(),
        });
    }
    if let Some((bad, arms_at)) = tracks.iter().enumerate().find(|(_, arms_at)| arms_at.len() != arms) {
        return Err(TransformError::EpisodeMismatch {
            episode: e.id.to_string(),
            field: "arms",
            expected: format!("{arms} per frame"),
            got: format!("{} at frame {bad}", arms_at.len()),
        });
    }
    let joints = if let Some(expected) = joint_count {
        let per_frame = snapshot
            .joint_tracks(&e.id)
            .await?
            .into_iter()
            .enumerate()
            .map(|(k, j)| match j {
                Some(j) if j.len() == expected => Ok(j),
                other => Err(TransformError::EpisodeMismatch {
                    episode: e.id.to_string(),
                    field: "joint_positions",
                    expected: format!("{expected} values at frame {k}"),
                    got: other.map_or("none".into(), |j| j.len().to_string()),
                }),
            })
            .collect::<Result<Vec<_>>>()?;
        with_grippers(per_frame, &tracks, &e.id)?
    } else {
        Vec::new()
    };
    // A usable t has a frame at least min_dt away for its explicit negative.
    let len = tracks.len();
    let anchors: Vec<u32> = tracks
        .iter()
        .enumerate()
        .filter(|(_, arms_at)| !spec.skip_lost || arms_at.iter().all(|a| a.tracking != TrackingState::Lost))
        .filter(|&(t, _)| t >= spec.min_dt || t + spec.min_dt < len)
        .map(|(t, _)| t as u32)
        .collect();
    if anchors.is_empty() {
        return Ok(Err(format!(
            "{len} frames: no usable frame with another at least min_dt = {} frames away",
            spec.min_dt
        )));
    }
    Ok(Ok(EpisodeTrack {
        id: e.id.clone(),
        fps: e.fps,
        tracks,
        joints,
        anchors,
    }))
}

/// Refuses a selection whose episodes do not share the layout of the first: arms, force
/// sensors, joint names and the chosen image streams.
pub(crate) fn check_shared_layout(
    selected: &[EpisodeRecord],
    spec: &PairSpec,
    streams: &[StreamName],
    force_sensors: usize,
    need_joints: bool,
) -> Result<()> {
    let Some(first) = selected.first() else {
        return Ok(());
    };
    let arms = usize::from(first.arms);
    for e in selected {
        let mismatch = |field: &'static str, expected: String, got: String| TransformError::EpisodeMismatch {
            episode: e.id.to_string(),
            field,
            expected: format!(
                "{expected} (the samples of one sampler share a layout: select episodes by system or task)"
            ),
            got,
        };
        if usize::from(e.arms) != arms {
            return Err(mismatch(
                "arms",
                format!("{arms} like {}", first.id),
                e.arms.to_string(),
            ));
        }
        if spec.force_fields && e.force_sensors.len() != force_sensors {
            return Err(mismatch(
                "force_sensors",
                format!("{force_sensors} sensors like {}", first.id),
                e.force_sensors.len().to_string(),
            ));
        }
        if need_joints && (e.joint_names.is_empty() || e.joint_names != first.joint_names) {
            return Err(mismatch(
                "joint_names",
                format!("{:?} like {}", first.joint_names, first.id),
                format!("{:?}", e.joint_names),
            ));
        }
        if let Some(missing) = streams.iter().find(|s| !e.media_streams.contains(s)) {
            return Err(mismatch(
                "media_streams",
                format!("a `{missing}` stream"),
                format!(
                    "{:?}",
                    e.media_streams.iter().map(StreamName::as_str).collect::<Vec<_>>()
                ),
            ));
        }
    }
    Ok(())
}

/// The spec's normaliser: given parameters as they are (checked against the action's
/// dimensions), else fitted with a mode per dimension (one for all, or per group) on every
/// chunk of `episodes`, off the async runtime's threads. The spec and tracks move to the
/// blocking thread and back.
pub(crate) async fn resolve_normalizer(
    spec: PairSpec,
    episodes: Vec<EpisodeTrack>,
    groups: &[DimGroup],
) -> Result<(PairSpec, Vec<EpisodeTrack>, FittedNormalizer)> {
    let modes: Vec<Normalizer> = match &spec.normalizer {
        // Given parameters (a checkpoint's, a policy's) are used as they are: the batches do
        // not depend on which episodes are selected beside each other.
        NormalizerSpec::Fitted(given) => {
            given.check(Some(groups.len()))?;
            let given = given.clone();
            return Ok((spec, episodes, given));
        }
        NormalizerSpec::Kind(kind) => vec![*kind; groups.len()],
        NormalizerSpec::Groups(g) => groups.iter().map(|&group| g.mode(group)).collect(),
    };
    let (spec, episodes, fitted) = touchline_store::spawn_cpu("fitting the action normaliser", move || {
        let fitted = fit_normalizer(&spec, &episodes, &modes);
        (spec, episodes, fitted)
    })
    .await?;
    Ok((spec, episodes, fitted?))
}

/// Fits `modes` (one per action dimension) on every frame's chunk of `episodes` (padded
/// steps left out), the same chunks `touchline stats` counts, so the batch is normalised as
/// the policy's data.
pub(crate) fn fit_normalizer(
    spec: &PairSpec,
    episodes: &[EpisodeTrack],
    modes: &[Normalizer],
) -> Result<FittedNormalizer> {
    let first = episodes
        .first()
        .ok_or_else(|| invalid("normalizer", "at least one episode to fit on", "none"))?;
    let dim = action_chunk(spec, first, 0)?.dim;
    let names: Vec<String> = (0..dim).map(|d| format!("action.{d}")).collect();
    // Already a CPU task: its episodes over the cores.
    let per_episode = touchline_store::par_map(episodes, |episode| -> Result<FeatureStats> {
        let mut stats = FeatureStats::new(names.clone(), DEFAULT_ALPHA)?;
        for t in 0..episode.tracks.len() {
            let chunk = action_chunk(spec, episode, t)?;
            for (step, pad) in chunk.is_pad.iter().enumerate() {
                if !pad {
                    stats.add(chunk.step(step))?;
                }
            }
        }
        Ok(stats)
    });
    let mut total = FeatureStats::new(names, DEFAULT_ALPHA)?;
    for stats in per_episode {
        total.merge(&stats?)?;
    }
    if modes.len() != dim {
        return Err(invalid(
            "normalizer",
            format!("{} values per action step", modes.len()),
            dim.to_string(),
        ));
    }
    Ok(FittedNormalizer::fit_modes(modes, &total))
}
