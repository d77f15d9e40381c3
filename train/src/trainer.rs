//! Training the CPM from a stream of pair batches: AdamW with linear warm-up and cosine
//! decay, checkpoints that resume exactly (model, optimiser, schedule and stream cursor),
//! validation on held-out episodes per epoch, metrics as JSON lines.

use std::path::{Path, PathBuf};
use std::time::Instant;

use arrow::array::{AsArray, RecordBatch};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::store::ModuleRecord;
use serde::{Deserialize, Serialize};
use touchline_store::Lineage;
use touchline_transforms::{FittedNormalizer, NormalizerSpec, PairSpec};

use crate::batch::{ActionColumn, TrainBatch, embedding_columns, image_columns};
use crate::cpm::{Cpm, CpmConfig, FORCE_FIELD_VALUES, StreamConfig, StreamInput, info_nce, retrieval_accuracy};
use crate::error::{Result, TrainError, invalid};
use crate::nn::values_of;

/// Everything a training run is defined by (`touchline train cpm --config cpm.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The model's widths; its input shape is taken from the batches.
    pub cpm: CpmConfig,
    /// The pair batches (the `touchline pairs --spec` / `POST /v1/batches` spec).
    pub spec: PairSpec,
    /// Peak learning rate (the paper: 1e-5).
    pub lr: f64,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// Fraction of all steps spent warming up linearly from 0 (the paper: 0.05).
    pub warmup_ratio: f64,
    /// Epochs (the paper: 200).
    pub epochs: u32,
    /// At most this many batches per epoch (all: none).
    pub steps_per_epoch: Option<usize>,
    /// Fraction of the episodes held out for validation (at least one when above 0).
    pub validation_fraction: f64,
    /// Validation batches per epoch (all: none).
    pub validation_batches: Option<usize>,
    /// Write a checkpoint every this many steps (and at the end); 0: only at the end.
    pub checkpoint_every: u64,
    /// Seed of the model's initialisation.
    pub seed: u64,
    /// Clip each parameter's gradient to this L2 norm, on its own (burn's
    /// `GradientClipping::Norm`; not one global norm over all of them; none: no clipping).
    pub grad_clip_norm: Option<f32>,
    /// Train in the base policy's normalised action space: its statistics file, read once
    /// into the spec's fitted normaliser before the run (none: fitted on the training split).
    pub policy_normalizer: Option<PolicyNormalizer>,
}

/// Where a base policy's action normaliser comes from (`[policy_normalizer]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyNormalizer {
    /// `lerobot` (a dataset's `meta/stats.json`) or `openpi` (`norm_stats.json`).
    pub format: PolicyStatsFormat,
    /// The file.
    pub path: PathBuf,
    /// The feature (LeRobot: `action`; openpi: `actions`).
    pub feature: Option<String>,
    /// LeRobot: the policy's `normalization_mapping["ACTION"]` (Diffusion Policy: MIN_MAX,
    /// pi0: MEAN_STD, pi0.5: QUANTILES); openpi: `QUANTILES` (every model but pi0) or
    /// `MEAN_STD` (pi0).
    pub mode: touchline_transforms::LerobotMode,
    /// Metres of the store's gripper per unit of the policy's (the fork records TacUMI's
    /// gripper in [0, 1] of the full opening: that opening, e.g. 0.08); none: the same unit.
    pub gripper_unit_m: Option<f64>,
}

/// The statistics file formats [`PolicyNormalizer`] reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyStatsFormat {
    /// LeRobot's `meta/stats.json`.
    Lerobot,
    /// openpi's `norm_stats.json`.
    Openpi,
}

impl PolicyNormalizer {
    /// Reads the file into fitted parameters. Every `per_arm`-th dimension (the last of each
    /// arm's values) is a gripper, rescaled by `gripper_unit_m` (none: no gripper rescaling).
    pub fn load(&self, per_arm: Option<usize>) -> Result<FittedNormalizer> {
        use touchline_transforms::LerobotMode;
        let text = std::fs::read_to_string(&self.path).map_err(|e| TrainError::Io {
            path: self.path.clone(),
            source: e,
        })?;
        let path = self.path.display().to_string();
        let mut fitted = match self.format {
            PolicyStatsFormat::Lerobot => FittedNormalizer::from_lerobot_stats(
                &text,
                &path,
                self.feature.as_deref().unwrap_or("action"),
                self.mode,
            )?,
            PolicyStatsFormat::Openpi => {
                let quantiles = match self.mode {
                    LerobotMode::Quantiles => true,
                    LerobotMode::MeanStd => false,
                    other => {
                        return Err(invalid(
                            "policy_normalizer.mode",
                            "QUANTILES or MEAN_STD (what openpi's Normalize applies)",
                            format!("{other:?}"),
                        ));
                    }
                };
                FittedNormalizer::from_openpi_norm_stats(
                    &text,
                    &path,
                    self.feature.as_deref().unwrap_or("actions"),
                    quantiles,
                )?
            }
        };
        if let Some(unit) = self.gripper_unit_m {
            let Some(per_arm) = per_arm.filter(|&n| n > 0) else {
                return Err(invalid(
                    "policy_normalizer.gripper_unit_m",
                    "an end-effector action space (joint spaces keep the recorder's gripper unit)",
                    unit,
                ));
            };
            let grippers: Vec<usize> = (0..fitted.dim()).filter(|d| d % per_arm == per_arm - 1).collect();
            fitted.rescale_inputs(&grippers, unit)?;
        }
        Ok(fitted)
    }
}

impl Default for TrainConfig {
    /// The paper's CPM: its table's optimiser (lr 1e-5, warm-up ratio 0.05, batch 64, 200
    /// epochs) and its model, a fusion transformer over frozen DINOv2 embeddings (the pair
    /// spec's `embeddings = "dinov2"`: `touchline embed --encoder dinov2:DIR --name dinov2`
    /// first) with 118 M trainable parameters. The paper gives the count, not the shape: 16
    /// blocks of ViT-B's shape (width 768, 12 heads of 64, MLP 4x; the shape of the DINOv2
    /// family's base model) with the action encoder (256 channels) and a 512-wide `O_t`/`a_t`
    /// give 120 M for one TacUMI arm (docs/TRAINING.md).
    fn default() -> Self {
        TrainConfig {
            cpm: CpmConfig::paper(),
            spec: PairSpec {
                batch_size: 64,
                embeddings: touchline_store::StreamName::new("dinov2").ok().map(Into::into),
                ..PairSpec::default()
            },
            lr: 1e-5,
            weight_decay: 1e-4,
            warmup_ratio: 0.05,
            epochs: 200,
            steps_per_epoch: None,
            validation_fraction: 0.1,
            validation_batches: None,
            checkpoint_every: 1000,
            seed: 0,
            grad_clip_norm: Some(1.0),
            policy_normalizer: None,
        }
        .with_noise_over_the_run()
    }
}

impl TrainConfig {
    /// A few minutes on two CPU cores: small images and widths, a higher learning rate.
    pub fn cpu_small() -> Self {
        let mut config = TrainConfig {
            lr: 1e-3,
            epochs: 4,
            steps_per_epoch: Some(60),
            validation_batches: Some(4),
            checkpoint_every: 0,
            ..TrainConfig::default()
        }
        .with_noise_over_the_run();
        config.spec.batch_size = 32;
        config.spec.group_size = 4;
        config.spec.image_side = Some(32);
        // Pixels through the small CNN: no embeddings to compute first.
        config.spec.embeddings = None;
        config.cpm = CpmConfig {
            d_model: 64,
            heads: 4,
            layers: 2,
            embed_dim: 32,
            cnn_channels: [8, 16, 32],
            action_channels: 32,
            ..CpmConfig::default()
        };
        config
    }

    /// The demo's run (`touchline demo`): the small model on the simulated TacUMI episodes,
    /// long enough that its held-out retrieval and its score-by-offset curve show what it
    /// learnt, in about a quarter of a minute of a release build on 2 cores.
    pub fn demo() -> Self {
        TrainConfig {
            lr: 2e-3,
            epochs: 6,
            steps_per_epoch: Some(50),
            validation_fraction: 0.2,
            ..TrainConfig::cpu_small()
        }
        .with_noise_over_the_run()
    }

    /// Reads `policy_normalizer` (if set) into the spec's fitted normaliser; returns where the
    /// parameters come from. The sampler then checks that they fit the action's dimensions.
    pub fn use_policy_normalizer(&mut self) -> Result<Option<String>> {
        let Some(policy) = &self.policy_normalizer else {
            return Ok(None);
        };
        let per_arm = match self.spec.action_space {
            touchline_transforms::ActionSpace::Joints | touchline_transforms::ActionSpace::JointsRelative => None,
            _ => Some(self.spec.chunk.action_dim(1)),
        };
        let fitted = policy.load(per_arm)?;
        let source = fitted.source.clone().unwrap_or_else(|| "given parameters".into());
        self.spec.normalizer = NormalizerSpec::Fitted(fitted);
        Ok(Some(source))
    }

    fn with_noise_over_the_run(mut self) -> Self {
        self.spec.noise.epochs = self.epochs;
        self
    }

    /// Ties the noised fraction's ramp to the run: DynaGuide's `min(0.5, epoch / num_epochs)`
    /// over this run's `epochs` (`train_dynaguide.py`). Returns a note where the spec said
    /// otherwise (its `noise.epochs` is overridden).
    pub fn tie_noise_to_run(&mut self) -> Option<String> {
        let said = self.spec.noise.epochs;
        self.spec.noise.epochs = self.epochs;
        (said != self.epochs).then(|| {
            format!(
                "spec.noise.epochs = {said} overridden by the run's epochs = {}: the noised fraction ramps as \
                 min(max_fraction, epoch / epochs) over the whole run (DynaGuide)",
                self.epochs
            )
        })
    }

    fn check(&self) -> Result<()> {
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(invalid("lr", "a positive number", self.lr));
        }
        if !(0.0..1.0).contains(&self.warmup_ratio) {
            return Err(invalid("warmup_ratio", "in [0, 1)", self.warmup_ratio));
        }
        if !(0.0..1.0).contains(&self.validation_fraction) {
            return Err(invalid("validation_fraction", "in [0, 1)", self.validation_fraction));
        }
        if self.epochs == 0 {
            return Err(invalid("epochs", "at least 1", 0));
        }
        Ok(())
    }
}

/// Linear warm-up from 0, then cosine decay to 0 (Hugging Face's and diffusers'
/// `get_cosine_schedule_with_warmup`).
pub fn learning_rate(peak: f64, step: u64, warmup: u64, total: u64) -> f64 {
    if step < warmup {
        return peak * step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / total.saturating_sub(warmup).max(1) as f64;
    peak * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

/// Pair batches of one epoch, from a local store or the service.
pub trait BatchSource {
    /// The batches of `epoch` from the `start`-th on.
    fn epoch(&mut self, epoch: u32, start: usize) -> Result<Box<dyn Iterator<Item = Result<RecordBatch>> + '_>>;
    /// Batches in one epoch.
    fn batches_per_epoch(&mut self) -> Result<usize>;
    /// The store version the batches come from.
    fn version(&self) -> Option<u64>;
    /// The store, version, episodes and spec the batches come from, where the source knows
    /// them (recorded in the checkpoints and registered with the store).
    fn lineage(&self) -> Option<Lineage> {
        None
    }
}

/// Where a run stands; saved in every checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct TrainState {
    /// Optimiser steps taken.
    pub step: u64,
    /// The epoch the next batch comes from.
    pub epoch: u32,
    /// The next batch's position in that epoch.
    pub batch: usize,
    /// Steps of the whole run (the schedule's length).
    pub total_steps: u64,
    /// Steps of one epoch.
    pub steps_per_epoch: u64,
}

/// What a checkpoint's `checkpoint.json` holds beside the burn records.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// The run's configuration, with the model shape the batches gave.
    pub config: TrainConfig,
    /// Where the run stood.
    pub state: TrainState,
    /// The store version trained from.
    pub store_version: Option<u64>,
    /// The action normaliser of the batches (`touchline.normalizer`): invert a_n =
    /// scale * a + offset to get actions back. Fitted once, on the training split (or given),
    /// and the one validation, scoring and guidance use (`config.spec.normalizer` holds it too).
    pub normalizer: Option<FittedNormalizer>,
    /// The data the run trained and validated on: the store, its version, the episodes and
    /// the spec's hash (none for checkpoints of earlier builds and runs over HTTP).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lineage: Option<Lineage>,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// `train` (a step) or `validation` (an epoch's end).
    pub kind: String,
    /// Optimiser steps so far.
    pub step: u64,
    /// The epoch.
    pub epoch: u32,
    /// InfoNCE loss (mean over the validation batches).
    pub loss: f64,
    /// Top-1 retrieval accuracy, observation to action.
    pub accuracy_o_to_a: Option<f64>,
    /// Top-1 retrieval accuracy, action to observation.
    pub accuracy_a_to_o: Option<f64>,
    /// Chance level of that accuracy (`1 / batch` averaged over the batches).
    pub chance: Option<f64>,
    /// The learning rate of the step.
    pub lr: Option<f64>,
    /// `1 / tau`.
    pub logit_scale: f64,
    /// Training samples per second since the run (or its resumption) started.
    pub samples_per_s: Option<f64>,
}

/// The model's input shape from a batch: streams, image side, force sensors, steps, horizon,
/// action dimensions.
pub fn fit_to_batch(config: &mut CpmConfig, batch: &RecordBatch) -> Result<()> {
    let len = |name: &str| -> Result<usize> {
        batch
            .column_by_name(name)
            .and_then(|c| c.as_fixed_size_list_opt())
            .map(|c| c.value_length() as usize)
            .ok_or_else(|| TrainError::Batch {
                column: name.to_string(),
                expected: "a fixed-size list column".into(),
                got: "none".into(),
            })
    };
    config.n_obs = len("observation.is_pad")?;
    config.horizon = len("action_is_pad")?;
    config.action_dim = len("action")? / config.horizon.max(1);
    config.streams = stream_configs(config, batch)?;
    let embedded = embedding_columns(batch);
    if !config.streams.is_empty() {
        config.image_streams = config.streams.len();
        config.embedding_width = 0;
        if let Some(first) = image_columns(batch).first() {
            let per_step = len(first)? / config.n_obs.max(1) / 3;
            config.image_side = (per_step as f64).sqrt().round() as usize;
        }
    } else if let Some(first) = embedded.first() {
        config.image_streams = embedded.len();
        config.embedding_width = len(first)? / config.n_obs.max(1);
    } else {
        let streams = image_columns(batch);
        config.image_streams = streams.len();
        config.embedding_width = 0;
        if let Some(first) = streams.first() {
            let per_step = len(first)? / config.n_obs.max(1) / 3;
            config.image_side = (per_step as f64).sqrt().round() as usize;
        }
    }
    config.force_sensors = if batch.column_by_name("observation.force_fields").is_some() {
        len("observation.force_fields")? / (config.n_obs.max(1) * FORCE_FIELD_VALUES)
    } else {
        0
    };
    Ok(())
}

/// The image streams of `batch` in its column order, each with its encoder: embeddings (their
/// width and tokens from the column's `shape`, `[n_obs, width]` or `[n_obs, tokens, width]`),
/// or pixels through `config`'s encoder for that stream.
fn stream_configs(config: &CpmConfig, batch: &RecordBatch) -> Result<Vec<StreamConfig>> {
    let schema = batch.schema();
    let mut streams = Vec::new();
    for field in schema.fields() {
        let name = field.name();
        if let Some(stream) = name.strip_prefix("observation.images.") {
            streams.push(StreamConfig {
                name: stream.to_owned(),
                input: StreamInput::Pixels {
                    encoder: config.encoder_of(stream),
                },
                frozen_encoder: None,
            });
        } else if let Some(stream) = name.strip_prefix("observation.embeddings.") {
            let shape: Vec<usize> = field
                .metadata()
                .get("shape")
                .and_then(|s| serde_json::from_str(s).ok())
                .ok_or_else(|| TrainError::Batch {
                    column: name.clone(),
                    expected: "a `shape` in the field's metadata ([n_obs, width] or [n_obs, tokens, width])".into(),
                    got: "none".into(),
                })?;
            let (tokens, width) = match shape.as_slice() {
                [_, width] => (1, *width),
                [_, tokens, width] => (*tokens, *width),
                other => {
                    return Err(TrainError::Batch {
                        column: name.clone(),
                        expected: "shape [n_obs, width] or [n_obs, tokens, width]".into(),
                        got: format!("{other:?}"),
                    });
                }
            };
            streams.push(StreamConfig {
                name: stream.to_owned(),
                input: StreamInput::Embeddings { width, tokens },
                frozen_encoder: field
                    .metadata()
                    .get("encoder")
                    .and_then(|s| serde_json::from_str(s).ok()),
            });
        }
    }
    if let Some(unknown) = config.stream_encoders.keys().find(|k| {
        !streams
            .iter()
            .any(|s| &s.name == *k && matches!(s.input, StreamInput::Pixels { .. }))
    }) {
        return Err(invalid(
            "cpm.stream_encoders",
            format!(
                "streams the batches serve as pixels: {}",
                streams
                    .iter()
                    .filter(|s| matches!(s.input, StreamInput::Pixels { .. }))
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            unknown,
        ));
    }
    Ok(streams)
}

/// Writes `dir/step-NNNNNNNN/` (`model.bpk`, `optimizer.bpk` where given, `checkpoint.json`)
/// under a temporary name, renames it into place (replacing a folder of that step: a resumed
/// run writes the step it stopped at again) and points `dir/latest` at it.
fn write_checkpoint_folder(
    model: &Cpm,
    meta: &CheckpointMeta,
    optimizer: Option<&[u8]>,
    dir: &Path,
) -> Result<PathBuf> {
    let name = format!("step-{:08}", meta.state.step);
    let target = dir.join(&name);
    let partial = dir.join(format!(".{name}.partial"));
    let io = |path: &Path, e: std::io::Error| TrainError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    std::fs::create_dir_all(&partial).map_err(|e| io(&partial, e))?;
    let model_path = partial.join("model.bpk");
    model
        .clone()
        .into_record()
        .save(&model_path)
        .map_err(|e| checkpoint_error(&model_path, e))?;
    if let Some(bytes) = optimizer {
        let optim_path = partial.join("optimizer.bpk");
        std::fs::write(&optim_path, bytes).map_err(|e| io(&optim_path, e))?;
    }
    let meta_path = partial.join("checkpoint.json");
    let json = serde_json::to_vec_pretty(meta).map_err(|e| checkpoint_error(&meta_path, e))?;
    std::fs::write(&meta_path, json).map_err(|e| io(&meta_path, e))?;
    if target.exists() {
        std::fs::remove_dir_all(&target).map_err(|e| io(&target, e))?;
    }
    std::fs::rename(&partial, &target).map_err(|e| io(&target, e))?;
    let latest = dir.join("latest");
    let tmp = dir.join(".latest.partial");
    std::fs::write(&tmp, &name).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, &latest).map_err(|e| io(&latest, e))?;
    Ok(target)
}

/// A training run in progress.
pub struct Trainer {
    config: TrainConfig,
    model: Cpm,
    optim: ModuleOptimizer,
    state: TrainState,
    device: Device,
    store_version: Option<u64>,
    normalizer: Option<FittedNormalizer>,
    lineage: Option<Lineage>,
    started: Instant,
    samples: u64,
}

fn optimizer(config: &TrainConfig) -> ModuleOptimizer {
    let mut adamw = AdamWConfig::new().with_weight_decay(config.weight_decay as f32);
    if let Some(norm) = config.grad_clip_norm {
        adamw = adamw.with_grad_clipping(Some(burn::optim::grad_clipping::GradientClippingConfig::Norm(norm)));
    }
    adamw.init()
}

fn checkpoint_error(path: &Path, reason: impl ToString) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

impl Trainer {
    /// A new run: the model's input shape from `source`'s first batch, weights from
    /// `config.seed`, the schedule over `epochs x batches per epoch` steps.
    pub fn new(mut config: TrainConfig, source: &mut dyn BatchSource, device: Device) -> Result<Self> {
        config.check()?;
        let first = source.epoch(0, 0)?.next().ok_or_else(|| {
            invalid(
                "pair batches",
                "at least one batch per epoch",
                "none (no episode to sample?)",
            )
        })??;
        fit_to_batch(&mut config.cpm, &first)?;
        config.tie_noise_to_run();
        let normalizer: Option<FittedNormalizer> = first
            .schema()
            .metadata()
            .get("touchline.normalizer")
            .and_then(|s| serde_json::from_str(s).ok());
        // The run's normaliser is the one its training batches were drawn with: fixed in the
        // spec from here on, so validation, scores and guidance use exactly these parameters.
        if let Some(fitted) = &normalizer {
            config.spec.normalizer = NormalizerSpec::Fitted(fitted.clone());
        }
        device.seed(config.seed);
        let mut model = config.cpm.init(&device)?;
        if let Some(path) = &config.cpm.resnet18_weights {
            model = model.with_resnet18_weights(&crate::weights::WeightFile::open(path)?)?;
        }
        let per_epoch = source.batches_per_epoch()?;
        let per_epoch = config.steps_per_epoch.map_or(per_epoch, |cap| cap.min(per_epoch)) as u64;
        let state = TrainState {
            step: 0,
            epoch: 0,
            batch: 0,
            total_steps: per_epoch * u64::from(config.epochs),
            steps_per_epoch: per_epoch,
        };
        Ok(Trainer {
            optim: optimizer(&config),
            config,
            model,
            state,
            device,
            store_version: source.version(),
            normalizer,
            lineage: source.lineage(),
            started: Instant::now(),
            samples: 0,
        })
    }

    /// A checkpoint's `checkpoint.json`, parsed, and its bytes' sha256.
    pub(crate) fn read_meta(dir: &Path) -> Result<(CheckpointMeta, String)> {
        use sha2::Digest as _;
        let meta_path = dir.join("checkpoint.json");
        let bytes = std::fs::read(&meta_path).map_err(|e| checkpoint_error(&meta_path, e))?;
        let mut meta: CheckpointMeta = serde_json::from_slice(&bytes).map_err(|e| checkpoint_error(&meta_path, e))?;
        // A checkpoint of an earlier build names only the mode: its recorded parameters are
        // the ones it was trained with.
        if let (Some(fitted), NormalizerSpec::Kind(_) | NormalizerSpec::Groups(_)) =
            (&meta.normalizer, &meta.config.spec.normalizer)
        {
            meta.config.spec.normalizer = NormalizerSpec::Fitted(fitted.clone());
        }
        Ok((meta, hex::encode(sha2::Sha256::digest(&bytes))))
    }

    /// The model of a checkpoint folder, as `meta` describes it.
    pub(crate) fn read_model(meta: &CheckpointMeta, dir: &Path, device: &Device) -> Result<Cpm> {
        let model = meta.config.cpm.init(device)?;
        let model_path = dir.join("model.bpk");
        let record = ModuleRecord::load(&model_path).map_err(|e| checkpoint_error(&model_path, e))?;
        model
            .try_load_record(record)
            .map_err(|e| checkpoint_error(&model_path, e))
    }

    /// A checkpoint's configuration and model for inference, without its optimiser's state
    /// (as large again as the model, and not needed to score), and the sha256 of its
    /// `checkpoint.json`, which names what it scores.
    pub(crate) fn load_model(dir: &Path, device: &Device) -> Result<(TrainConfig, Cpm, String)> {
        let (meta, sha256) = Self::read_meta(dir)?;
        let model = Self::read_model(&meta, dir, device)?;
        Ok((meta.config, model, sha256))
    }

    /// Continues from a checkpoint folder written by [`Trainer::checkpoint`].
    pub fn resume(dir: &Path, device: Device) -> Result<Self> {
        let (meta, _) = Self::read_meta(dir)?;
        let model = Self::read_model(&meta, dir, &device)?;
        let optim_path = dir.join("optimizer.bpk");
        let bytes = std::fs::read(&optim_path).map_err(|e| checkpoint_error(&optim_path, e))?;
        let optim = optimizer(&meta.config)
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
            .map_err(|e| checkpoint_error(&optim_path, e))?;
        Ok(Trainer {
            config: meta.config,
            model,
            optim,
            state: meta.state,
            device,
            store_version: meta.store_version,
            normalizer: meta.normalizer,
            lineage: meta.lineage,
            started: Instant::now(),
            samples: 0,
        })
    }

    /// The model.
    pub fn model(&self) -> &Cpm {
        &self.model
    }

    /// The configuration (with the input shape filled in).
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The data the run used, as its checkpoints record it.
    pub fn lineage(&self) -> Option<&Lineage> {
        self.lineage.as_ref()
    }

    /// Adds the episodes of another source of the same store version (the validation side)
    /// to what the checkpoints record as used.
    pub fn add_lineage(&mut self, other: Option<Lineage>) {
        let (Some(lineage), Some(other)) = (self.lineage.as_mut(), other) else {
            return;
        };
        if lineage.store == other.store && lineage.version == other.version {
            lineage.episodes.extend(other.episodes);
            lineage.episodes.sort();
            lineage.episodes.dedup();
        }
    }

    /// The run's action normaliser (fitted on the training split, or given).
    pub fn normalizer(&self) -> Option<&FittedNormalizer> {
        self.normalizer.as_ref()
    }

    /// Where the run stands.
    pub fn state(&self) -> TrainState {
        self.state
    }

    /// One optimiser step on `batch`.
    pub fn step(&mut self, batch: &RecordBatch) -> Result<Metrics> {
        let tensors = TrainBatch::from_record_batch(
            batch,
            &self.config.cpm,
            ActionColumn::Noised,
            self.config.spec.min_dt,
            &self.device,
        )?;
        let o = self.model.observe(&tensors.observation);
        let a = self.model.act(tensors.actions);
        let out = info_nce(o, a, self.model.logit_scale.val(), Some(tensors.mask));
        let loss = f64::from(out.loss.clone().into_scalar::<f32>());
        if !loss.is_finite() {
            return Err(invalid("training loss", "a finite number", loss));
        }
        let grads = GradientsParams::from_grads(out.loss.backward(), &self.model);
        let warmup = (self.config.warmup_ratio * self.state.total_steps as f64).round() as u64;
        let lr = learning_rate(self.config.lr, self.state.step, warmup, self.state.total_steps);
        let model = self.model.clone();
        self.model = self.optim.step(lr, model, grads).clamp_temperature();
        self.state.step += 1;
        self.samples += tensors.len as u64;
        Ok(Metrics {
            kind: "train".into(),
            step: self.state.step,
            epoch: self.state.epoch,
            loss,
            accuracy_o_to_a: None,
            accuracy_a_to_o: None,
            chance: None,
            lr: Some(lr),
            logit_scale: f64::from(self.model.logit_scale()),
            samples_per_s: Some(self.samples as f64 / self.started.elapsed().as_secs_f64().max(1e-9)),
        })
    }

    /// Loss and retrieval accuracy on clean actions over `source`'s epoch 0.
    pub fn validate(&self, source: &mut dyn BatchSource) -> Result<Metrics> {
        let model = self.model.valid();
        let device = self.device.clone().inner();
        let (mut loss, mut o2a, mut a2o, mut chance, mut n) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for batch in source
            .epoch(0, 0)?
            .take(self.config.validation_batches.unwrap_or(usize::MAX))
        {
            let batch = batch?;
            let t = TrainBatch::from_record_batch(
                &batch,
                &self.config.cpm,
                ActionColumn::Clean,
                self.config.spec.min_dt,
                &device,
            )?;
            let out = info_nce(
                model.observe(&t.observation),
                model.act(t.actions),
                model.logit_scale.val(),
                Some(t.mask),
            );
            loss += f64::from(out.loss.into_scalar::<f32>());
            let sim = values_of(out.similarity, "validation similarities")?;
            let (x, y) = retrieval_accuracy(&sim, t.len);
            o2a += x;
            a2o += y;
            chance += 1.0 / t.len.max(1) as f64;
            n += 1;
        }
        let n_f = n.max(1) as f64;
        Ok(Metrics {
            kind: "validation".into(),
            step: self.state.step,
            epoch: self.state.epoch,
            loss: loss / n_f,
            accuracy_o_to_a: Some(o2a / n_f),
            accuracy_a_to_o: Some(a2o / n_f),
            chance: Some(chance / n_f),
            lr: None,
            logit_scale: f64::from(self.model.logit_scale()),
            samples_per_s: None,
        })
    }

    /// Writes `dir/step-NNNNNNNN/` (model and optimiser burn records, `checkpoint.json`) and
    /// points `dir/latest` at it. A folder is complete before its name appears.
    pub fn checkpoint(&self, dir: &Path) -> Result<PathBuf> {
        let name = format!("step-{:08}", self.state.step);
        let optimizer = self
            .optim
            .into_bytes()
            .map_err(|e| checkpoint_error(&dir.join(&name).join("optimizer.bpk"), e))?;
        let meta = CheckpointMeta {
            config: self.config.clone(),
            state: self.state,
            store_version: self.store_version,
            normalizer: self.normalizer.clone(),
            lineage: self.lineage.clone(),
        };
        write_checkpoint_folder(&self.model, &meta, Some(&optimizer[..]), dir)
    }

    /// Writes `dir/step-NNNNNNNN/` with `model`'s record and `meta` but no optimiser state
    /// (an imported model: `touchline import cpm`), and points `dir/latest` at it. A folder
    /// of that step already there is refused (a run's own checkpoints are not overwritten).
    pub(crate) fn write_model_checkpoint(model: &Cpm, meta: &CheckpointMeta, dir: &Path) -> Result<PathBuf> {
        let target = dir.join(format!("step-{:08}", meta.state.step));
        if target.exists() {
            return Err(checkpoint_error(&target, "exists: import into another folder"));
        }
        write_checkpoint_folder(model, meta, None, dir)
    }

    /// Trains until `config.epochs` are done (or `max_steps` more steps), validating after
    /// each epoch when `validation` is given, checkpointing into `out/checkpoints`, appending
    /// metrics to `out/metrics.jsonl`, and telling `progress` after every step.
    pub fn run(
        &mut self,
        source: &mut dyn BatchSource,
        mut validation: Option<&mut dyn BatchSource>,
        out: &Path,
        max_steps: Option<u64>,
        progress: &mut dyn FnMut(&Metrics),
    ) -> Result<Vec<Metrics>> {
        let checkpoints = out.join("checkpoints");
        let metrics_path = out.join("metrics.jsonl");
        std::fs::create_dir_all(&checkpoints).map_err(|e| TrainError::Io {
            path: checkpoints.clone(),
            source: e,
        })?;
        let mut log = MetricsLog::open(&metrics_path)?;
        let stop_at = max_steps.map(|n| self.state.step + n);
        let per_epoch = self.state.steps_per_epoch as usize;
        let mut validations = Vec::new();
        while self.state.epoch < self.config.epochs {
            let epoch = self.state.epoch;
            let start = self.state.batch;
            let mut taken = start;
            let mut stopped = false;
            {
                let mut batches = source.epoch(epoch, start)?;
                while taken < per_epoch {
                    if stop_at.is_some_and(|s| self.state.step >= s) {
                        stopped = true;
                        break;
                    }
                    let Some(batch) = batches.next() else { break };
                    let batch = batch?;
                    let metrics = self.step(&batch)?;
                    taken += 1;
                    self.state.batch = taken;
                    log.write(&metrics)?;
                    progress(&metrics);
                    if self.config.checkpoint_every > 0 && self.state.step.is_multiple_of(self.config.checkpoint_every)
                    {
                        self.checkpoint(&checkpoints)?;
                    }
                }
            }
            if stopped {
                break;
            }
            self.state.epoch += 1;
            self.state.batch = 0;
            if let Some(val) = validation.as_deref_mut() {
                let metrics = self.validate(val)?;
                log.write(&metrics)?;
                progress(&metrics);
                validations.push(metrics);
            }
        }
        self.checkpoint(&checkpoints)?;
        Ok(validations)
    }
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("config", &self.config)
            .field("state", &self.state)
            .finish_non_exhaustive()
    }
}

struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    fn open(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| TrainError::Io {
                path: path.to_path_buf(),
                source: e,
            })?;
        Ok(MetricsLog {
            path: path.to_path_buf(),
            file,
        })
    }

    fn write(&mut self, metrics: &Metrics) -> Result<()> {
        use std::io::Write as _;
        let mut line = serde_json::to_vec(metrics).map_err(|e| checkpoint_error(&self.path, e))?;
        line.push(b'\n');
        self.file.write_all(&line).map_err(|e| TrainError::Io {
            path: self.path.clone(),
            source: e,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_noise_ramp_spans_the_run() {
        // The presets agree with themselves: the ramp reaches its ceiling half-way.
        for preset in [TrainConfig::default(), TrainConfig::cpu_small()] {
            assert_eq!(preset.spec.noise.epochs, preset.epochs);
            let half = preset.spec.noise.fraction(preset.epochs / 2);
            assert!((half - 0.5).abs() < 1e-12, "{half}");
        }
        // A config that changes the run's length without the spec's is overridden, with a note.
        let mut config = TrainConfig {
            epochs: 200,
            ..TrainConfig::cpu_small()
        };
        config.spec.noise.epochs = 100;
        let note = config.tie_noise_to_run().unwrap();
        assert!(note.contains("100 overridden by the run's epochs = 200"), "{note}");
        assert_eq!(config.spec.noise.epochs, 200);
        assert!((config.spec.noise.fraction(50) - 0.25).abs() < 1e-12);
        assert!(config.tie_noise_to_run().is_none(), "nothing to say the second time");
    }

    #[test]
    fn a_policys_statistics_become_the_specs_fitted_normaliser() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("norm_stats.json");
        // openpi's layout: norm_stats.<key>.{mean, std, q01, q99}; 10 values (one arm).
        let stats = serde_json::json!({"norm_stats": {"actions": {
            "mean": vec![0.0; 10], "std": vec![1.0; 10],
            "q01": vec![-0.5; 10], "q99": vec![0.5; 10]}}});
        std::fs::write(&path, stats.to_string()).unwrap();
        let mut config = TrainConfig::cpu_small();
        config.spec.action_space = touchline_transforms::ActionSpace::EeAbsolute;
        config.policy_normalizer = Some(PolicyNormalizer {
            format: PolicyStatsFormat::Openpi,
            path: path.clone(),
            feature: None,
            mode: touchline_transforms::LerobotMode::Quantiles,
            gripper_unit_m: Some(0.08),
        });
        let source = config.use_policy_normalizer().unwrap().unwrap();
        assert!(source.contains("openpi") && source.contains("quantiles"), "{source}");
        let NormalizerSpec::Fitted(fitted) = &config.spec.normalizer else {
            panic!("{:?}", config.spec.normalizer)
        };
        // q01..q99 to [-1, 1]; the gripper (the arm's last value) per metre of a 0.08 m opening.
        assert!((fitted.scale[0] - 2.0 / (1.0 + 1e-6)).abs() < 1e-5);
        assert!((fitted.scale[9] - 2.0 / (1.0 + 1e-6) / 0.08).abs() < 1e-3);
        // A joint action space keeps the recorder's gripper unit: a unit is refused.
        config.spec.action_space = touchline_transforms::ActionSpace::Joints;
        let error = config.use_policy_normalizer().unwrap_err().to_string();
        assert!(error.contains("gripper_unit_m"), "{error}");
        // The mode openpi does not apply is refused naming it.
        config.policy_normalizer = Some(PolicyNormalizer {
            format: PolicyStatsFormat::Openpi,
            path,
            feature: None,
            mode: touchline_transforms::LerobotMode::MinMax,
            gripper_unit_m: None,
        });
        let error = config.use_policy_normalizer().unwrap_err().to_string();
        assert!(error.contains("QUANTILES or MEAN_STD"), "{error}");
    }

    #[test]
    fn the_schedule_warms_up_linearly_then_decays_along_a_cosine() {
        assert_eq!(learning_rate(1.0, 0, 10, 110), 0.0);
        assert!((learning_rate(1.0, 5, 10, 110) - 0.5).abs() < 1e-12);
        assert!((learning_rate(1.0, 10, 10, 110) - 1.0).abs() < 1e-12);
        assert!((learning_rate(1.0, 60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(learning_rate(1.0, 110, 10, 110).abs() < 1e-12);
        assert!(learning_rate(1.0, 500, 10, 110).abs() < 1e-12);
    }
}
