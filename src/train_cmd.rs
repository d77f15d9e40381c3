//! `touchline train cpm` (from a local store or the service) and `touchline score`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use burn::prelude::*;
use futures::StreamExt;
use indicatif::{ProgressBar, ProgressStyle};
use sha2::Digest as _;
use touchline_api::{BatchRequest, Client, Cursor};
use touchline_store::arrow::array::RecordBatch;
use touchline_store::{EpisodeId, Store};
use touchline_train::{BatchSource, LocalSource, Metrics, TrainConfig, Trainer};
use touchline_transforms::{Holdout, PairSpec, SplitPart};

use crate::Context;

#[derive(Debug, clap::Subcommand)]
pub enum TrainCommand {
    /// Train the Contact Physical Model from pair batches (--server streams them from the
    /// service; otherwise they are drawn from --store in process).
    Cpm(CpmArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The paper's CPM table: lr 1e-5, warm-up 0.05, batch 64, 200 epochs.
    Paper,
    /// Minutes on a CPU: 32-pixel images, small widths, lr 1e-3, 4 epochs of 60 steps.
    Small,
}

#[derive(Debug, clap::Args)]
pub struct CpmArgs {
    /// The service to stream batches from (e.g. http://127.0.0.1:8080).
    #[arg(long, requires = "token")]
    pub server: Option<String>,
    /// Bearer token for --server (reader role).
    #[arg(long, env = "TOUCHLINE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Training configuration (TOML: tables `[cpm]` and `[spec]`, lr, epochs, ...; see docs/TRAINING.md).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Defaults the config file overrides.
    #[arg(long, value_enum, default_value = "small")]
    pub preset: Preset,
    /// Run folder: checkpoints/, metrics.jsonl.
    #[arg(long, default_value = "touchline-cpm")]
    pub out: PathBuf,
    /// Continue from this checkpoint folder (e.g. touchline-cpm/checkpoints/step-00001000).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Stop after this many steps (a checkpoint is written; --resume continues).
    #[arg(long)]
    pub steps: Option<u64>,
}

/// Pair batches from `POST /v1/batches`.
struct HttpSource {
    client: Client,
    spec: PairSpec,
    version: Option<u64>,
    runtime: tokio::runtime::Handle,
}

impl HttpSource {
    fn request(&self, epoch: u32, start: usize, limit: Option<usize>) -> BatchRequest {
        BatchRequest {
            spec: self.spec.clone(),
            cursor: Cursor {
                version: self.version,
                epoch,
                rank: 0,
                world_size: 1,
                start_batch: start,
                limit,
            },
        }
    }
}

fn api_error(e: touchline_api::ApiError) -> touchline_train::TrainError {
    touchline_train::TrainError::InvalidConfig {
        field: "service",
        expected: "batches from the service".into(),
        got: e.to_string(),
    }
}

impl BatchSource for HttpSource {
    fn epoch(
        &mut self,
        epoch: u32,
        start: usize,
    ) -> touchline_train::Result<Box<dyn Iterator<Item = touchline_train::Result<RecordBatch>> + '_>> {
        let request = self.request(epoch, start, None);
        let mut stream = self
            .runtime
            .block_on(self.client.batches(&request))
            .map_err(api_error)?;
        let runtime = self.runtime.clone();
        Ok(Box::new(std::iter::from_fn(move || {
            runtime.block_on(stream.next()).map(|r| r.map_err(api_error))
        })))
    }

    fn batches_per_epoch(&mut self) -> touchline_train::Result<usize> {
        let request = self.request(0, 0, Some(0));
        let response = self
            .runtime
            .block_on(self.client.batch_bytes(&request))
            .map_err(api_error)?;
        let header = |name: &str| {
            response
                .headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.parse::<u64>().ok())
        };
        // Pin the version for the whole run: every epoch is drawn from the same data.
        if self.version.is_none() {
            self.version = header("x-touchline-version");
        }
        header("x-touchline-shard-batches").map(|n| n as usize).ok_or_else(|| {
            api_error(touchline_api::ApiError::BadRequest(
                "no x-touchline-shard-batches header".into(),
            ))
        })
    }

    fn version(&self) -> Option<u64> {
        self.version
    }
}

fn load_config(args: &CpmArgs) -> anyhow::Result<TrainConfig> {
    let base = match args.preset {
        Preset::Paper => TrainConfig::default(),
        Preset::Small => TrainConfig::cpu_small(),
    };
    let Some(path) = &args.config else {
        return Ok(base);
    };
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    // The file's keys override the preset's, table by table.
    let mut merged = toml::Value::try_from(&base).context("the preset as TOML")?;
    let overrides: toml::Value = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    merge(&mut merged, overrides);
    merged
        .try_into()
        .with_context(|| format!("{}: not a training configuration", path.display()))
}

fn merge(base: &mut toml::Value, overrides: toml::Value) {
    match (base, overrides) {
        (toml::Value::Table(base), toml::Value::Table(overrides)) => {
            for (key, value) in overrides {
                match base.get_mut(&key) {
                    Some(slot) => merge(slot, value),
                    None => {
                        base.insert(key, value);
                    }
                }
            }
        }
        (slot, value) => *slot = value,
    }
}

/// What a training run prints while it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainOutput {
    /// A progress bar and a line per validation (a terminal).
    Bar,
    /// One JSON line of metrics per step and validation (`--json`).
    JsonLines,
    /// Nothing (inside `demo --json`, whose one document comes at the end).
    Quiet,
}

fn progress_bar(total: u64, output: TrainOutput) -> ProgressBar {
    if output != TrainOutput::Bar {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps {per_sec} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Runs a training job; returns the last validation metrics.
pub fn train_blocking(
    store: Option<Store>,
    http: Option<(Client, tokio::runtime::Handle)>,
    mut config: TrainConfig,
    out: &Path,
    resume: Option<&Path>,
    steps: Option<u64>,
    output: TrainOutput,
) -> anyhow::Result<Option<Metrics>> {
    let device = Device::flex().autodiff();
    // A resumed run's configuration is the checkpoint's (read once; the trainer is kept).
    let resumed = match resume {
        Some(dir) => {
            let trainer =
                Trainer::resume(dir, device.clone()).with_context(|| format!("resuming from {}", dir.display()))?;
            config = trainer.config().clone();
            Some(trainer)
        }
        None => None,
    };
    if resumed.is_none() {
        if let Some(note) = config.tie_noise_to_run() {
            eprintln!("note: {note}");
        }
        if let Some(source) = config.use_policy_normalizer()? {
            eprintln!("training in the base policy's normalised action space: {source}");
        }
    }
    // One split rule, carried by the spec (`episodes.holdout`): a server applies it as the
    // local sampler does, so both sides agree on which episodes are held out.
    let fraction = config.validation_fraction;
    let holdout = move |part| (fraction > 0.0).then_some(Holdout { fraction, part });
    config.spec.episodes.holdout = holdout(SplitPart::Train);
    let with_validation = holdout(SplitPart::Validation).is_some();
    let http_source = |spec| {
        http.as_ref()
            .map(|(client, runtime): &(Client, tokio::runtime::Handle)| HttpSource {
                client: client.clone(),
                spec,
                version: None,
                runtime: runtime.clone(),
            })
    };
    let mut source: Box<dyn BatchSource> = match (&store, http_source(config.spec.clone())) {
        (_, Some(http)) => Box::new(http),
        (Some(store), None) => Box::new(LocalSource::new(store, None, config.spec.clone())?),
        (None, None) => anyhow::bail!("train cpm needs --store or --server"),
    };
    let mut trainer = match resumed {
        Some(trainer) => trainer,
        None => Trainer::new(config, source.as_mut(), device)?,
    };
    // Validation draws with the run's own normaliser (the trainer's spec holds the parameters
    // fitted on the training split), never one fitted on the held-out episodes.
    let mut validation_spec = trainer.config().spec.clone();
    validation_spec.episodes.holdout = holdout(SplitPart::Validation);
    validation_spec.noise.max_fraction = 0.0;
    let validation: Option<Box<dyn BatchSource>> = match (with_validation, &store, http_source(validation_spec.clone()))
    {
        (false, _, _) => None,
        (true, _, Some(http)) => Some(Box::new(http)),
        // Fewer than two episodes hold nothing out: the validation side is then empty.
        (true, Some(store), None) => match LocalSource::new(store, None, validation_spec) {
            Ok(source) => Some(Box::new(source) as Box<dyn BatchSource>),
            Err(error) => {
                eprintln!("no validation: {}", touchline_store::error_line(&error));
                None
            }
        },
        (true, None, None) => None,
    };
    // A server's validation side may be empty too (one episode): asked before training.
    let mut validation = match validation {
        Some(mut v) => match v.batches_per_epoch() {
            Ok(n) if n > 0 => Some(v),
            Ok(_) => None,
            Err(error) => {
                eprintln!("no validation: {}", touchline_store::error_line(&error));
                None
            }
        },
        None => None,
    };
    let state = trainer.state();
    eprintln!(
        "training the CPM: {} steps ({} epochs of {}), {} parameters, into {}",
        state.total_steps,
        trainer.config().epochs,
        state.steps_per_epoch,
        trainer.model().num_params(),
        out.display()
    );
    let bar = progress_bar(state.total_steps, output);
    bar.set_position(state.step);
    let mut last_validation = None;
    let validation: Option<&mut dyn BatchSource> = match validation.as_mut() {
        Some(v) => Some(v.as_mut()),
        None => None,
    };
    let history = trainer.run(source.as_mut(), validation, out, steps, &mut |m| {
        if m.kind == "train" {
            bar.set_position(m.step);
            bar.set_message(format!("loss {:.3}", m.loss));
        } else {
            bar.println(format!(
                "epoch {}: validation loss {:.3}, retrieval O->a {:.1} %, a->O {:.1} % (chance {:.1} %)",
                m.epoch,
                m.loss,
                100.0 * m.accuracy_o_to_a.unwrap_or(0.0),
                100.0 * m.accuracy_a_to_o.unwrap_or(0.0),
                100.0 * m.chance.unwrap_or(0.0)
            ));
        }
        if output == TrainOutput::JsonLines
            && let Ok(line) = serde_json::to_string(m)
        {
            println!("{line}");
        }
    })?;
    bar.finish_and_clear();
    if let Some(m) = history.last() {
        last_validation = Some(m.clone());
    }
    Ok(last_validation)
}

pub async fn train(context: &Context, command: TrainCommand) -> anyhow::Result<ExitCode> {
    let TrainCommand::Cpm(args) = command;
    let config = load_config(&args)?;
    let http = match (&args.server, &args.token) {
        (Some(server), Some(token)) => Some((Client::new(server, token)?, tokio::runtime::Handle::current())),
        _ => None,
    };
    let store = match http {
        Some(_) => None,
        None => Some(context.open_store().await?),
    };
    let output = if context.json {
        TrainOutput::JsonLines
    } else {
        TrainOutput::Bar
    };
    let (out, resume, steps) = (args.out.clone(), args.resume.clone(), args.steps);
    let result = tokio::task::spawn_blocking(move || {
        train_blocking(store, http, config, &out, resume.as_deref(), steps, output)
    })
    .await
    .context("the training thread")??;
    if let Some(m) = result {
        eprintln!(
            "validation: loss {:.3}, retrieval O->a {:.1} %, a->O {:.1} % (chance {:.1} %)",
            m.loss,
            100.0 * m.accuracy_o_to_a.unwrap_or(0.0),
            100.0 * m.accuracy_a_to_o.unwrap_or(0.0),
            100.0 * m.chance.unwrap_or(0.0)
        );
    }
    eprintln!("checkpoints in {}", args.out.join("checkpoints").display());
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// A checkpoint folder of `touchline train cpm` (e.g. touchline-cpm/checkpoints/step-00000240).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Episodes to score (comma-separated ids); default: every episode the checkpoint's spec selects.
    #[arg(long, value_delimiter = ',')]
    pub episodes: Vec<String>,
    /// Observation steps before and after each frame (the paper's figure: 6).
    #[arg(long, default_value_t = 6)]
    pub window: i32,
    /// Rate of those steps (the paper's figure: 10 Hz).
    #[arg(long, default_value_t = 10.0)]
    pub hz: f64,
}

type ScoringModel = (burn::tensor::Device, TrainConfig, touchline_train::Cpm, PairSpec);

/// A checkpoint's model for scoring, and its spec widened to every episode of its systems and
/// tasks (held-out ones included).
fn scoring_model(checkpoint: &Path) -> anyhow::Result<ScoringModel> {
    let device = Device::flex().autodiff();
    let trainer = Trainer::resume(checkpoint, device.clone())?;
    let config = trainer.config().clone();
    let model = trainer.model().valid();
    let mut spec = config.spec.clone();
    spec.episodes.exclude_ids.clear();
    spec.episodes.holdout = None;
    Ok((device, config, model, spec))
}

/// Scores with a checkpoint and commits them; returns the report.
pub async fn score_with(
    store: &Store,
    checkpoint: &Path,
    episodes: &[String],
    window: i32,
    hz: f64,
) -> anyhow::Result<touchline_train::ScoreReport> {
    let meta_path = checkpoint.join("checkpoint.json");
    let meta_bytes = std::fs::read(&meta_path).with_context(|| format!("reading {}", meta_path.display()))?;
    let hash = hex::encode(sha2::Sha256::digest(&meta_bytes));
    let (device, config, model, mut spec) = scoring_model(checkpoint)?;
    if !episodes.is_empty() {
        spec.episodes.ids = episodes.iter().map(EpisodeId::new).collect::<Result<_, _>>()?;
    }
    let checkpoint_name = format!("{}@{}", checkpoint.display(), &hash[..12.min(hash.len())]);
    Ok(touchline_train::score_store(
        store,
        &model,
        &config.cpm,
        spec,
        touchline_train::ScoreWindow { steps: window, hz },
        &checkpoint_name,
        &device.inner(),
    )
    .await?)
}

/// Scores `episodes` of `snapshot` with a checkpoint in memory (nothing is committed): per
/// episode, the offsets and `scores[t][k]` (`touchline viz --checkpoint`).
pub async fn scores_in_memory(
    snapshot: touchline_store::Snapshot,
    checkpoint: &Path,
    episodes: &[EpisodeId],
    window: i32,
    hz: f64,
) -> anyhow::Result<Vec<(EpisodeId, Vec<i32>, Vec<Vec<f32>>)>> {
    let (device, config, model, mut spec) = scoring_model(checkpoint)?;
    spec.episodes.ids = episodes.to_vec();
    spec.noise.mode = touchline_transforms::NoiseMode::None;
    let records = snapshot.episodes().await?;
    let window = touchline_train::ScoreWindow { steps: window, hz };
    let sampler = std::sync::Arc::new(touchline_transforms::PairSampler::new(snapshot, spec).await?);
    let inner = device.inner();
    let mut out = Vec::new();
    for (index, id) in sampler.episode_ids().iter().enumerate() {
        let Some(record) = records.iter().find(|e| &e.id == id).filter(|e| e.frame_count > 0) else {
            continue;
        };
        // Each episode on its own clock: a 59.94 fps replay buffer beside 30 fps TacUMI.
        let (frames, offsets) = (record.frame_count, window.offsets(record.fps));
        let scores = touchline_train::episode_scores(
            &model,
            &config.cpm,
            &sampler,
            (index as u32, frames),
            &offsets,
            64,
            &inner,
        )
        .await?;
        out.push((id.clone(), scores.offsets, scores.scores));
    }
    Ok(out)
}

pub async fn score(context: &Context, args: ScoreArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let report = score_with(&store, &args.checkpoint, &args.episodes, args.window, args.hz).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "scored {} episodes ({} rows) into version {} (table `scores`)",
            report.episodes, report.rows, report.version
        );
        println!(
            "mean feasibility score by observation offset (steps at {} Hz, on each episode's own frame clock):",
            report.hz
        );
        for (dt, s) in report.steps.iter().zip(&report.mean_by_step) {
            println!("  {dt:>+4}  {s:>7.4}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `touchline embed`: frozen-encoder embeddings of every frame, as store tables.
#[derive(Debug, clap::Args)]
pub struct EmbedArgs {
    /// The frozen encoder: `dinov2:DIR` (a transformers `Dinov2Model` folder, e.g. a
    /// download of facebook/dinov2-small) or `resnet18:FILE` (a torchvision state dict saved
    /// as safetensors).
    #[arg(long)]
    pub encoder: String,
    /// The name the tables go by (`embeddings.<stream>.<name>`; a pair spec's `embeddings`).
    #[arg(long)]
    pub name: String,
    /// Streams to embed (comma-separated); default: every media stream.
    #[arg(long, value_delimiter = ',')]
    pub streams: Vec<String>,
    /// Square side the images are fed at (a multiple of the patch size; DINOv2 and
    /// torchvision's ResNet18 are trained at 224).
    #[arg(long, default_value_t = 224)]
    pub side: usize,
    /// Images per forward pass.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Keep each image's patch tokens too, average-pooled to this grid (e.g. 4: 16 tokens
    /// beside the pooled one); the fusion transformer takes them as tokens.
    #[arg(long)]
    pub patch_grid: Option<usize>,
}

pub async fn embed(context: &Context, args: EmbedArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let device = Device::flex();
    let mut encoder = touchline_train::FrozenEncoder::open(&args.encoder, args.side, &device)?;
    if let Some(grid) = args.patch_grid {
        encoder = encoder.with_patch_grid(grid)?;
    }
    let name = touchline_store::StreamName::new(args.name.as_str())?;
    let streams = args
        .streams
        .iter()
        .map(|s| touchline_store::StreamName::new(s.as_str()))
        .collect::<Result<Vec<_>, _>>()?;
    let report = touchline_train::embed_store(&store, &encoder, &name, &streams, args.batch, &device).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if report.tables.is_empty() {
        println!("embeddings by {name} are up to date in version {}", report.version);
    } else {
        println!(
            "embedded {} images ({:.1} images/s, {} {}: {} tokens of width {} each) into version {}: {}",
            report.images,
            report.images_per_s,
            encoder.kind,
            &encoder.weights_sha256[..12],
            encoder.tokens(),
            encoder.width(),
            report.version,
            report.tables.join(", ")
        );
    }
    Ok(ExitCode::SUCCESS)
}
