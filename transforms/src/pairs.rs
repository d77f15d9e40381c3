//! Contrastive pairs with noise augmentation: what CPM training consumes.
//!
//! A sample is an observation `O_t` (the `n_obs_steps` window of images, force fields and
//! absolute state ending at frame `t`) and the relative action chunk `A_t` starting at `t`:
//! the positive pair. Negatives come from the same episode at other time steps: a batch is
//! made of *groups*, each holding `group_size` time steps of one episode spaced `g` frames
//! apart (`g ~ U{min_dt..=max_dt}` per episode and epoch), so that every off-diagonal entry
//! of a group's block of the InfoNCE matrix is a hard temporal negative `(O_{t+dt}, A_t)` or
//! `(O_t, A_{t+dt})`; the rest of the batch gives the usual in-batch negatives. Each sample
//! also carries one explicit `A_{t+dt}` with `|dt|` in `[min_dt, max_dt]`.
//!
//! Every random quantity is a pure function of (seed, epoch, global sample index) through
//! Philox ([`DrawKey`]): a batch has the same bytes whatever the thread count or the world
//! size, and the shards of the `world` ranks partition an epoch exactly.
//!
//! The planning half ([`plan_epoch`], [`shard_batches`]) is sans-IO; [`PairSampler`] reads
//! the rows a batch needs from a [`Snapshot`] and assembles an Arrow [`RecordBatch`] in the
//! schema of [`PairSampler::schema`] (documented in docs/FORMAT.md, "Pair batches").

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::ops::Range;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array, RecordBatch,
    StringArray, UInt8Array, UInt32Array, UInt64Array,
};
use arrow::buffer::{BooleanBuffer, NullBuffer};
use arrow::datatypes::{DataType, Field, Float32Type, Schema, SchemaRef, UInt32Type};
use futures::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FORCE_FIELD_LEN, FrameIndex, Snapshot, StreamName, TableName,
    TrackingState,
};

use crate::actions::{
    ActionChunk, ChunkSpec, absolute_chunk, absolute_state, joint_chunk, observation_frames, relative_chunk,
};
use crate::error::{Result, TransformError};
use crate::frame_cache::{Cacheable, FrameCache, FrameCacheStats};
use crate::noise::{DdpmSchedule, DrawKey, DrawStream, beta_draw, flow_interpolate, geometric};
use crate::normalize::{DimGroup, FittedNormalizer, Normalizer, NormalizerSpec};
use crate::stats::{DEFAULT_ALPHA, FeatureStats};

/// How actions are noised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum NoiseMode {
    /// Clean actions only.
    None,
    /// DDPM: `A_k = sqrt(abar_k) A + sqrt(1 - abar_k) eps`, squaredcos_cap_v2 schedule.
    Diffusion,
    /// Flow matching (pi0: `t = 1` is noise): `x_t = (1 - t) A + t eps`, `t` drawn as
    /// [`NoiseSpec::flow_time`] says.
    Flow,
}

/// How a flow-matching sample's `t` is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum FlowTime {
    /// The policy's training distribution: `t = 0.999 Beta(alpha, beta) + 0.001` (openpi's
    /// `pi0.py` `compute_loss`: `jax.random.beta(rng, 1.5, 1) * 0.999 + 0.001`; LeRobot's pi0
    /// and pi0.5: `time_sampling_beta_alpha = 1.5`, `_beta = 1.0`, scale 0.999, offset 0.001).
    Beta {
        /// First shape parameter (pi0: 1.5).
        alpha: f64,
        /// Second shape parameter (pi0: 1.0).
        beta: f64,
    },
    /// DynaGuide's geometric steps on a grid of `steps` (`t = (k + 1) / steps`, `k ~
    /// Geometric(p)` clipped): mostly near-clean actions. `steps` is the CPM's resolution of
    /// `t`, not the policy's number of integration steps: keep it fine (e.g. 100).
    Geometric,
}

impl Default for FlowTime {
    fn default() -> Self {
        FlowTime::Beta { alpha: 1.5, beta: 1.0 }
    }
}

/// Noise augmentation of the action (the paper's "noise pretraining"), applied in the
/// normalised action space of [`PairSpec::normalizer`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseSpec {
    /// How actions are noised.
    pub mode: NoiseMode,
    /// Training steps T of the schedule (Diffusion Policy: 100).
    pub steps: usize,
    /// `k ~ Geometric(p)`, failures before success, clipped to `[0, steps - 1]` (DynaGuide: 0.05).
    pub p: f64,
    /// The noised fraction's ceiling (DynaGuide: 0.5).
    pub max_fraction: f64,
    /// DynaGuide's ramp (`train_dynaguide.py`: `chance_of_mask = min(0.5, i / num_epochs)`):
    /// epoch `e` noises `min(max_fraction, e / epochs)` of the samples, `epochs` being the
    /// training run's length (`touchline train cpm` sets it to the run's `epochs`); 0 noises
    /// `max_fraction` from the first epoch.
    pub epochs: u32,
    /// Flow matching: how `t` is drawn (default: pi0's Beta(1.5, 1)).
    pub flow_time: FlowTime,
}

impl Default for NoiseSpec {
    fn default() -> Self {
        NoiseSpec {
            mode: NoiseMode::Diffusion,
            steps: 100,
            p: 0.05,
            max_fraction: 0.5,
            epochs: 100,
            flow_time: FlowTime::default(),
        }
    }
}

impl NoiseSpec {
    /// The fraction of samples noised in `epoch`.
    pub fn fraction(&self, epoch: u32) -> f64 {
        if self.epochs == 0 {
            return self.max_fraction;
        }
        (f64::from(epoch) / f64::from(self.epochs)).min(self.max_fraction)
    }

    fn check(&self) -> Result<()> {
        if self.steps == 0 || !(self.p > 0.0 && self.p <= 1.0) {
            return Err(invalid(
                "noise",
                "steps >= 1 and p in (0, 1]",
                format!("steps {}, p {}", self.steps, self.p),
            ));
        }
        if let FlowTime::Beta { alpha, beta } = self.flow_time
            && !(alpha > 0.0 && beta > 0.0 && alpha.is_finite() && beta.is_finite())
        {
            return Err(invalid(
                "noise flow_time",
                "beta shape parameters alpha > 0 and beta > 0",
                format!("alpha {alpha}, beta {beta}"),
            ));
        }
        if !(0.0..=1.0).contains(&self.max_fraction) {
            return Err(invalid(
                "noise max_fraction",
                "in [0, 1]",
                self.max_fraction.to_string(),
            ));
        }
        Ok(())
    }
}

/// What the `action` columns of a batch hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ActionSpace {
    /// Relative end-effector chunks: per arm position, rotation (`chunk.rotation`) relative
    /// to its pose at `t`, and gripper width (TacUMI, SLAM-UMI).
    #[default]
    EePose,
    /// Absolute end-effector poses in the robot base frame, per arm position, rotation and
    /// gripper width: what the TouchGuide fork records as `action` for TacUMI (`tcp.x ..
    /// tcp.r6, gripper.pos`), so the space a policy trained on it acts in.
    EeAbsolute,
    /// Absolute joint positions with each arm's gripper after its joints, in the recorder's
    /// order (the paper's dual-arm tasks: "the robot's absolute joint space"; the fork's
    /// `bi_arx5`: `left_joint_1..6, left_gripper, right_joint_1..6, right_gripper`, 14 values).
    Joints,
    /// Joint positions (and grippers) minus those at `t`.
    JointsRelative,
}

impl ActionSpace {
    fn uses_joints(self) -> bool {
        matches!(self, ActionSpace::Joints | ActionSpace::JointsRelative)
    }
}

/// What each value of an action step is, for per-group normalisation: per arm position,
/// rotation and gripper (end-effector spaces) or joints and gripper (joint spaces).
fn dim_groups(action_space: ActionSpace, chunk: &ChunkSpec, arms: usize, joint_values: usize) -> Vec<DimGroup> {
    let mut groups = Vec::new();
    for _ in 0..arms {
        if action_space.uses_joints() {
            // The arm's joints, then its gripper (see `with_grippers`).
            let per_arm = joint_values / arms.max(1);
            groups.extend(std::iter::repeat_n(DimGroup::Joint, per_arm.saturating_sub(1)));
        } else {
            groups.extend([DimGroup::Position; 3]);
            groups.extend(std::iter::repeat_n(DimGroup::Rotation, chunk.rotation.dim()));
        }
        groups.push(DimGroup::Gripper);
    }
    groups
}

/// Which episodes a sampler draws from.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeFilter {
    /// Collection systems to include; empty: all.
    pub systems: Vec<CollectionSystem>,
    /// Tasks to include; empty: all.
    pub tasks: Vec<String>,
    /// Also sample episodes marked invalid (tracking lost, too short).
    pub include_invalid: bool,
    /// Also sample attempts the source marks as failed (`success = false`); by default only
    /// expert demonstrations are trained on.
    pub include_failed: bool,
    /// Only these episodes; empty: all (a validation split names its held-out episodes here).
    pub ids: Vec<EpisodeId>,
    /// Never these episodes (the training side of a split).
    pub exclude_ids: Vec<EpisodeId>,
    /// A deterministic train/validation split of the episodes the rest of the filter admits:
    /// the same rule on every machine, so a trainer and a server agree on it by the spec alone.
    pub holdout: Option<Holdout>,
}

/// Which side of a [`Holdout`] a sampler draws from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SplitPart {
    /// Every episode not held out.
    Train,
    /// The held-out episodes.
    Validation,
}

/// Of the admitted episodes sorted by id, every `round(1 / fraction)`-th from the first (at
/// least every second) is held out; with fewer than two there is nothing to hold out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Holdout {
    /// Fraction held out, in (0, 1).
    pub fraction: f64,
    /// The side drawn from.
    pub part: SplitPart,
}

// Fractions are checked to be finite by `PairSpec::check`.
impl Eq for Holdout {}

impl Holdout {
    /// Whether the episode at `index` of `count` admitted ones (sorted by id) is on `part`.
    pub fn keeps(&self, index: usize, count: usize) -> bool {
        let every = (1.0 / self.fraction).round().max(2.0) as usize;
        let held_out = count >= 2 && index.is_multiple_of(every);
        held_out == (self.part == SplitPart::Validation)
    }
}

impl EpisodeFilter {
    fn admits(&self, episode: &EpisodeRecord) -> bool {
        (self.include_invalid || episode.valid)
            && (self.include_failed || episode.success != Some(false))
            && (self.systems.is_empty() || self.systems.contains(&episode.system))
            && (self.tasks.is_empty() || self.tasks.contains(&episode.task))
            && (self.ids.is_empty() || self.ids.contains(&episode.id))
            && !self.exclude_ids.contains(&episode.id)
    }
}

/// Which streams the sampler serves as a frozen encoder's embeddings instead of pixels (the
/// pair spec's `embeddings`): `"dinov2"`, or `{"wrist_cam": "dinov2"}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum EmbeddingChoice {
    /// Every stream, as the embeddings of this encoder name.
    Every(StreamName),
    /// The streams named, each as its encoder name's embeddings; the others as pixels.
    PerStream(BTreeMap<StreamName, StreamName>),
}

impl EmbeddingChoice {
    /// The encoder name `stream` is served by, if any.
    pub fn for_stream(&self, stream: &StreamName) -> Option<&StreamName> {
        match self {
            EmbeddingChoice::Every(name) => Some(name),
            EmbeddingChoice::PerStream(map) => map.get(stream),
        }
    }
}

impl From<StreamName> for EmbeddingChoice {
    fn from(name: StreamName) -> Self {
        EmbeddingChoice::Every(name)
    }
}

// By hand, not `untagged`: serde's untagged error ("did not match any variant") names neither
// the field's forms nor the bad stream name.
impl<'de> Deserialize<'de> for EmbeddingChoice {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        struct Choice;
        impl<'de> serde::de::Visitor<'de> for Choice {
            type Value = EmbeddingChoice;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("an encoder name for every stream, or a map from stream name to encoder name")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<Self::Value, E> {
                StreamName::new(v).map(EmbeddingChoice::Every).map_err(E::custom)
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> std::result::Result<Self::Value, A::Error> {
                BTreeMap::deserialize(serde::de::value::MapAccessDeserializer::new(map)).map(EmbeddingChoice::PerStream)
            }
        }
        deserializer.deserialize_any(Choice)
    }
}

/// The OpenAPI shape of [`EmbeddingChoice`] (no stream name's pattern: the service answers a
/// bad one with a 422 naming it).
#[derive(Debug, Serialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum EmbeddingChoiceSchema {
    /// One encoder name for every stream.
    Every(StreamName),
    /// Stream name to encoder name.
    PerStream(BTreeMap<StreamName, StreamName>),
}

/// The frozen-encoder embeddings one stream is served as.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct EmbeddingShape {
    /// The encoder name (`embeddings.<stream>.<encoder>`).
    pub encoder: StreamName,
    /// Values per token.
    pub width: usize,
    /// Tokens per image: 1 (the pooled embedding) or 1 + grid x grid (with patch tokens).
    pub tokens: usize,
}

/// Everything that defines the samples of an epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PairSpec {
    /// Seed of every random draw.
    pub seed: u64,
    /// Observation window and action chunk.
    pub chunk: ChunkSpec,
    /// Which episodes to sample.
    pub episodes: EpisodeFilter,
    /// Image streams of the observation; empty: every stream all selected episodes have.
    pub streams: Vec<StreamName>,
    /// Include the force fields of the observation frames.
    pub force_fields: bool,
    /// Include joint positions: `observation.joints` and absolute `action.joints` (every
    /// selected episode must have the same joints).
    pub joints: bool,
    /// Square training resolution of images; `None`: the store's training copy as it is.
    pub image_side: Option<u32>,
    /// Serve frozen-encoder embeddings (`embeddings.<stream>.<name>`, written by `touchline
    /// embed`) instead of pixels, as `observation.embeddings.<stream>`: one encoder name for
    /// every stream, or a map from stream to encoder name (the streams it leaves out are
    /// served as pixels, e.g. DINOv2 for the wrist camera and pixels for a co-trained ResNet18
    /// on touch).
    #[schema(value_type = Option<EmbeddingChoiceSchema>)]
    pub embeddings: Option<EmbeddingChoice>,
    /// Samples per batch.
    pub batch_size: usize,
    /// Time steps of one episode per group (1: no grouping, in-batch negatives only).
    pub group_size: usize,
    /// Range of `|dt|` in frames for temporal negatives.
    pub min_dt: usize,
    /// Upper end of that range.
    pub max_dt: usize,
    /// Noise augmentation of the actions.
    pub noise: NoiseSpec,
    /// What `action` holds.
    pub action_space: ActionSpace,
    /// How actions are normalised before noise is added: a mode (or modes per group) fitted
    /// on every chunk of the selected episodes under this spec's chunk and action space, or
    /// fitted parameters used as given (a checkpoint's or a base policy's).
    pub normalizer: NormalizerSpec,
    /// Drop the last partial batch and the batches that would give ranks unequal counts.
    pub drop_last: bool,
    /// Frames where an arm's tracking was lost are not used as `t`.
    pub skip_lost: bool,
}

impl Default for PairSpec {
    fn default() -> Self {
        PairSpec {
            seed: 0,
            chunk: ChunkSpec::default(),
            episodes: EpisodeFilter::default(),
            streams: Vec::new(),
            force_fields: true,
            joints: false,
            image_side: None,
            embeddings: None,
            batch_size: 64,
            group_size: 8,
            min_dt: 5,
            max_dt: 30,
            noise: NoiseSpec::default(),
            action_space: ActionSpace::default(),
            normalizer: NormalizerSpec::default(),
            drop_last: false,
            skip_lost: true,
        }
    }
}

impl PairSpec {
    /// Refuses specs that cannot be drawn: a bad chunk or noise spec, empty batches or
    /// groups, `min_dt` of 0 or above `max_dt`, and sizes past the limits one request may ask.
    pub fn check(&self) -> Result<()> {
        self.chunk.check()?;
        self.noise.check()?;
        self.normalizer.check()?;
        if let Some(holdout) = self.episodes.holdout
            && !(holdout.fraction > 0.0 && holdout.fraction < 1.0)
        {
            return Err(invalid(
                "episodes holdout fraction",
                "in (0, 1)",
                holdout.fraction.to_string(),
            ));
        }
        if self.batch_size == 0 || self.group_size == 0 {
            return Err(invalid(
                "pair spec",
                "batch_size and group_size of at least 1",
                format!("batch_size {}, group_size {}", self.batch_size, self.group_size),
            ));
        }
        if self.min_dt == 0 || self.max_dt < self.min_dt {
            return Err(invalid(
                "pair spec dt",
                "1 <= min_dt <= max_dt",
                format!("min_dt {}, max_dt {}", self.min_dt, self.max_dt),
            ));
        }
        if self.image_side.is_some_and(|side| side == 0 || side > MAX_IMAGE_SIDE) {
            return Err(invalid(
                "image_side",
                format!("1 to {MAX_IMAGE_SIDE} pixels"),
                format!("{:?}", self.image_side),
            ));
        }
        // A spec may come from an HTTP request: bound what one batch can allocate.
        let limits = [
            ("horizon", self.chunk.horizon, MAX_HORIZON),
            ("n_obs_steps", self.chunk.n_obs_steps, MAX_OBS_STEPS),
            ("batch_size", self.batch_size, MAX_BATCH),
            ("noise.steps", self.noise.steps, MAX_NOISE_STEPS),
        ];
        if let Some((name, value, max)) = limits.into_iter().find(|(_, value, max)| value > max) {
            return Err(invalid(
                "pair spec limit",
                format!("{name} <= {max}"),
                value.to_string(),
            ));
        }
        Ok(())
    }
}

const MAX_IMAGE_SIDE: u32 = 1024;
const MAX_HORIZON: usize = 1024;
const MAX_OBS_STEPS: usize = 64;
const MAX_BATCH: usize = 65_536;
const MAX_NOISE_STEPS: usize = 100_000;

fn invalid(field: &'static str, expected: impl Into<String>, got: impl Into<String>) -> TransformError {
    TransformError::InvalidInput {
        field,
        expected: expected.into(),
        got: got.into(),
    }
}

// ---------------------------------------------------------------------------------------------
// Planning (sans-IO)

/// One sample of an epoch: frame `frame` of the `episode`-th selected episode (in id order),
/// in group `group`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PlannedSample {
    /// Index into the sampler's episodes.
    pub episode: u32,
    /// The frame t of the positive pair.
    pub frame: u32,
    /// The group it belongs to.
    pub group: u32,
}

/// The samples of one epoch, in order; the global sample index is the position.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpochPlan {
    /// The epoch planned.
    pub epoch: u32,
    /// Every sample of the epoch, in batch order.
    pub samples: Vec<PlannedSample>,
    /// Episodes (indices) too short for a whole group spaced `min_dt` apart: their groups
    /// are shorter than `group_size` (never closer than `min_dt`).
    pub shortened: Vec<u32>,
}

impl EpochPlan {
    /// Every frame of the `episode`-th episode in order, each its own group: what scoring
    /// an episode's every frame reads.
    pub fn every_frame(episode: u32, frames: u32) -> Self {
        EpochPlan {
            epoch: 0,
            samples: (0..frames)
                .map(|frame| PlannedSample {
                    episode,
                    frame,
                    group: frame,
                })
                .collect(),
            shortened: Vec::new(),
        }
    }
}

/// A uniform integer in `0..n` (n >= 1) from one draw.
fn below(key: &DrawKey, stream: DrawStream, index: u32, n: usize) -> usize {
    ((key.uniform(stream, index) * n as f64) as usize).min(n.saturating_sub(1))
}

/// Orders the anchors of an epoch into groups. `anchors[e]` are the usable frames of episode
/// `e`, increasing. Per episode and epoch a spacing `g ~ U{min_dt..=max_dt}` is drawn (at
/// most `len / group_size`, so a residue class holds a whole group, but never below
/// `min_dt`); the anchors are split by residue class modulo `g` (consecutive ones are `g`
/// frames apart), each class rotated by a drawn phase and cut into groups of `group_size`,
/// so any two time steps of a group are at least `min_dt` frames apart. Full groups are
/// shuffled, then the shorter tail groups, shuffled, follow: with `batch_size` a multiple of
/// `group_size` every batch but the last few holds whole groups. Every anchor is in exactly
/// one group.
pub fn plan_epoch(anchors: &[Vec<u32>], spec: &PairSpec, epoch: u32) -> Result<EpochPlan> {
    spec.check()?;
    let mut full: Vec<(u32, Vec<u32>)> = Vec::new();
    let mut tails: Vec<(u32, Vec<u32>)> = Vec::new();
    let mut shortened = Vec::new();
    for (e, frames) in anchors.iter().enumerate() {
        if frames.is_empty() {
            continue;
        }
        let episode = e as u32;
        let key = DrawKey {
            seed: spec.seed,
            epoch,
            sample: u64::from(episode),
        };
        let widest = frames.len() / spec.group_size;
        let span = spec.max_dt - spec.min_dt + 1;
        let drawn = spec.min_dt + below(&key, DrawStream::Group, 0, span);
        let gap = drawn.min(widest).max(spec.min_dt);
        if widest < spec.min_dt && spec.group_size > 1 {
            shortened.push(episode);
        }
        for residue in 0..gap {
            let mut class: Vec<u32> = frames
                .iter()
                .copied()
                .filter(|f| *f as usize % gap == residue)
                .collect();
            if class.is_empty() {
                continue;
            }
            let phase = below(&key, DrawStream::Group, 1 + residue as u32, class.len());
            class.rotate_left(phase);
            for chunk in class.chunks(spec.group_size) {
                let group = (episode, chunk.to_vec());
                if chunk.len() == spec.group_size {
                    full.push(group);
                } else {
                    tails.push(group);
                }
            }
        }
    }
    shuffle(&mut full, spec.seed, epoch, DrawStream::Shuffle);
    shuffle(&mut tails, spec.seed, epoch, DrawStream::TailShuffle);
    let mut samples = Vec::with_capacity(anchors.iter().map(Vec::len).sum());
    for (group, (episode, frames)) in full.into_iter().chain(tails).enumerate() {
        samples.extend(frames.into_iter().map(|frame| PlannedSample {
            episode,
            frame,
            group: group as u32,
        }));
    }
    Ok(EpochPlan {
        epoch,
        samples,
        shortened,
    })
}

/// Fisher-Yates with one Philox draw per position.
fn shuffle<T>(items: &mut [T], seed: u64, epoch: u32, stream: DrawStream) {
    for i in (1..items.len()).rev() {
        let key = DrawKey {
            seed,
            epoch,
            sample: i as u64,
        };
        let j = below(&key, stream, 0, i + 1);
        items.swap(i, j);
    }
}

/// The sample ranges of the batches of `rank` out of `world`: batch `b` of the epoch goes to
/// rank `b mod world`. Without `drop_last` the ranks' batches partition `0..samples` exactly
/// (counts differ by at most one); with it, only full batches are served, the same number to
/// every rank.
pub fn shard_batches(
    samples: usize,
    batch_size: usize,
    rank: usize,
    world: usize,
    drop_last: bool,
) -> Result<Vec<Range<usize>>> {
    if world == 0 || rank >= world || batch_size == 0 {
        return Err(invalid(
            "shard",
            "rank < world_size, world_size >= 1, batch_size >= 1",
            format!("rank {rank}, world_size {world}, batch_size {batch_size}"),
        ));
    }
    let batches = if drop_last {
        samples / batch_size / world * world
    } else {
        samples.div_ceil(batch_size)
    };
    Ok((rank..batches)
        .step_by(world)
        .map(|b| b * batch_size..((b + 1) * batch_size).min(samples))
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Assembly

/// One selected episode, its arm tracks and the frames usable as `t`.
#[derive(Debug)]
struct EpisodeTrack {
    id: EpisodeId,
    /// Frame rate of the episode's frame clock (frame k is at k / fps).
    fps: f64,
    tracks: Vec<Vec<ArmState>>,
    /// Joint positions per frame, where the spec asks for them.
    joints: Vec<Vec<f32>>,
    anchors: Vec<u32>,
}

/// Shapes every selected episode shares.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PairLayout {
    /// Arms per frame.
    pub arms: usize,
    /// Values per action step.
    pub action_dim: usize,
    /// Values per observation step's state.
    pub state_dim: usize,
    /// Force sensors in the observation (0: none).
    pub force_sensors: usize,
    /// Joint names of `observation.joints` / `action.joints` (empty: not included).
    pub joint_names: Vec<String>,
    /// Image streams in the observation.
    pub streams: Vec<StreamName>,
    /// Side of the square images (`None`: the store's 224).
    pub image_side: Option<u32>,
    /// Per stream (the order of `streams`): its embeddings where the spec serves them
    /// instead of pixels.
    pub embeddings: Vec<Option<EmbeddingShape>>,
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
fn action_chunk(spec: &PairSpec, episode: &EpisodeTrack, t: usize) -> Result<ActionChunk> {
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
        let mut selected: Vec<EpisodeRecord> = snapshot
            .episodes()
            .await?
            .into_iter()
            .filter(|e| spec.episodes.admits(e))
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
        let schema = pair_schema(&spec, &layout, &normalizer, snapshot.version())?;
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
    /// [`crate::init_cpu_threads`] set them), up to `concurrency` at a time; yields them in
    /// order. The bytes do not depend on `concurrency` or the number of threads.
    pub fn stream(
        self: &Arc<Self>,
        plan: Arc<EpochPlan>,
        batches: Vec<Range<usize>>,
        concurrency: usize,
    ) -> impl Stream<Item = Result<RecordBatch>> + use<> {
        let sampler = Arc::clone(self);
        let cpu = crate::parallel::cpu_runtime();
        futures::stream::iter(batches)
            .map(move |range| {
                let sampler = Arc::clone(&sampler);
                let plan = Arc::clone(&plan);
                let work = async move { sampler.batch(&plan, range).await };
                // On the CPU runtime's threads, not the caller's (a server's) workers.
                match &cpu {
                    Some(cpu) => cpu.spawn(work),
                    None => tokio::spawn(work),
                }
            })
            .buffered(concurrency.max(1))
            .map(|joined| joined.map_err(TransformError::from).and_then(|r| r))
    }
}

fn image_len(side: u32) -> usize {
    side as usize * side as usize * 3
}

/// The values of every column of one batch, flat and sample-major ([`pair_columns`] gives
/// them their fields). Empty, it makes the schema.
#[derive(Debug, Default)]
struct BatchParts {
    sample_index: Vec<u64>,
    group_index: Vec<u32>,
    episode_ids: Vec<String>,
    frame_index: Vec<u32>,
    timestamps: Vec<f64>,
    obs_index: Vec<u32>,
    obs_pad: Vec<bool>,
    state: Vec<f32>,
    /// Per stream of the layout, in its order.
    images: Vec<Vec<u8>>,
    /// Per stream, where the spec serves embeddings instead of images.
    embeddings: Vec<Vec<f32>>,
    obs_joints: Vec<f32>,
    force_fields: Vec<f32>,
    action: Vec<f32>,
    action_pad: Vec<bool>,
    action_joints: Vec<f32>,
    noised: Vec<f32>,
    noise: Vec<f32>,
    noise_valid: Vec<bool>,
    noise_step: Vec<Option<i32>>,
    flow_t: Vec<Option<f32>>,
    negative_dt: Vec<i32>,
    negative: Vec<f32>,
    noised_negative: Vec<f32>,
}

fn wrong_type(column: &'static str) -> TransformError {
    invalid(column, "the store's column type", "another type")
}

/// The one value of `name` in a one-row batch.
fn cell<'a, T>(
    row: &'a RecordBatch,
    name: &'static str,
    cast: impl Fn(&'a dyn Array) -> Option<&'a T>,
) -> Result<&'a T> {
    row.column_by_name(name)
        .filter(|c| !c.is_empty())
        .and_then(|c| cast(c.as_ref()))
        .ok_or_else(|| wrong_type(name))
}

/// Pixels of the `requests` rows of one stream at `side` x `side`, request order.
fn images(
    stream: &StreamName,
    rows: &[Option<RecordBatch>],
    requests: &[(EpisodeId, FrameIndex)],
    side: u32,
) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(requests.len() * image_len(side));
    for (row, (episode, frame)) in rows.iter().zip(requests) {
        let row = row.as_ref().ok_or_else(|| TransformError::MissingRow {
            table: format!("media.{stream}"),
            episode: episode.to_string(),
            frame: frame.0,
        })?;
        let height = cell(row, "height", |c| c.as_primitive_opt::<UInt32Type>())?.value(0);
        let width = cell(row, "width", |c| c.as_primitive_opt::<UInt32Type>())?.value(0);
        let pixels = cell(row, "pixels", |c| c.as_binary_opt::<i32>())?.value(0);
        if height == side && width == side {
            out.extend_from_slice(pixels);
        } else {
            out.extend(resize_rgb(pixels, width, height, side).ok_or_else(|| {
                invalid(
                    "media pixels",
                    format!(
                        "{height} x {width} x 3 bytes in media.{stream} of {episode} frame {}",
                        frame.0
                    ),
                    format!("{} bytes", pixels.len()),
                )
            })?);
        }
    }
    Ok(out)
}

/// The embeddings each of `streams` is served as under `spec.embeddings`: every table named
/// must be in the snapshot with its entry in the `embeddings` attachment (`width` values per
/// token, `tokens` per image; an entry of an earlier build has no `tokens`: one).
fn embedding_shapes(
    snapshot: &Snapshot,
    spec: &PairSpec,
    streams: &[StreamName],
) -> Result<Vec<Option<EmbeddingShape>>> {
    let Some(choice) = &spec.embeddings else {
        return Ok(vec![None; streams.len()]);
    };
    if let EmbeddingChoice::PerStream(map) = choice
        && let Some(unknown) = map.keys().find(|s| !streams.contains(s))
    {
        return Err(invalid(
            "embeddings",
            format!(
                "streams of the observation: {}",
                streams.iter().map(StreamName::as_str).collect::<Vec<_>>().join(", ")
            ),
            unknown.as_str(),
        ));
    }
    let attachment = snapshot.manifest().attachments.get("embeddings");
    let mut shapes = Vec::with_capacity(streams.len());
    for stream in streams {
        let Some(encoder) = choice.for_stream(stream) else {
            shapes.push(None);
            continue;
        };
        let table = TableName::Embeddings {
            stream: stream.clone(),
            encoder: encoder.clone(),
        };
        let entry = attachment
            .and_then(|a| a.get(table.to_string()))
            .filter(|_| snapshot.manifest().tables.contains_key(&table));
        let Some(width) = entry.and_then(|e| e.get("width")).and_then(serde_json::Value::as_u64) else {
            return Err(invalid(
                "embeddings",
                format!(
                    "table {table} in version {} (run `touchline embed --name {encoder}`)",
                    snapshot.version()
                ),
                "no such table",
            ));
        };
        let tokens = entry
            .and_then(|e| e.get("tokens"))
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(1);
        shapes.push(Some(EmbeddingShape {
            encoder: encoder.clone(),
            width: width as usize,
            tokens: tokens.max(1) as usize,
        }));
    }
    Ok(shapes)
}

/// Embeddings of the `requests` rows of one embeddings table, request order.
fn embeddings(
    table: &TableName,
    rows: &[Option<RecordBatch>],
    requests: &[(EpisodeId, FrameIndex)],
    width: usize,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(requests.len() * width);
    for (row, (episode, frame)) in rows.iter().zip(requests) {
        let row = row.as_ref().ok_or_else(|| TransformError::MissingRow {
            table: table.to_string(),
            episode: episode.to_string(),
            frame: frame.0,
        })?;
        let list = cell(row, "embedding", |c| c.as_list_opt::<i32>())?;
        let values = list.value(0);
        let values = values
            .as_primitive_opt::<Float32Type>()
            .ok_or_else(|| wrong_type("embedding"))?;
        if values.len() != width {
            return Err(invalid(
                "embedding",
                format!("{width} values in {table} for {episode} frame {}", frame.0),
                values.len().to_string(),
            ));
        }
        out.extend_from_slice(values.values());
    }
    Ok(out)
}

/// Force fields of the `requests` rows of `frames`, sensors concatenated, request order.
fn force_fields(
    sensors: usize,
    rows: &[Option<RecordBatch>],
    requests: &[(EpisodeId, FrameIndex)],
) -> Result<Vec<f32>> {
    let per_frame = sensors * FORCE_FIELD_LEN;
    let mut out = Vec::with_capacity(requests.len() * per_frame);
    for (row, (episode, frame)) in rows.iter().zip(requests) {
        let row = row.as_ref().ok_or_else(|| TransformError::MissingRow {
            table: "frames".into(),
            episode: episode.to_string(),
            frame: frame.0,
        })?;
        let fields = cell(row, "force_fields", |c| c.as_list_opt::<i32>())?.value(0);
        let values = fields
            .as_fixed_size_list_opt()
            .and_then(|fixed| fixed.values().as_primitive_opt::<Float32Type>())
            .ok_or_else(|| wrong_type("force_fields"))?;
        if values.len() != per_frame {
            return Err(TransformError::EpisodeMismatch {
                episode: episode.to_string(),
                field: "force_fields",
                expected: format!("{sensors} sensors at frame {}", frame.0),
                got: format!("{}", values.len() / FORCE_FIELD_LEN),
            });
        }
        out.extend_from_slice(values.values());
    }
    Ok(out)
}

/// RGB bytes of a `width` x `height` image resized to `side` x `side` by a bilinear
/// convolution whose support widens with the reduction (Pillow's `BILINEAR`, `image`'s
/// Triangle filter), as the sampler serves images; `None` where `pixels` is not
/// `width * height * 3` bytes or `side` is 0. SIMD (fast_image_resize): `image`'s scalar resize was over a
/// third of a demo training step.
pub fn resize_rgb(pixels: &[u8], width: u32, height: u32, side: u32) -> Option<Vec<u8>> {
    use fast_image_resize::images::{TypedImage, TypedImageRef};
    use fast_image_resize::pixels::U8x3;
    use fast_image_resize::{FilterType, ResizeAlg, ResizeOptions, Resizer};
    thread_local! {
        // The resizer keeps its scratch buffers between calls.
        static RESIZER: std::cell::RefCell<Resizer> = std::cell::RefCell::new(Resizer::new());
    }
    if side == 0 {
        return None;
    }
    if (width, height) == (side, side) {
        return (pixels.len() == width as usize * height as usize * 3).then(|| pixels.to_vec());
    }
    let source = TypedImageRef::<U8x3>::from_buffer(width, height, pixels).ok()?;
    let mut out = vec![0u8; side as usize * side as usize * 3];
    let mut target = TypedImage::<U8x3>::from_buffer(side, side, &mut out).ok()?;
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    RESIZER
        .with_borrow_mut(|resizer| resizer.resize_typed(&source, &mut target, &options))
        .ok()?;
    Some(out)
}

/// A batch's columns, each field beside its array so that the schema and the arrays cannot
/// disagree on order, type or shape.
#[derive(Default)]
struct Columns(Vec<(Field, ArrayRef)>);

impl Columns {
    fn plain(&mut self, name: &str, array: ArrayRef, nullable: bool) {
        self.0
            .push((Field::new(name, array.data_type().clone(), nullable), array));
    }

    /// A fixed-size list column of row-major `shape` per row (field metadata `shape`).
    fn fixed(&mut self, name: &str, shape: &[usize], values: ArrayRef, nulls: Option<NullBuffer>) -> Result<()> {
        let len: usize = shape.iter().product();
        let size = i32::try_from(len).map_err(|_| invalid("list size", "< 2^31", len.to_string()))?;
        let item = Arc::new(Field::new("item", values.data_type().clone(), false));
        let nullable = nulls.is_some();
        let array =
            FixedSizeListArray::try_new(Arc::clone(&item), size, values, nulls).map_err(|e| TransformError::Arrow {
                context: format!("pair column {name}"),
                source: Box::new(e),
            })?;
        let field = Field::new(name, DataType::FixedSizeList(item, size), nullable).with_metadata(HashMap::from([(
            "shape".to_string(),
            serde_json::to_string(shape).unwrap_or_default(),
        )]));
        self.0.push((field, Arc::new(array)));
        Ok(())
    }
}

/// Each stream's observation column: its images, or its embeddings where the spec asks.
fn stream_columns(
    c: &mut Columns,
    layout: &PairLayout,
    [n_obs, side]: [usize; 2],
    images: Vec<Vec<u8>>,
    embeddings: Vec<Vec<f32>>,
) -> Result<()> {
    let (mut images, mut embeddings) = (images.into_iter(), embeddings.into_iter());
    for (stream, shape) in layout.streams.iter().zip(&layout.embeddings) {
        match shape {
            // A pooled embedding is a vector per step, patch tokens a matrix per step.
            Some(shape) => c.fixed(
                &format!("observation.embeddings.{stream}"),
                &if shape.tokens > 1 {
                    vec![n_obs, shape.tokens, shape.width]
                } else {
                    vec![n_obs, shape.width]
                },
                Arc::new(Float32Array::from(embeddings.next().unwrap_or_default())),
                None,
            )?,
            None => c.fixed(
                &format!("observation.images.{stream}"),
                &[n_obs, side, side, 3],
                Arc::new(UInt8Array::from(images.next().unwrap_or_default())),
                None,
            )?,
        }
    }
    Ok(())
}

/// Every column of a pair batch in wire order (docs/FORMAT.md, "Pair batches").
fn pair_columns(spec: &PairSpec, layout: &PairLayout, p: BatchParts) -> Result<Vec<(Field, ArrayRef)>> {
    let n_obs = spec.chunk.n_obs_steps;
    let horizon = spec.chunk.horizon;
    let chunk = [horizon, layout.action_dim];
    let side = spec.image_side.unwrap_or(touchline_store::TRAIN_IMAGE_SIDE) as usize;
    let n_joints = layout.joint_names.len();
    let mut c = Columns::default();
    c.plain("sample_index", Arc::new(UInt64Array::from(p.sample_index)), false);
    c.plain("group_index", Arc::new(UInt32Array::from(p.group_index)), false);
    c.plain("episode_id", Arc::new(StringArray::from(p.episode_ids)), false);
    c.plain("frame_index", Arc::new(UInt32Array::from(p.frame_index)), false);
    c.plain("timestamp_s", Arc::new(Float64Array::from(p.timestamps)), false);
    c.fixed(
        "observation.frame_index",
        &[n_obs],
        Arc::new(UInt32Array::from(p.obs_index)),
        None,
    )?;
    c.fixed(
        "observation.is_pad",
        &[n_obs],
        Arc::new(BooleanArray::from(p.obs_pad)),
        None,
    )?;
    c.fixed(
        "observation.state",
        &[n_obs, layout.state_dim],
        Arc::new(Float32Array::from(p.state)),
        None,
    )?;
    stream_columns(&mut c, layout, [n_obs, side], p.images, p.embeddings)?;
    if n_joints > 0 {
        c.fixed(
            "observation.joints",
            &[n_obs, n_joints],
            Arc::new(Float32Array::from(p.obs_joints)),
            None,
        )?;
    }
    if layout.force_sensors > 0 {
        let shape = [
            n_obs,
            layout.force_sensors,
            touchline_store::FORCE_FIELD_ROWS,
            touchline_store::FORCE_FIELD_COLS,
            3,
        ];
        c.fixed(
            "observation.force_fields",
            &shape,
            Arc::new(Float32Array::from(p.force_fields)),
            None,
        )?;
    }
    c.fixed("action", &chunk, Arc::new(Float32Array::from(p.action)), None)?;
    c.fixed(
        "action_is_pad",
        &[horizon],
        Arc::new(BooleanArray::from(p.action_pad)),
        None,
    )?;
    if n_joints > 0 {
        c.fixed(
            "action.joints",
            &[horizon, n_joints],
            Arc::new(Float32Array::from(p.action_joints)),
            None,
        )?;
    }
    c.fixed("noised_action", &chunk, Arc::new(Float32Array::from(p.noised)), None)?;
    let noise_nulls = NullBuffer::new(BooleanBuffer::from(p.noise_valid));
    c.fixed(
        "noise",
        &chunk,
        Arc::new(Float32Array::from(p.noise)),
        Some(noise_nulls),
    )?;
    c.plain("noise_step", Arc::new(Int32Array::from(p.noise_step)), true);
    c.plain("flow_t", Arc::new(Float32Array::from(p.flow_t)), true);
    c.plain("negative_dt", Arc::new(Int32Array::from(p.negative_dt)), false);
    c.fixed(
        "negative_action",
        &chunk,
        Arc::new(Float32Array::from(p.negative)),
        None,
    )?;
    c.fixed(
        "noised_negative_action",
        &chunk,
        Arc::new(Float32Array::from(p.noised_negative)),
        None,
    )?;
    Ok(c.0)
}

/// The schema of pair batches: the fields of an empty batch's columns. Field metadata
/// `shape` gives each fixed-size list's row-major shape; schema metadata `touchline.pairs`
/// the spec, layout and store version as JSON, `touchline.normalizer` the fitted normaliser.
fn pair_schema(spec: &PairSpec, layout: &PairLayout, normalizer: &FittedNormalizer, version: u64) -> Result<SchemaRef> {
    let fields: Vec<Field> = pair_columns(spec, layout, BatchParts::default())?
        .into_iter()
        .map(|(field, _)| field)
        .collect();
    let description = serde_json::json!({
        "spec": spec,
        "layout": layout,
        "store_version": version,
    });
    let normalizer =
        serde_json::to_string(normalizer).map_err(|e| invalid("normalizer", "serialisable", e.to_string()))?;
    let metadata = HashMap::from([
        ("touchline.pairs".to_string(), description.to_string()),
        ("touchline.normalizer".to_string(), normalizer),
    ]);
    Ok(Arc::new(Schema::new(fields).with_metadata(metadata)))
}

/// Each frame's joint vector with every arm's gripper after that arm's joints: the recorder's
/// order (the fork's `bi_arx5._motors_ft`: `left_joint_1..6, left_gripper, right_joint_1..6,
/// right_gripper`). The store keeps the gripper in the arm state, as recorded.
fn with_grippers(joints: Vec<Vec<f32>>, tracks: &[Vec<ArmState>], episode: &EpisodeId) -> Result<Vec<Vec<f32>>> {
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
fn with_gripper_names(names: &[String], arms: usize, episode: &EpisodeId) -> Result<Vec<String>> {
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
async fn read_episode(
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
fn check_shared_layout(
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
async fn resolve_normalizer(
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
    let (spec, episodes, fitted) = tokio::task::spawn_blocking(move || {
        let fitted = fit_normalizer(&spec, &episodes, &modes);
        (spec, episodes, fitted)
    })
    .await?;
    Ok((spec, episodes, fitted?))
}

/// Fits `modes` (one per action dimension) on every frame's chunk of `episodes` (padded
/// steps left out), the same chunks `touchline stats` counts, so the batch is normalised as
/// the policy's data.
fn fit_normalizer(spec: &PairSpec, episodes: &[EpisodeTrack], modes: &[Normalizer]) -> Result<FittedNormalizer> {
    let first = episodes
        .first()
        .ok_or_else(|| invalid("normalizer", "at least one episode to fit on", "none"))?;
    let dim = action_chunk(spec, first, 0)?.dim;
    let names: Vec<String> = (0..dim).map(|d| format!("action.{d}")).collect();
    // CPU work on the caller's thread pool of scoped threads (the sampler is built once).
    let per_episode = crate::parallel::par_map(episodes, |episode| -> Result<FeatureStats> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::BTreeMap;

    fn spec(batch_size: usize, group_size: usize, min_dt: usize, max_dt: usize) -> PairSpec {
        PairSpec {
            seed: 11,
            batch_size,
            group_size,
            min_dt,
            max_dt,
            ..PairSpec::default()
        }
    }

    fn lengths_to_anchors(lengths: &[usize]) -> Vec<Vec<u32>> {
        lengths.iter().map(|&l| (0..l as u32).collect()).collect()
    }

    #[test]
    fn groups_hold_one_episode_spaced_by_a_constant_gap() {
        let anchors = lengths_to_anchors(&[200, 150, 7]);
        let plan = plan_epoch(&anchors, &spec(16, 4, 5, 9), 3).unwrap();
        let mut groups: BTreeMap<u32, Vec<PlannedSample>> = BTreeMap::new();
        for s in &plan.samples {
            groups.entry(s.group).or_default().push(*s);
        }
        let mut full_seen_after_tail = false;
        let mut tail_started = false;
        for members in groups.values() {
            assert!(
                members.iter().all(|m| m.episode == members[0].episode),
                "one episode per group"
            );
            if members.len() < 4 {
                tail_started = true;
            } else if tail_started {
                full_seen_after_tail = true;
            }
            // A group is one residue class: all frames the same gap g in 5..=9 apart
            // (a rotated class wraps around once, by a multiple of g).
            let mut frames: Vec<i64> = members.iter().map(|m| i64::from(m.frame)).collect();
            frames.sort_unstable();
            let diffs: Vec<i64> = frames.windows(2).map(|w| w[1] - w[0]).collect();
            if let Some(&g) = diffs.iter().min() {
                assert!((5..=9).contains(&g), "{diffs:?}");
                assert!(diffs.iter().all(|d| d % g == 0), "{diffs:?}");
            }
        }
        assert!(!full_seen_after_tail, "tail groups come after every full group");
        // A 7-frame episode with groups of 4 cannot hold a group spaced 5 apart: its groups
        // are shortened (and it is reported), never spaced closer than min_dt.
        let short: Vec<u32> = plan
            .samples
            .iter()
            .filter(|s| s.episode == 2)
            .map(|s| s.frame)
            .collect();
        assert_eq!(short.len(), 7);
        assert_eq!(plan.shortened, vec![2]);
    }

    proptest! {
        #[test]
        fn no_two_time_steps_of_a_group_are_closer_than_min_dt(
            lengths in proptest::collection::vec(1usize..80, 1..6),
            group in 2usize..9,
            min_dt in 1usize..12,
            extra in 0usize..6,
        ) {
            // The old planner clamped the spacing to len / group_size (down to 1 frame) and
            // let groups run across residue classes.
            let plan = plan_epoch(&lengths_to_anchors(&lengths), &spec(8, group, min_dt, min_dt + extra), 0).unwrap();
            let mut groups: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
            for s in &plan.samples {
                groups.entry(s.group).or_default().push(s.frame);
            }
            for frames in groups.values() {
                for (i, a) in frames.iter().enumerate() {
                    for b in &frames[i + 1..] {
                        prop_assert!(a.abs_diff(*b) as usize >= min_dt, "{frames:?} min_dt {min_dt}");
                    }
                }
            }
        }
    }

    #[test]
    fn failed_attempts_are_left_out_unless_asked_for() {
        let mut episode = EpisodeRecord {
            id: EpisodeId::new("e").unwrap(),
            system: CollectionSystem::SlamUmi,
            task: "cup".into(),
            operator: None,
            source_sha256: String::new(),
            source_name: String::new(),
            fps: 30.0,
            frame_count: 10,
            duration_s: 0.3,
            arms: 1,
            valid: true,
            invalid_reason: None,
            success: Some(false),
            joint_names: Vec::new(),
            force_sensors: Vec::new(),
            media_streams: Vec::new(),
            quality: None,
            joint_quality: None,
        };
        let filter = EpisodeFilter::default();
        assert!(
            !filter.admits(&episode),
            "a failed attempt is not an expert demonstration"
        );
        assert!(
            EpisodeFilter {
                include_failed: true,
                ..EpisodeFilter::default()
            }
            .admits(&episode)
        );
        episode.success = None; // the source does not say: kept
        assert!(filter.admits(&episode));
        episode.success = Some(true);
        assert!(filter.admits(&episode));
        // A split: named episodes only, or all but the named ones.
        let named = |ids: Vec<EpisodeId>, exclude_ids: Vec<EpisodeId>| EpisodeFilter {
            ids,
            exclude_ids,
            ..EpisodeFilter::default()
        };
        let other = EpisodeId::new("someone-else").unwrap();
        assert!(named(vec![episode.id.clone()], Vec::new()).admits(&episode));
        assert!(!named(vec![other.clone()], Vec::new()).admits(&episode));
        assert!(!named(Vec::new(), vec![episode.id.clone()]).admits(&episode));
        assert!(named(Vec::new(), vec![other]).admits(&episode));
        // A hold-out splits the admitted episodes in two disjoint parts that cover them all.
        for count in 0..25 {
            for fraction in [0.1, 0.25, 0.5, 0.9] {
                let side = |part| {
                    let holdout = Holdout { fraction, part };
                    (0..count).filter(|i| holdout.keeps(*i, count)).collect::<Vec<_>>()
                };
                let (train, validation) = (side(SplitPart::Train), side(SplitPart::Validation));
                assert_eq!(train.len() + validation.len(), count);
                assert!(train.iter().all(|i| !validation.contains(i)));
                if count >= 2 {
                    assert!(!validation.is_empty() && !train.is_empty(), "{count} {fraction}");
                } else {
                    assert!(validation.is_empty());
                }
            }
        }
        let every_tenth = Holdout {
            fraction: 0.1,
            part: SplitPart::Validation,
        };
        assert_eq!(
            (0..30).filter(|i| every_tenth.keeps(*i, 30)).collect::<Vec<_>>(),
            [0, 10, 20]
        );
    }

    #[test]
    fn bad_specs_and_shards_are_errors() {
        assert!(plan_epoch(&[], &spec(0, 1, 1, 1), 0).is_err());
        assert!(plan_epoch(&[], &spec(4, 1, 3, 2), 0).is_err());
        assert!(matches!(
            shard_batches(10, 4, 2, 2, false),
            Err(TransformError::InvalidInput { field: "shard", .. })
        ));
        let mut noisy = spec(4, 1, 1, 1);
        noisy.noise.max_fraction = 1.5;
        assert!(noisy.check().is_err());
        let mut huge = spec(4, 1, 1, 1);
        huge.chunk.horizon = 1 << 40;
        let err = huge.check().unwrap_err();
        assert!(err.to_string().contains("horizon <= 1024"), "{err}");
        let mut wide = spec(4, 1, 1, 1);
        wide.image_side = Some(100_000);
        assert!(wide.check().is_err());
    }

    #[test]
    fn the_noised_fraction_ramps_like_dynaguide_by_default() {
        // train_dynaguide.py: chance_of_mask = min(0.5, i / num_epochs).
        let noise = NoiseSpec {
            epochs: 10,
            ..NoiseSpec::default()
        };
        assert_eq!(noise.fraction(0), 0.0);
        assert!((noise.fraction(3) - 0.3).abs() < 1e-12);
        assert_eq!(noise.fraction(5), 0.5);
        assert_eq!(noise.fraction(99), 0.5);
        // The default ramps too (the old default noised half of epoch 0).
        assert_eq!(NoiseSpec::default().fraction(0), 0.0);
        assert!((NoiseSpec::default().fraction(10) - 0.1).abs() < 1e-12);
        let flat = NoiseSpec {
            epochs: 0,
            ..NoiseSpec::default()
        };
        assert_eq!(flat.fraction(0), 0.5);
    }

    proptest! {
        #[test]
        fn every_anchor_is_planned_exactly_once_and_plans_are_pure(
            lengths in proptest::collection::vec(0usize..120, 1..8),
            group in 1usize..9,
            min_dt in 1usize..6,
            extra in 0usize..10,
            epoch in 0u32..5,
        ) {
            let anchors = lengths_to_anchors(&lengths);
            let s = spec(8, group, min_dt, min_dt + extra);
            let plan = plan_epoch(&anchors, &s, epoch).unwrap();
            prop_assert_eq!(&plan, &plan_epoch(&anchors, &s, epoch).unwrap());
            let mut seen: Vec<(u32, u32)> = plan.samples.iter().map(|p| (p.episode, p.frame)).collect();
            seen.sort_unstable();
            let expected: Vec<(u32, u32)> = lengths
                .iter()
                .enumerate()
                .flat_map(|(e, &l)| (0..l as u32).map(move |f| (e as u32, f)))
                .collect();
            prop_assert_eq!(seen, expected);
        }

        #[test]
        fn shards_partition_an_epoch(samples in 0usize..500, batch in 1usize..40, world in 1usize..6) {
            let mut covered = Vec::new();
            for rank in 0..world {
                for range in shard_batches(samples, batch, rank, world, false).unwrap() {
                    prop_assert!(range.len() <= batch && !range.is_empty());
                    covered.extend(range);
                }
            }
            covered.sort_unstable();
            prop_assert_eq!(covered, (0..samples).collect::<Vec<_>>());

            let counts: Vec<usize> = (0..world)
                .map(|rank| shard_batches(samples, batch, rank, world, true).unwrap().len())
                .collect();
            prop_assert!(counts.iter().all(|&c| c == counts[0]), "{:?}", counts);
            prop_assert_eq!(counts[0], samples / batch / world);
            for rank in 0..world {
                for range in shard_batches(samples, batch, rank, world, true).unwrap() {
                    prop_assert_eq!(range.len(), batch);
                }
            }
        }
    }

    #[test]
    fn resize_is_the_triangle_filter_within_a_grey_level() {
        // A 96 x 72 gradient with texture, down to 32 and up to 128.
        let (w, h) = (96u32, 72u32);
        let pixels: Vec<u8> = (0..w * h * 3)
            .map(|i| ((i / 3 % w) * 2 + (i / 3 / w) * 3 + (i % 3) * 40 + (i * 7919 % 13)) as u8)
            .collect();
        for side in [32u32, 128] {
            let ours = resize_rgb(&pixels, w, h, side).unwrap();
            let image = image::RgbImage::from_raw(w, h, pixels.clone()).unwrap();
            let theirs = image::imageops::resize(&image, side, side, image::imageops::FilterType::Triangle).into_raw();
            assert_eq!(ours.len(), theirs.len());
            let worst = ours.iter().zip(&theirs).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
            assert!(worst <= 1, "side {side}: differs by {worst} grey levels");
        }
        assert_eq!(resize_rgb(&pixels, w, h, 0), None);
        assert_eq!(resize_rgb(&pixels[1..], w, h, 32), None);
        assert_eq!(
            resize_rgb(&pixels[..(32 * 32 * 3)], 32, 32, 32).unwrap(),
            pixels[..(32 * 32 * 3)]
        );
    }
}
