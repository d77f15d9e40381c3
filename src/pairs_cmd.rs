//! `touchline pairs`: draws one epoch (or one rank's shard of it) of contrastive pairs, writes
//! it as an Arrow IPC stream (what `pyarrow.ipc.open_stream` reads) and prints how fast.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context as _;
use futures::StreamExt;
use serde::Serialize;
use touchline_store::arrow::ipc::writer::StreamWriter;
use touchline_transforms::{NoiseMode, PairSampler, PairSpec};

use crate::Context;

#[derive(Debug, clap::Args)]
pub struct PairsArgs {
    /// Sampler spec (JSON, the fields of `PairSpec`; docs/FORMAT.md "Pair batches"). Flags below override it.
    #[arg(long)]
    spec: Option<PathBuf>,
    /// Only episodes of this collection system.
    #[arg(long, value_parser = crate::ingest_cmd::parse_system)]
    system: Option<touchline_store::CollectionSystem>,
    /// Only episodes of this task.
    #[arg(long)]
    task: Option<String>,
    /// Seed of every random draw (group spacing, shuffles, noise, negatives).
    #[arg(long)]
    seed: Option<u64>,
    /// Samples per batch.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Noise augmentation of the actions.
    #[arg(long, value_enum)]
    noise: Option<NoiseArg>,
    /// Epoch to draw (draws and the noising fraction depend on it).
    #[arg(long, default_value_t = 0)]
    epoch: u32,
    /// This process's rank: it gets the batches b with b mod world-size = rank.
    #[arg(long, default_value_t = 0)]
    rank: usize,
    /// Number of ranks sharing the epoch.
    #[arg(long, default_value_t = 1)]
    world_size: usize,
    /// Stop after this many batches.
    #[arg(long)]
    limit: Option<usize>,
    /// Worker threads assembling batches (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Read this version instead of the latest.
    #[arg(long)]
    version: Option<u64>,
    /// Write the batches here as an Arrow IPC stream.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum NoiseArg {
    None,
    Diffusion,
    Flow,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub version: u64,
    pub epoch: u32,
    pub rank: usize,
    pub world_size: usize,
    pub threads: usize,
    pub episodes: usize,
    pub epoch_samples: usize,
    pub batches: usize,
    pub samples: usize,
    pub bytes: usize,
    pub seconds: f64,
    pub samples_per_s: f64,
    pub mb_per_s: f64,
    pub out: Option<PathBuf>,
    /// Selected episodes not sampled (too short for `min_dt`), with the reason.
    pub excluded: Vec<(String, String)>,
    /// Episodes whose groups are shorter than `group_size` (too short for a whole group).
    pub shortened: Vec<String>,
}

fn spec_from(args: &PairsArgs) -> anyhow::Result<PairSpec> {
    let mut spec: PairSpec = match &args.spec {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{}: not a pair spec", path.display()))?
        }
        None => PairSpec::default(),
    };
    if let Some(system) = args.system {
        spec.episodes.systems = vec![system];
    }
    if let Some(task) = &args.task {
        spec.episodes.tasks = vec![task.clone()];
    }
    if let Some(seed) = args.seed {
        spec.seed = seed;
    }
    if let Some(batch_size) = args.batch_size {
        spec.batch_size = batch_size;
    }
    if let Some(noise) = args.noise {
        spec.noise.mode = match noise {
            NoiseArg::None => NoiseMode::None,
            NoiseArg::Diffusion => NoiseMode::Diffusion,
            NoiseArg::Flow => NoiseMode::Flow,
        };
    }
    Ok(spec)
}

/// Where and how much to draw.
#[derive(Debug, Clone)]
pub struct Draw {
    pub epoch: u32,
    pub rank: usize,
    pub world_size: usize,
    pub limit: Option<usize>,
    pub threads: usize,
    pub out: Option<PathBuf>,
}

/// Draws the batches of `draw` from `snapshot`, writing them to `draw.out` if set.
pub async fn draw(snapshot: touchline_store::Snapshot, spec: PairSpec, draw: &Draw) -> anyhow::Result<Report> {
    let version = snapshot.version();
    let sampler = Arc::new(PairSampler::new(snapshot, spec).await?);
    let plan = Arc::new(sampler.plan(draw.epoch)?);
    let mut batches = sampler.shard(&plan, draw.rank, draw.world_size)?;
    if let Some(limit) = draw.limit {
        batches.truncate(limit);
    }
    let mut writer = match &draw.out {
        Some(path) => {
            let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
            Some(StreamWriter::try_new(std::io::BufWriter::new(file), &sampler.schema())?)
        }
        None => None,
    };
    let started = Instant::now();
    let (mut count, mut samples, mut bytes) = (0usize, 0usize, 0usize);
    // Two batches in flight per thread keep every worker busy while one waits on reads.
    let mut stream = Box::pin(sampler.stream(Arc::clone(&plan), batches, draw.threads * 2));
    while let Some(batch) = stream.next().await {
        let batch = batch?;
        count += 1;
        samples += batch.num_rows();
        bytes += batch.get_array_memory_size();
        if let Some(writer) = writer.as_mut() {
            writer.write(&batch)?;
        }
    }
    if let Some(writer) = writer.as_mut() {
        writer.finish()?;
    }
    let seconds = started.elapsed().as_secs_f64();
    Ok(Report {
        version,
        epoch: draw.epoch,
        rank: draw.rank,
        world_size: draw.world_size,
        threads: draw.threads,
        episodes: sampler.episode_ids().len(),
        epoch_samples: plan.samples.len(),
        batches: count,
        samples,
        bytes,
        seconds,
        samples_per_s: samples as f64 / seconds.max(1e-9),
        mb_per_s: bytes as f64 / 1e6 / seconds.max(1e-9),
        out: draw.out.clone(),
        excluded: sampler
            .excluded()
            .iter()
            .map(|(id, why)| (id.to_string(), why.clone()))
            .collect(),
        shortened: plan
            .shortened
            .iter()
            .filter_map(|&e| sampler.episode_ids().get(e as usize).map(ToString::to_string))
            .collect(),
    })
}

pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

pub async fn run(context: &Context, args: PairsArgs) -> anyhow::Result<ExitCode> {
    let spec = spec_from(&args)?;
    let store = context.open_store()?;
    let snapshot = store.snapshot(args.version).await?;
    let threads = args.threads.unwrap_or_else(default_threads);
    let request = Draw {
        epoch: args.epoch,
        rank: args.rank,
        world_size: args.world_size,
        limit: args.limit,
        threads,
        out: args.out.clone(),
    };
    let request_group_size = spec.group_size;
    let report = draw(snapshot, spec, &request).await?;
    let (version, seconds) = (report.version, report.seconds);
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "version {version}, epoch {}, rank {}/{}: {} batches, {} of {} samples from {} episodes",
            report.epoch,
            report.rank,
            report.world_size,
            report.batches,
            report.samples,
            report.epoch_samples,
            report.episodes
        );
        println!(
            "{:.2} s on {} threads: {:.0} samples/s, {:.1} MB/s{}",
            seconds,
            threads,
            report.samples_per_s,
            report.mb_per_s,
            args.out
                .as_ref()
                .map(|p| format!(", written to {}", p.display()))
                .unwrap_or_default()
        );
        for (id, why) in &report.excluded {
            println!("left out {id}: {why}");
        }
        if !report.shortened.is_empty() {
            println!(
                "{} episodes too short for groups of {} spaced min_dt apart: shorter groups ({})",
                report.shortened.len(),
                request_group_size,
                report.shortened.join(", ")
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
