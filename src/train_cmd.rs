//! `touchline train cpm` (from a local store or the service) and `touchline score`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use touchline_client::Client;
use touchline_store::{EpisodeId, Store};
use touchline_train::{Batches, RunPlan, ScoreWindow, TrainConfig};

use crate::Context;
use crate::train_display::{TrainOutput, train_blocking, validation_line};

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

pub async fn train(context: &Context, command: TrainCommand) -> anyhow::Result<ExitCode> {
    let TrainCommand::Cpm(args) = command;
    let config = load_config(&args)?;
    let batches = match (&args.server, &args.token) {
        (Some(server), Some(token)) => Batches::Service {
            client: Client::new(server, token)?,
            runtime: tokio::runtime::Handle::current(),
        },
        _ => Batches::Store(context.open_store().await?),
    };
    let output = if context.json {
        TrainOutput::JsonLines
    } else {
        TrainOutput::Bar
    };
    let (out, resume, steps) = (args.out.clone(), args.resume.clone(), args.steps);
    let result = tokio::task::spawn_blocking(move || {
        let plan = RunPlan {
            out: &out,
            resume: resume.as_deref(),
            max_steps: steps,
        };
        train_blocking(&batches, config, plan, output)
    })
    .await
    .context("the training thread")??;
    if let Some(m) = result {
        eprintln!("validation: {}", validation_line(&m));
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

/// Scores with a checkpoint and commits them; returns the report.
pub async fn score_with(
    store: &Store,
    checkpoint: &Path,
    episodes: &[String],
    window: ScoreWindow,
) -> anyhow::Result<touchline_train::ScoreReport> {
    let episodes = episodes.iter().map(EpisodeId::new).collect::<Result<Vec<_>, _>>()?;
    Ok(touchline_train::score_checkpoint(store, checkpoint, &episodes, window).await?)
}

pub async fn score(context: &Context, args: ScoreArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let window = ScoreWindow {
        steps: args.window,
        hz: args.hz,
    };
    let report = score_with(&store, &args.checkpoint, &args.episodes, window).await?;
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
