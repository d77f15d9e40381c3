//! The pair spec: which episodes, which chunk and observation, which noise and normaliser, and the bounds one request may ask (checked by [`PairSpec::check`]).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use touchline_store::{CollectionSystem, EpisodeId, EpisodeQuery, EpisodeRecord, StreamName};

use crate::actions::ChunkSpec;
use crate::error::{Result, TransformError};
use crate::normalize::{DimGroup, NormalizerSpec};

/// How actions are noised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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

// By hand: a derived schema of an internally tagged enum lets each variant's object hold
// fields it does not know, which `deny_unknown_fields` refuses.
#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for FlowTime {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{AdditionalProperties, ObjectBuilder, OneOfBuilder, Type};
        let kind = |name: &str| {
            ObjectBuilder::new()
                .schema_type(Type::String)
                .enum_values(Some([name.to_owned()]))
        };
        let shape = |doc: &str| {
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .exclusive_minimum(Some(0.0))
                .description(Some(doc.to_owned()))
        };
        let closed = || Some(AdditionalProperties::FreeForm(false));
        let beta = ObjectBuilder::new()
            .schema_type(Type::Object)
            .property("kind", kind("beta"))
            .property("alpha", shape("First shape parameter (pi0: 1.5)"))
            .property("beta", shape("Second shape parameter (pi0: 1.0)"))
            .required("kind")
            .required("alpha")
            .required("beta")
            .additional_properties(closed())
            .description(Some("pi0's training distribution: t = 0.999 Beta(alpha, beta) + 0.001"));
        let geometric = ObjectBuilder::new()
            .schema_type(Type::Object)
            .property("kind", kind("geometric"))
            .required("kind")
            .additional_properties(closed())
            .description(Some("DynaGuide's geometric steps on the grid of noise.steps"));
        OneOfBuilder::new()
            .item(beta)
            .item(geometric)
            .description(Some("How a flow-matching sample's t is drawn"))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for FlowTime {}

impl Default for FlowTime {
    fn default() -> Self {
        FlowTime::Beta { alpha: 1.5, beta: 1.0 }
    }
}

/// Noise augmentation of the action (the paper's "noise pretraining"), applied in the
/// normalised action space of [`PairSpec::normalizer`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct NoiseSpec {
    /// How actions are noised.
    pub mode: NoiseMode,
    /// Training steps T of the schedule (Diffusion Policy: 100).
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 100000.0))]
    pub steps: usize,
    /// `k ~ Geometric(p)`, failures before success, clipped to `[0, steps - 1]` (DynaGuide: 0.05).
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 1.0))]
    pub p: f64,
    /// The noised fraction's ceiling (DynaGuide: 0.5).
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0, maximum = 1.0))]
    pub max_fraction: f64,
    /// DynaGuide's ramp (`train_dynaguide.py`: `chance_of_mask = min(0.5, i / num_epochs)`):
    /// epoch `e` noises `min(max_fraction, e / epochs)` of the samples, `epochs` being the
    /// training run's length (`touchline train cpm` sets it to the run's `epochs`); 0 noises
    /// `max_fraction` from the first epoch.
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(maximum = 4294967295.0))]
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
    pub(crate) fn uses_joints(self) -> bool {
        matches!(self, ActionSpace::Joints | ActionSpace::JointsRelative)
    }
}

/// What each value of an action step is, for per-group normalisation: per arm position,
/// rotation and gripper (end-effector spaces) or joints and gripper (joint spaces).
pub(crate) fn dim_groups(
    action_space: ActionSpace,
    chunk: &ChunkSpec,
    arms: usize,
    joint_values: usize,
) -> Vec<DimGroup> {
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
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
    /// Only the episodes this selection picks (docs/QUERY.md, the CLI's `--where`), e.g.
    /// `lost_fraction < 0.02 and tags contains 'week-50'`; evaluated on the curated episodes
    /// of the version sampled. The ids it resolved to are in the batches' metadata.
    /// Kept as text and parsed by [`PairSpec::check`], so that an expression that does not
    /// parse is a refused spec (naming the position) rather than a malformed document.
    #[serde(rename = "where", skip_serializing_if = "Option::is_none")]
    pub selection: Option<String>,
    /// Only episodes carrying every one of these tags (curation's `episodes tag`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tags: Vec<String>,
    /// A deterministic train/validation split of the episodes the rest of the filter admits:
    /// the same rule on every machine, so a trainer and a server agree on it by the spec alone.
    pub holdout: Option<Holdout>,
}

/// Which side of a [`Holdout`] a sampler draws from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum SplitPart {
    /// Every episode not held out.
    Train,
    /// The held-out episodes.
    Validation,
}

/// Of the admitted episodes sorted by id, every `round(1 / fraction)`-th from the first (at
/// least every second) is held out; with fewer than two there is nothing to hold out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Holdout {
    /// Fraction held out, in (0, 1).
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0))]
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
    /// The `where` selection, parsed.
    pub fn query(&self) -> Result<Option<EpisodeQuery>> {
        self.selection
            .as_deref()
            .map(|text| {
                EpisodeQuery::parse(text).map_err(|e| {
                    invalid(
                        "episodes.where",
                        "a selection (docs/QUERY.md)",
                        touchline_store::error_line(&e),
                    )
                })
            })
            .transpose()
    }

    /// Whether the filter admits `episode`, `query` being [`Self::query`]'s.
    pub(crate) fn admits(&self, episode: &EpisodeRecord, query: Option<&EpisodeQuery>) -> bool {
        (self.include_invalid || episode.valid)
            && (self.include_failed || episode.success != Some(false))
            && (self.systems.is_empty() || self.systems.contains(&episode.system))
            && (self.tasks.is_empty() || self.tasks.contains(&episode.task))
            && (self.ids.is_empty() || self.ids.contains(&episode.id))
            && !self.exclude_ids.contains(&episode.id)
            && self.tags.iter().all(|t| episode.tags.contains(t))
            && query.is_none_or(|q| q.matches(episode))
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

// By hand: a map's keys are stream names too (`propertyNames`), which a derived schema of
// the map leaves out.
#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for EmbeddingChoice {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Schema, Type};
        let name = <StreamName as utoipa::PartialSchema>::schema();
        let mut per_stream = ObjectBuilder::new()
            .schema_type(Type::Object)
            .additional_properties(Some(name.clone()))
            .description(Some(
                "Stream name to encoder name; the streams left out are served as pixels",
            ))
            .build();
        if let utoipa::openapi::RefOr::T(key) = &name {
            per_stream.property_names = Some(Box::new(key.clone()));
        }
        OneOfBuilder::new()
            .item(name)
            .item(Schema::Object(per_stream))
            .description(Some(
                "One encoder name for every stream, or a map from stream name to encoder name",
            ))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for EmbeddingChoice {}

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

/// The frozen-encoder embeddings one stream is served as.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct EmbeddingShape {
    /// The encoder name (`embeddings.<stream>.<encoder>`).
    pub encoder: StreamName,
    /// Values per token.
    pub width: usize,
    /// Tokens per image: 1 (the pooled embedding) or 1 + grid x grid (with patch tokens).
    pub tokens: usize,
    /// The encoder's entry in the `embeddings` attachment (kind, weights' sha256, sides),
    /// given to the batch column as field metadata `encoder`: what a model trained on these
    /// embeddings needs to embed a sensor's images the same way.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub identity: Option<serde_json::Value>,
}

/// Everything that defines the samples of an epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct PairSpec {
    /// Seed of every random draw (at most 2^53 - 1, what every JSON client reads exactly).
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(maximum = 9007199254740991.0))]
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
    #[serde(deserialize_with = "crate::json::serde_optional_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 1024))]
    pub image_side: Option<u32>,
    /// Serve frozen-encoder embeddings (`embeddings.<stream>.<name>`, written by `touchline
    /// embed`) instead of pixels, as `observation.embeddings.<stream>`: one encoder name for
    /// every stream, or a map from stream to encoder name (the streams it leaves out are
    /// served as pixels, e.g. DINOv2 for the wrist camera and pixels for a co-trained ResNet18
    /// on touch).
    pub embeddings: Option<EmbeddingChoice>,
    /// Samples per batch.
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 65536))]
    pub batch_size: usize,
    /// Time steps of one episode per group (1: no grouping, in-batch negatives only).
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 65536))]
    pub group_size: usize,
    /// Range of `|dt|` in frames for temporal negatives.
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 1000000))]
    pub min_dt: usize,
    /// Upper end of that range.
    #[serde(deserialize_with = "crate::json::serde_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 1000000))]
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
        self.episodes.query()?;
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
        // The OpenAPI document states each of these as the field's maximum: keep them equal.
        let limits = [
            ("horizon", self.chunk.horizon, MAX_HORIZON),
            ("n_obs_steps", self.chunk.n_obs_steps, MAX_OBS_STEPS),
            ("action_stride", self.chunk.action_stride, MAX_STRIDE),
            ("obs_stride", self.chunk.obs_stride, MAX_STRIDE),
            ("batch_size", self.batch_size, MAX_BATCH),
            ("group_size", self.group_size, MAX_BATCH),
            ("min_dt", self.min_dt, MAX_DT),
            ("max_dt", self.max_dt, MAX_DT),
            ("noise.steps", self.noise.steps, MAX_NOISE_STEPS),
            ("seed", usize::try_from(self.seed).unwrap_or(usize::MAX), MAX_SEED),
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

pub(crate) const MAX_IMAGE_SIDE: u32 = 1024;
pub(crate) const MAX_HORIZON: usize = 1024;
pub(crate) const MAX_OBS_STEPS: usize = 64;
pub(crate) const MAX_BATCH: usize = 65_536;
pub(crate) const MAX_NOISE_STEPS: usize = 100_000;
/// Frames between chunk steps or observation steps (a 1 kHz recording's 10 s).
pub(crate) const MAX_STRIDE: usize = 10_000;
/// Frames of a temporal negative's offset.
pub(crate) const MAX_DT: usize = 1_000_000;
/// 2^53 - 1: every JSON client reads a seed up to this exactly.
pub(crate) const MAX_SEED: usize = (1 << 53) - 1;

pub(crate) fn invalid(field: &'static str, expected: impl Into<String>, got: impl Into<String>) -> TransformError {
    TransformError::InvalidInput {
        field,
        expected: expected.into(),
        got: got.into(),
    }
}
