//! `touchline`: the command line of the touchline data pipeline.

// A binary exports nothing: its modules' `pub` items are for each other, and the command
// functions that print a report stay whole (the 250-line limit per file holds).
#![allow(unreachable_pub, missing_docs, clippy::too_many_lines)]

mod compact_cmd;
mod config;
mod context;
mod demo;
mod edit_cmd;
mod embed_cmd;
mod episodes_cmd;
mod export_cmd;
mod ingest_cmd;
mod lineage_cmd;
mod merge_cmd;
mod operators_cmd;
mod pairs_cmd;
mod quality_cmd;
mod serve_cmd;
mod stats_cmd;
mod store_cmd;
mod train_cmd;
mod train_display;
mod viz_cmd;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
pub use context::Context;

// Batches are tens of MB each: glibc hands such blocks back to the kernel on free, and every
// new batch then pays for zeroed pages (a third of the sampler's time); mimalloc reuses them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use tracing_subscriber::EnvFilter;

/// touchline: visuo-tactile demonstrations in, versioned columnar datasets and training batches out.
#[derive(Debug, Parser)]
#[command(name = "touchline", version, about, long_about = None)]
struct Cli {
    /// The store: a directory or `s3://bucket/prefix` (default: `store.path` of the config,
    /// else ./touchline-store). S3 is reached with the config's `[store]` keys, else the AWS
    /// environment variables or profile.
    #[arg(long, global = true, env = "TOUCHLINE_STORE", value_name = "PATH|URL")]
    store: Option<PathBuf>,

    /// Configuration file (default: ./touchline.toml if present). Given before the command:
    /// `train cpm --config` is the training configuration.
    #[arg(long, env = "TOUCHLINE_CONFIG", value_name = "FILE")]
    config: Option<PathBuf>,

    /// Print one JSON document instead of text (for scripts).
    #[arg(long, global = true)]
    json: bool,

    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Build sample recordings of all three systems, ingest them into --store, print a summary.
    Demo {
        /// Where the recordings go.
        #[arg(long, default_value = "touchline-demo")]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Demonstrations per task and system.
        #[arg(long, default_value_t = 3)]
        demos: usize,
    },
    /// Ingest recordings (LeRobot folders, UMI replay buffers or camera_trajectory.csv, ROS 2 MCAP bags).
    Ingest(ingest_cmd::IngestArgs),
    /// Write sample recordings of all three systems in their native formats.
    Simulate {
        #[arg(long, default_value = "touchline-recordings")]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 3)]
        demos: usize,
    },
    /// Trajectory-quality metrics per episode (written back as a new version) and the comparison table.
    Quality {
        /// Group by collection system, by task, or both.
        #[arg(long, value_enum, default_value = "system")]
        by: quality_cmd::QualityGroup,
        /// Report an older version (read-only).
        #[arg(long)]
        version: Option<u64>,
    },
    /// Draw contrastive pairs (one epoch, or one rank's shard) as Arrow IPC; prints samples/s and MB/s.
    Pairs(pairs_cmd::PairsArgs),
    /// Normalisation statistics (min, max, mean, std, count, q01..q99) per feature, overall and per system.
    Stats {
        /// Report an older version (read-only; computed in memory where it has none stored).
        #[arg(long)]
        version: Option<u64>,
    },
    /// A Rerun recording of episodes (trajectories per system, poses, loss and jumps, images,
    /// force fields, plots, feasibility scores), to a file or a running viewer.
    Viz(viz_cmd::VizArgs),
    /// The dashboard comparing the collection systems, as one static HTML page.
    Dashboard {
        /// The store version (default: the latest).
        #[arg(long)]
        version: Option<u64>,
        /// Where to write the page.
        #[arg(short, long, default_value = "dashboard.html")]
        out: PathBuf,
    },
    /// Serve the dataset service (uploads, jobs, reads, training batches, dashboard) over --store.
    Serve(serve_cmd::ServeArgs),
    /// Run the service's ingest jobs (uploads) from its database, without serving HTTP; as
    /// many workers on as many hosts as wanted, over one store and one PostgreSQL.
    Worker(serve_cmd::WorkerArgs),
    /// Create, list and revoke the service's bearer tokens.
    #[command(subcommand)]
    Token(serve_cmd::TokenCommand),
    /// Create, inspect and maintain the store.
    #[command(subcommand)]
    Store(store_cmd::StoreCommand),
    /// Train models from the store or the service (the Contact Physical Model: `train cpm`).
    #[command(subcommand)]
    Train(train_cmd::TrainCommand),
    /// Feasibility scores of recorded actions against the observations around them, by a CPM
    /// checkpoint, written into the store as a new version.
    Score(train_cmd::ScoreArgs),
    /// The episodes of a version, all or those a selection picks (docs/QUERY.md); `show` one,
    /// or edit a selection as one commit: `delete`, `restore`, `set`, `tag` (docs/CURATION.md).
    Episodes(episodes_cmd::EpisodesArgs),
    /// A selection of a version written as a dataset other tools train on (LeRobot v3.0).
    #[command(subcommand)]
    Export(export_cmd::ExportCommand),
    /// A model trained elsewhere brought back as a checkpoint (`import cpm`).
    #[command(subcommand)]
    Import(export_cmd::ImportCommand),
    /// Where a checkpoint's or export's episodes came from, or what used an episode
    /// (`--episode ID`): sources, uploads, registered checkpoints and exports.
    Lineage(lineage_cmd::LineageArgs),
    /// Another store's episodes brought into this one as one commit (sources already here
    /// are recognised by their hash; streams renamed with --map-stream).
    Merge(merge_cmd::MergeArgs),
    /// Operators' ratings of the collection systems (the user study's satisfaction, 0 to 10).
    #[command(subcommand)]
    Operators(operators_cmd::OperatorsCommand),
    /// Frozen-encoder embeddings (DINOv2, ResNet18) of every frame of the media streams,
    /// written into the store as tables a pair spec can serve instead of pixels.
    Embed(embed_cmd::EmbedArgs),
}

fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let config = config::load(cli.config.as_deref())?;
    let cli_store = cli.store.clone();
    let store_path = cli.store.clone().unwrap_or_else(|| config.store.path.clone());
    let context = Context {
        store_path,
        json: cli.json,
        config,
    };
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    if let Command::Pairs(pairs_cmd::PairsArgs {
        threads: Some(threads), ..
    }) = &cli.command
    {
        builder.worker_threads((*threads).max(1));
        // Batches are assembled on the CPU runtime: give it the threads asked for.
        touchline_store::init_cpu_threads(*threads);
    }
    let runtime = builder.enable_all().build()?;
    runtime.block_on(async move {
        match cli.command {
            Command::Store(command) => store_cmd::run(&context, command).await,
            Command::Ingest(a) => ingest_cmd::ingest(&context, a.system, a.task, a.operator, a.paths).await,
            Command::Quality { by, version } => quality_cmd::run(&context, by.into(), version).await,
            Command::Stats { version } => stats_cmd::run(&context, version).await,
            Command::Pairs(args) => pairs_cmd::run(&context, args).await,
            Command::Serve(args) => serve_cmd::serve(&context, args).await,
            Command::Worker(args) => serve_cmd::worker(&context, args).await,
            Command::Viz(args) => viz_cmd::viz(&context, args).await,
            Command::Dashboard { version, out } => viz_cmd::dashboard(&context, version, &out).await,
            Command::Token(command) => serve_cmd::token(&context, command).await,
            Command::Train(command) => train_cmd::train(&context, command).await,
            Command::Score(args) => train_cmd::score(&context, args).await,
            Command::Embed(args) => embed_cmd::embed(&context, args).await,
            Command::Episodes(args) => episodes_cmd::run(&context, args).await,
            Command::Export(command) => export_cmd::run(&context, command).await,
            Command::Import(command) => export_cmd::import(&context, command).await,
            Command::Lineage(args) => lineage_cmd::run(&context, args).await,
            Command::Merge(args) => merge_cmd::run(&context, args).await,
            Command::Operators(command) => operators_cmd::run(&context, command).await,
            Command::Simulate { out, seed, demos } => ingest_cmd::simulate_cmd(&context, &out, seed, demos),
            Command::Demo { out, seed, demos } => {
                let context = Context {
                    store_path: cli_store.unwrap_or_else(|| out.join("store")),
                    ..context
                };
                demo::run(&context, &out, seed, demos).await
            }
        }
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_tracing(cli.verbose);
    match run(cli) {
        Ok(code) => code,
        Err(error) => {
            // What failed and why, each cause once (docs: errors are printed once).
            eprintln!("error: {}", touchline_store::error_line(error.as_ref()));
            ExitCode::FAILURE
        }
    }
}
