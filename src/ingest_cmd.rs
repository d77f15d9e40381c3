//! `touchline ingest` and `touchline simulate`: argument handling, progress bars, printing.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use touchline_ingest::{IngestConfig, IngestReport, Progress, ingest_paths};
use touchline_sim::{SimulateOptions, Written, simulate};
use touchline_store::{CollectionSystem, Store};

use crate::Context;

/// Progress bars on stderr (hidden when stderr is not a terminal or `--json` is set).
pub struct Bars {
    bar: ProgressBar,
}

impl Bars {
    pub fn new(hidden: bool) -> Self {
        let bar = if hidden {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(0)
        };
        Bars { bar }
    }
}

impl Progress for Bars {
    fn start(&self, label: &str, total: u64) {
        self.bar.reset();
        self.bar.set_length(total);
        self.bar.set_position(0);
        if let Ok(style) = ProgressStyle::with_template("{msg:>24} [{bar:30}] {pos}/{len} ({eta})") {
            self.bar.set_style(style.progress_chars("=> "));
        }
        self.bar.set_message(label.to_owned());
        self.bar.enable_steady_tick(Duration::from_millis(200));
    }

    fn advance(&self, n: u64) {
        self.bar.inc(n);
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

pub fn print_reports(reports: &[IngestReport]) {
    println!(
        "{:<10} {:<44} {:>8} {:>8} {:>9} {:>7}  status",
        "system", "source", "episodes", "frames", "duration", "version"
    );
    for r in reports {
        let name = Path::new(&r.source)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| r.source.clone());
        let invalid = r.episodes.iter().filter(|e| !e.valid).count();
        let status = if r.already_present {
            "already ingested".to_owned()
        } else if invalid > 0 {
            format!("committed, {invalid} invalid")
        } else {
            "committed".to_owned()
        };
        println!(
            "{:<10} {:<44} {:>8} {:>8} {:>8.1}s {:>7}  {status}",
            r.system.as_str(),
            name,
            r.episodes.len(),
            r.frames(),
            r.duration_s(),
            r.version.map(|v| v.to_string()).unwrap_or_default()
        );
        for note in r
            .skipped_channels
            .iter()
            .map(|s| format!("skipped {s}"))
            .chain(r.warnings.iter().map(|w| format!("warning: {w}")))
        {
            println!("{:<10} {note}", "");
        }
        for episode in r.episodes.iter().filter(|e| !e.valid) {
            println!(
                "{:<10} invalid {}: {}",
                "",
                episode.id,
                episode.reason.as_deref().unwrap_or("")
            );
        }
    }
}

/// Ingests every path (a failure does not stop the others); the reports and each failure
/// as one line.
pub async fn ingest_all(
    store: &Store,
    paths: &[PathBuf],
    system: Option<CollectionSystem>,
    config: &IngestConfig,
    quiet: bool,
) -> (Vec<IngestReport>, Vec<String>) {
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for outcome in ingest_paths(store, paths, system, config, &Bars::new(quiet)).await {
        match outcome {
            Ok(report) => {
                for note in &report.notes {
                    tracing::info!(source = %report.source, "{note}");
                }
                reports.push(report);
            }
            Err(error) => failures.push(touchline_store::error_line(&error)),
        }
    }
    (reports, failures)
}

/// `touchline ingest`'s arguments.
#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// Collection system (detected from the files when omitted).
    #[arg(long)]
    pub system: Option<touchline_store::CollectionSystem>,
    /// Task label where the recording carries none.
    #[arg(long)]
    pub task: Option<String>,
    /// Who collected the recordings, where they name no one (docs/CURATION.md).
    #[arg(long)]
    pub operator: Option<String>,
    #[arg(required = true)]
    pub paths: Vec<std::path::PathBuf>,
}

pub async fn ingest(
    context: &Context,
    system: Option<CollectionSystem>,
    task: Option<String>,
    operator: Option<String>,
    paths: Vec<PathBuf>,
) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let mut config = context.config.ingest.clone();
    config.task = task.or(config.task);
    config.operator = operator.or(config.operator);
    let (reports, failures) = ingest_all(&store, &paths, system, &config, context.json).await;
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"ingested": reports, "errors": failures}))?
        );
    } else {
        // No header without rows: a failed ingest prints only its error.
        if !reports.is_empty() {
            print_reports(&reports);
        }
        for failure in &failures {
            eprintln!("error: {failure}");
        }
    }
    Ok(if failures.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

pub fn simulate_cmd(context: &Context, out: &Path, seed: u64, demos: usize) -> anyhow::Result<ExitCode> {
    let options = SimulateOptions {
        seed,
        demos_per_task: demos,
        ..Default::default()
    };
    let written = simulate(out, &options).with_context(|| format!("simulating into {}", out.display()))?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&written)?);
    } else {
        print_written(&written);
    }
    Ok(ExitCode::SUCCESS)
}

pub fn print_written(written: &[Written]) {
    for system in CollectionSystem::present(written.iter().map(|w| w.system)) {
        let of: Vec<&Written> = written.iter().filter(|w| w.system == system).collect();
        println!(
            "{:<10} {} recordings, {} episodes",
            system.as_str(),
            of.len(),
            of.iter().map(|w| w.episodes).sum::<usize>()
        );
        for w in of {
            println!("{:<10}   {}", "", w.path.display());
        }
    }
}
