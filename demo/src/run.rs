//! The demo's sequence: recordings, ingest, each stage once, the CPM (trained, or kept when
//! the store is unchanged), the recording and the dashboard. The binary prints what it gets.

use std::path::{Path, PathBuf};

use serde::Serialize;
use touchline_analytics::{GroupBy, GroupQuality, aggregate};
use touchline_ingest::{IngestConfig, IngestError, IngestReport, Progress};
use touchline_sim::{SimulateOptions, Written};
use touchline_store::{CollectionSystem, Store, StoreInfo, TableName, VerifyReport};
use touchline_train::{Batches, Metrics, RunEvent, RunPlan, ScoreReport, ScoreWindow, TrainConfig};
use touchline_transforms::{
    DatasetStats, DrawOptions, DrawReport, EpisodeFilter, PairSpec, QualityOptions, draw_pairs, quality_metrics,
    update_dataset_stats,
};
use touchline_viz::{RecordingSummary, Selection};

use crate::error::{DemoError, Result};
use crate::recordings::simulate_and_ingest;

/// What the demo does and where.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The output directory: `recordings/`, `cpm/`, `comparison.rrd`, `dashboard.html`.
    pub out: PathBuf,
    /// The simulated recordings (seed, demos per task).
    pub simulate: SimulateOptions,
    /// How their ingest runs.
    pub ingest: IngestConfig,
}

/// What the demo tells its caller while it runs.
#[derive(Debug)]
pub enum DemoEvent<'a> {
    /// A sentence for the user (what starts, what is kept).
    Note(String),
    /// The CPM's training, as `touchline train cpm` reports it.
    Training(RunEvent<'a>),
    /// The training ended (a progress bar can go).
    TrainingEnded,
}

/// The callback that receives [`DemoEvent`]s (it moves to the training thread and back).
pub type DemoEvents = Box<dyn FnMut(DemoEvent<'_>) + Send>;

/// The CPM of a demo run.
#[derive(Debug, Clone, Serialize)]
pub struct DemoCpm {
    /// Its last checkpoint.
    pub checkpoint: Option<PathBuf>,
    /// Its last validation.
    pub validation: Option<Metrics>,
    /// The scores it wrote (none where the store was unchanged and the CPM kept).
    pub scores: Option<ScoreReport>,
}

/// Everything the demo did.
#[derive(Debug)]
pub struct DemoReport {
    /// The recordings written.
    pub written: Vec<Written>,
    /// What ingest did with each source that went in.
    pub reports: Vec<IngestReport>,
    /// Sources that failed to ingest, with why.
    pub failures: Vec<(PathBuf, IngestError)>,
    /// The comparison table, one row per system.
    pub quality: Vec<GroupQuality>,
    /// The dataset statistics stored with the version.
    pub stats: DatasetStats,
    /// What a training job reads first: TacUMI contrastive pairs.
    pub pairs: DrawReport,
    /// The small CPM.
    pub cpm: DemoCpm,
    /// The store at the end.
    pub info: StoreInfo,
    /// Its verification.
    pub verify: VerifyReport,
    /// The comparison recording.
    pub recording: PathBuf,
    /// What it holds.
    pub recorded: RecordingSummary,
    /// The dashboard page.
    pub dashboard: PathBuf,
}

impl DemoReport {
    /// Every source went in and the store verifies.
    pub fn ok(&self) -> bool {
        self.failures.is_empty() && self.verify.ok()
    }
}

/// Runs the demo into `store` (an initialised store; running again over an unchanged store
/// changes nothing and keeps the CPM). Returns what it did and the callback.
pub async fn run_demo(
    store: &Store,
    options: &DemoOptions,
    progress: &dyn Progress,
    mut events: DemoEvents,
) -> Result<(DemoReport, DemoEvents)> {
    let recordings = options.out.join("recordings");
    events(DemoEvent::Note(format!(
        "simulating {} demos per task for every system into {}, ingesting into {}",
        options.simulate.demos_per_task,
        recordings.display(),
        store.location()
    )));
    let ingested = simulate_and_ingest(&recordings, store, &options.simulate, &options.ingest, progress).await?;
    let quality_run = quality_metrics(store, &QualityOptions::default()).await?;
    let quality = aggregate(&quality_run, GroupBy::System)?;
    let stats = update_dataset_stats(store).await?.stats;
    // What a CPM training job would read first: TacUMI contrastive pairs (4 batches of 64).
    let pair_spec = PairSpec {
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..Default::default()
        },
        ..Default::default()
    };
    let draw = DrawOptions {
        limit: Some(4),
        ..DrawOptions::default()
    };
    let pairs = draw_pairs(store.snapshot(None).await?, pair_spec.clone(), &draw, None).await?;
    let unchanged = ingested.reports.iter().all(|r| r.already_present);
    let (cpm, events) = cpm(store, &options.out.join("cpm"), pair_spec.episodes, unchanged, events).await?;
    let info = store.info(None).await?;
    let verify = store.verify(None).await?;
    // The paper's comparison as a recording (every episode, images of one per system) and
    // the dashboard, whose drill-downs link the recording.
    let recording = options.out.join("comparison.rrd");
    let selection = Selection {
        image_episodes_per_system: 1,
        ..Default::default()
    };
    let recorded = touchline_viz::write_recording(&store.snapshot(None).await?, &selection, &recording).await?;
    let dashboard = options.out.join("dashboard.html");
    touchline_viz::write_dashboard(store, None, &dashboard, Some("comparison.rrd".into())).await?;
    let report = DemoReport {
        written: ingested.written,
        reports: ingested.reports,
        failures: ingested.failures,
        quality,
        stats,
        pairs,
        cpm,
        info,
        verify,
        recording,
        recorded,
        dashboard,
    };
    Ok((report, events))
}

/// A small CPM trained on the TacUMI pairs (a held-out fifth for validation), then the
/// feasibility scores of every TacUMI frame against its neighbours; over an unchanged store
/// that already has scores, the CPM of the last run is kept.
async fn cpm(
    store: &Store,
    dir: &Path,
    episodes: EpisodeFilter,
    unchanged: bool,
    mut events: DemoEvents,
) -> Result<(DemoCpm, DemoEvents)> {
    let latest_path = dir.join("checkpoints/latest");
    let has_scores = store
        .snapshot(None)
        .await?
        .scan_table(&TableName::Scores)
        .await?
        .iter()
        .any(|b| b.num_rows() > 0);
    let latest = |path: &Path| -> Result<Option<PathBuf>> {
        match std::fs::read_to_string(path) {
            Ok(name) => Ok(Some(dir.join("checkpoints").join(name.trim()))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(DemoError::Io {
                path: path.to_owned(),
                source,
            }),
        }
    };
    if unchanged && has_scores && latest_path.is_file() {
        events(DemoEvent::Note(format!(
            "the store is unchanged: keeping the CPM in {} and its scores",
            dir.display()
        )));
        let cpm = DemoCpm {
            checkpoint: latest(&latest_path)?,
            validation: last_validation(&dir.join("metrics.jsonl")),
            scores: None,
        };
        return Ok((cpm, events));
    }
    let mut config = TrainConfig::demo();
    config.spec.episodes = episodes;
    events(DemoEvent::Note(format!(
        "training a small CPM on the TacUMI pairs into {}",
        dir.display()
    )));
    let (batches, train_dir) = (Batches::Store(store.clone()), dir.to_owned());
    // Training is minutes of CPU on burn's own threads: a thread of its own, not a CPU task.
    let (validation, events) = tokio::task::spawn_blocking(move || {
        let plan = RunPlan {
            out: &train_dir,
            resume: None,
            max_steps: None,
        };
        let outcome = touchline_train::train_cpm(&batches, config, plan, &mut |event| {
            events(DemoEvent::Training(event));
        });
        (outcome, events)
    })
    .await
    .map_err(|e| DemoError::Thread {
        stage: "training the CPM",
        reason: e.to_string(),
    })?;
    let mut events = events;
    events(DemoEvent::TrainingEnded);
    let validation = validation?;
    let checkpoint = latest(&latest_path)?.ok_or_else(|| DemoError::Io {
        path: latest_path.clone(),
        source: std::io::Error::new(std::io::ErrorKind::NotFound, "training wrote no checkpoint"),
    })?;
    let window = ScoreWindow { steps: 6, hz: 10.0 };
    let scores = touchline_train::score_checkpoint(store, &checkpoint, &[], window).await?;
    let cpm = DemoCpm {
        checkpoint: Some(checkpoint),
        validation,
        scores: Some(scores),
    };
    Ok((cpm, events))
}

/// The last validation line of a run's metrics.
fn last_validation(path: &Path) -> Option<Metrics> {
    std::fs::read_to_string(path)
        .ok()?
        .lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<Metrics>(l).ok())
        .find(|m| m.kind == "validation")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_validation_line_is_read_and_other_lines_are_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let line = |kind: &str, step: u64| serde_json::json!({"kind": kind, "step": step, "epoch": 1, "loss": 1.0, "logit_scale": 14.3});
        let text = format!(
            "{}\n{}\nnot json\n{}\n",
            line("validation", 10),
            line("validation", 20),
            line("train", 30)
        );
        std::fs::write(&path, text).unwrap();
        match last_validation(&path) {
            Some(m) => assert_eq!((m.kind.as_str(), m.step), ("validation", 20)),
            None => panic!("no validation line found in {}", path.display()),
        }
        assert!(last_validation(&dir.path().join("absent.jsonl")).is_none());
    }
}
