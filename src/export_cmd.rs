//! `touchline export lerobot|umi|cpm`: a selection of a version as a LeRobot v3.0 dataset or a
//! UMI replay buffer (docs/EXPORT.md), with a progress bar and a `--json` report; a trained
//! CPM checkpoint as a PyTorch state dict (docs/CPM_EXPORT.md).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use touchline_export::{Encode, ExportOptions, ImageSize, export_lerobot, export_umi};
use touchline_store::EpisodeQuery;

use crate::Context;

/// The formats an export writes.
#[derive(Debug, clap::Subcommand)]
pub enum ExportCommand {
    /// A LeRobot v3.0 dataset, as the real `lerobot` 0.6 opens it with `LeRobotDataset`.
    Lerobot(LerobotArgs),
    /// A UMI replay buffer (`dataset.zarr.zip`), as UMI's `ReplayBuffer` and zarr v2 read it.
    Umi(UmiArgs),
    /// A CPM checkpoint as PyTorch reads it: `model.safetensors` (a state dict) and `cpm.json`.
    Cpm(CpmArgs),
}

/// What `touchline import` brings back.
#[derive(Debug, clap::Subcommand)]
pub enum ImportCommand {
    /// A `touchline export cpm` folder (trained on in PyTorch, `Cpm.save_export`) as a
    /// checkpoint that `score`, `viz --checkpoint` and `export cpm` read (no optimiser state).
    Cpm(ImportCpmArgs),
}

/// A CPM import (no store needed).
#[derive(Debug, clap::Args)]
pub struct ImportCpmArgs {
    /// The export folder (`model.safetensors`, `cpm.json`).
    #[arg(long)]
    pub export: PathBuf,
    /// The checkpoints folder to write `step-NNNNNNNN` into.
    #[arg(long)]
    pub out: PathBuf,
}

pub async fn import(context: &Context, command: ImportCommand) -> anyhow::Result<ExitCode> {
    let ImportCommand::Cpm(args) = command;
    let checkpoint = touchline_store::spawn_cpu("importing a CPM", move || {
        touchline_train::import_cpm(&args.export, &args.out)
    })
    .await??;
    let lineage = touchline_train::artifact_lineage(&checkpoint)?.and_then(|found| found.lineage);
    crate::lineage_cmd::register(
        context,
        touchline_store::UseKind::ImportedCheckpoint,
        &checkpoint,
        lineage,
    )
    .await;
    if context.json {
        println!("{}", serde_json::json!({ "checkpoint": checkpoint }));
    } else {
        println!("{}", checkpoint.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// A CPM export (no store needed).
#[derive(Debug, clap::Args)]
pub struct CpmArgs {
    /// The checkpoint folder (`<run>/checkpoints/step-NNNNNNNN`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The folder to create (refused if it exists and is not empty).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ImageSizeArg {
    /// The recorded PNG/JPEG bytes where the store kept them, else the training copies.
    Original,
    /// The store's training copies (224 x 224 by default) for every stream.
    Training,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum EncodeArg {
    /// Image features, each frame a PNG (or its recorded PNG/JPEG bytes): lossless.
    Png,
    /// Video features encoded in process (AV1, rav1e, 4:4:4, quantizer 60): lossy, smaller for camera frames.
    Av1,
}

/// A LeRobot export.
#[derive(Debug, clap::Args)]
pub struct LerobotArgs {
    #[command(flatten)]
    pub select: SelectArgs,
    /// The resolution of image features.
    #[arg(long, value_enum, default_value = "original")]
    pub image_size: ImageSizeArg,
    /// How streams without a recorded video are written (recorded videos are always re-muxed).
    #[arg(long, value_enum, default_value = "png")]
    pub encode: EncodeArg,
}

/// A UMI export.
#[derive(Debug, clap::Args)]
pub struct UmiArgs {
    #[command(flatten)]
    pub select: SelectArgs,
}

/// Which episodes go where.
#[derive(Debug, clap::Args)]
pub struct SelectArgs {
    /// The dataset directory (LeRobot) or `.zarr.zip` file (UMI) to create (refused if it
    /// exists and is not empty, unless --overwrite).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out if it exists (only once the new export is complete).
    #[arg(long)]
    pub overwrite: bool,
    /// The store version (default: the latest).
    #[arg(long)]
    pub version: Option<u64>,
    /// Only episodes this selection picks (docs/QUERY.md), e.g. `valid and jerk_rms < 40`.
    #[arg(long = "where", value_name = "EXPR")]
    pub selection: Option<EpisodeQuery>,
    /// Only these systems (repeat or comma-separate).
    #[arg(long = "system", value_delimiter = ',')]
    pub systems: Vec<String>,
    /// Only these tasks (repeat or comma-separate).
    #[arg(long = "task", value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Only these episode ids (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub episodes: Vec<String>,
}

pub async fn run(context: &Context, command: ExportCommand) -> anyhow::Result<ExitCode> {
    let (select, image_size, encode, umi) = match command {
        ExportCommand::Lerobot(args) => (args.select, args.image_size, args.encode, false),
        ExportCommand::Umi(args) => (args.select, ImageSizeArg::Original, EncodeArg::Png, true),
        ExportCommand::Cpm(args) => return export_cpm(context, args).await,
    };
    let store = context.open_store().await?;
    let snapshot = store.snapshot(select.version).await?;
    let options = ExportOptions {
        out: select.out,
        overwrite: select.overwrite,
        selection: select.selection,
        systems: select.systems,
        tasks: select.tasks,
        episodes: select.episodes,
        image_size: match image_size {
            ImageSizeArg::Original => ImageSize::Original,
            ImageSizeArg::Training => ImageSize::Training,
        },
        encode: match encode {
            EncodeArg::Png => Encode::Png,
            EncodeArg::Av1 => Encode::Av1,
        },
    };
    let bar = if context.json || !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0)
    };
    if let Ok(style) = ProgressStyle::with_template("{msg:>24} [{bar:30}] {pos}/{len} ({eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message("exporting episodes");
    bar.enable_steady_tick(Duration::from_millis(200));
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let report = if umi {
        export_umi(&snapshot, &options, &progress).await
    } else {
        export_lerobot(&snapshot, &options, &progress).await
    };
    bar.finish_and_clear();
    let report = report?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} episodes, {} frames, {} tasks of version {} ({:.1} MB in {:.1} s)",
        report.out.display(),
        report.episodes,
        report.frames,
        report.tasks.len(),
        report.version,
        report.bytes as f64 / 1e6,
        report.seconds
    );
    for note in &report.notes {
        println!("  {note}");
    }
    Ok(ExitCode::SUCCESS)
}

async fn export_cpm(context: &Context, args: CpmArgs) -> anyhow::Result<ExitCode> {
    let report = touchline_store::spawn_cpu("exporting a CPM", move || {
        touchline_train::export_cpm(&args.checkpoint, &args.out)
    })
    .await??;
    crate::lineage_cmd::register(
        context,
        touchline_store::UseKind::CpmExport,
        &report.out,
        report.lineage.clone(),
    )
    .await;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} tensors, {} parameters (checkpoint.json sha256 {})",
            report.out.display(),
            report.tensors,
            report.parameters,
            report
                .checkpoint_sha256
                .as_deref()
                .map_or("", |s| s.get(..12).unwrap_or(s))
        );
    }
    Ok(ExitCode::SUCCESS)
}
