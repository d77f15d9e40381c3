//! `touchline ingest`, `touchline simulate` and `touchline demo`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use touchline_ingest::simulate::{SimulateOptions, Written, simulate};
use touchline_ingest::{IngestConfig, IngestReport, Progress, ingest_path};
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

pub fn parse_system(raw: &str) -> Result<CollectionSystem, String> {
    CollectionSystem::from_str(raw).map_err(|e| e.to_string())
}

fn print_reports(reports: &[IngestReport]) {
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

/// Ingests every path; keeps going after a failure and reports each.
pub async fn ingest_all(
    store: &Store,
    paths: &[PathBuf],
    system: Option<CollectionSystem>,
    config: &IngestConfig,
    quiet: bool,
) -> (Vec<IngestReport>, Vec<String>) {
    let bars = Bars::new(quiet);
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for path in paths {
        match ingest_path(store, path, system, config, &bars).await {
            Ok(report) => {
                for note in &report.notes {
                    tracing::info!(source = %path.display(), "{note}");
                }
                reports.push(report);
            }
            Err(error) => failures.push(touchline_store::error_line(&error)),
        }
    }
    (reports, failures)
}

pub async fn ingest(
    context: &Context,
    system: Option<CollectionSystem>,
    task: Option<String>,
    operator: Option<String>,
    paths: Vec<PathBuf>,
) -> anyhow::Result<ExitCode> {
    let store = context.open_store()?;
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

fn print_written(written: &[Written]) {
    for system in CollectionSystem::ALL {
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

/// simulate + ingest into a store, then the summary.
pub async fn demo(context: &Context, out: &Path, seed: u64, demos: usize) -> anyhow::Result<ExitCode> {
    let recordings = out.join("recordings");
    let options = SimulateOptions {
        seed,
        demos_per_task: demos,
        ..Default::default()
    };
    eprintln!(
        "simulating {demos} demos per task for every system into {}",
        recordings.display()
    );
    let written =
        simulate(&recordings, &options).with_context(|| format!("simulating into {}", recordings.display()))?;
    let store_path = &context.store_path;
    let store = match Store::local(store_path) {
        Ok(store) if store.latest_version().await.is_ok() => store,
        _ => {
            let store = Store::create_local(store_path)?;
            store.init().await?;
            store
        }
    };
    eprintln!("ingesting {} recordings into {}", written.len(), store.location());
    let paths: Vec<PathBuf> = written.iter().map(|w| w.path.clone()).collect();
    let (reports, failures) = ingest_all(&store, &paths, None, &context.config.ingest, context.json).await;
    let (_, episodes, trajectories) =
        crate::quality_cmd::compute(&store, None, &touchline_transforms::QualityConfig::default()).await?;
    let quality = touchline_analytics::aggregate(&episodes, &trajectories, touchline_analytics::GroupBy::System)?;
    let (_, stats) = crate::stats_cmd::update(&store).await?;
    // What a CPM training job would read first: TacUMI contrastive pairs (4 batches of 64).
    let pair_spec = touchline_transforms::PairSpec {
        episodes: touchline_transforms::EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..Default::default()
        },
        ..Default::default()
    };
    let pairs = crate::pairs_cmd::draw(
        store.snapshot(None).await?,
        pair_spec,
        &crate::pairs_cmd::Draw {
            epoch: 0,
            rank: 0,
            world_size: 1,
            limit: Some(4),
            threads: crate::pairs_cmd::default_threads(),
            out: None,
        },
    )
    .await?;
    let info = store.info(None).await?;
    let verify = store.verify(None).await?;
    let snapshot = store.snapshot(None).await?;
    let rows = touchline_viz::rows_from_episodes(&snapshot.episodes().await?);
    let dashboard = out.join("dashboard.html");
    std::fs::write(
        &dashboard,
        touchline_viz::dashboard_html(store.location(), snapshot.version(), &rows),
    )
    .with_context(|| format!("writing {}", dashboard.display()))?;
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "recordings": written, "ingested": reports, "errors": failures, "store": info, "verify_ok": verify.ok(),
                "dashboard": dashboard, "quality": quality, "stats": crate::stats_cmd::summaries(&stats),
                "pairs": pairs,
            }))?
        );
    } else {
        print_reports(&reports);
        println!();
        println!(
            "{:<10} {:>8} {:>8} {:>10} {:>8}",
            "system", "episodes", "valid", "frames", "minutes"
        );
        for system in CollectionSystem::ALL {
            let of: Vec<_> = reports
                .iter()
                .filter(|r| r.system == system)
                .flat_map(|r| &r.episodes)
                .collect();
            println!(
                "{:<10} {:>8} {:>8} {:>10} {:>8.2}",
                system.as_str(),
                of.len(),
                of.iter().filter(|e| e.valid).count(),
                of.iter().map(|e| u64::from(e.frames)).sum::<u64>(),
                of.iter().map(|e| e.duration_s).sum::<f64>() / 60.0
            );
        }
        println!();
        crate::quality_cmd::print_table(&quality);
        println!(
            "statistics of {} episodes stored with the version (touchline stats)",
            stats.episodes.len()
        );
        println!(
            "contrastive pairs (touchline pairs): {} TacUMI samples per epoch; {} drawn in {:.2} s, {:.0} samples/s, {:.0} MB/s",
            pairs.epoch_samples, pairs.samples, pairs.seconds, pairs.samples_per_s, pairs.mb_per_s
        );
        println!();
        println!(
            "store {} at version {}: {} episodes, {} frames; verify {}",
            info.location,
            info.version,
            info.episodes,
            info.frames,
            if verify.ok() { "ok" } else { "FAILED" }
        );
        for failure in &failures {
            eprintln!("error: {failure}");
        }
    }
    Ok(if failures.is_empty() && verify.ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
