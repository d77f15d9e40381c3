//! `touchline pairs`: draws one epoch (or one rank's shard of it) of contrastive pairs, writes
//! it as an Arrow IPC stream (what `pyarrow.ipc.open_stream` reads) and prints how fast.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use touchline_transforms::{DrawOptions, NoiseMode, PairSpec, draw_pairs};

use crate::Context;

#[derive(Debug, clap::Args)]
pub struct PairsArgs {
    /// Sampler spec (JSON, the fields of `PairSpec`; docs/FORMAT.md "Pair batches"). Flags below override it.
    #[arg(long)]
    spec: Option<PathBuf>,
    /// Only episodes of this collection system.
    #[arg(long)]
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

pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

pub async fn run(context: &Context, args: PairsArgs) -> anyhow::Result<ExitCode> {
    let spec = spec_from(&args)?;
    let store = context.open_store().await?;
    let snapshot = store.snapshot(args.version).await?;
    let threads = args.threads.unwrap_or_else(default_threads);
    let options = DrawOptions {
        epoch: args.epoch,
        rank: args.rank,
        world_size: args.world_size,
        limit: args.limit,
        // Two batches in flight per thread keep every thread busy while one waits on reads.
        concurrency: threads * 2,
    };
    let request_group_size = spec.group_size;
    // The writer keeps its path, for the error if the last bytes cannot be written.
    let mut out = match &args.out {
        Some(path) => Some((
            path,
            std::io::BufWriter::new(
                std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
            ),
        )),
        None => None,
    };
    let writer = out.as_mut().map(|(_, file)| file as &mut dyn Write);
    let report = draw_pairs(snapshot, spec, &options, writer).await?;
    if let Some((path, mut file)) = out {
        file.flush()
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let (version, seconds) = (report.version, report.seconds);
    if context.json {
        let mut json = serde_json::to_value(&report)?;
        json["threads"] = threads.into();
        json["out"] = serde_json::to_value(&args.out)?;
        println!("{}", serde_json::to_string_pretty(&json)?);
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
