//! One source in, one commit out: detection of the collection system, idempotency by the
//! source's sha256, and the reader that fits.

use std::path::{Path, PathBuf};

use touchline_store::{CollectionSystem, CommitOutcome, Store};

use crate::config::IngestConfig;
use crate::error::{IngestError, Result};
use crate::plausible::Plausible;
use crate::report::{IngestReport, Progress};
use crate::sink::{SourceInfo, StoreSink};
use crate::systems::SourceKind;
use crate::{lerobot, slam_umi, vr_teleop};

/// What a path is, from its layout (never its name alone).
pub fn detect(path: &Path) -> Result<SourceKind> {
    // Before anything opens it: a FIFO would block the reader.
    crate::sink::check_regular(path)?;
    if lerobot::dataset_root(path).is_some() {
        return Ok(SourceKind::LeRobot);
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    if path.is_file() {
        if name.ends_with(".mcap") {
            return Ok(SourceKind::Bag);
        }
        if name.ends_with(".zip") {
            return Ok(SourceKind::ReplayBuffer);
        }
        if name == "camera_trajectory.csv" {
            return Ok(SourceKind::Trajectory);
        }
        return Err(IngestError::UnknownSource { path: path.to_owned() });
    }
    if path.join(".zgroup").exists() && (path.join("meta/episode_ends").exists() || path.join("data").exists()) {
        return Ok(SourceKind::ReplayBuffer);
    }
    if path.join("camera_trajectory.csv").exists() {
        return Ok(SourceKind::Trajectory);
    }
    let has_mcap = std::fs::read_dir(path)
        .map_err(|e| IngestError::io(path, e))?
        .flatten()
        .any(|e| e.path().extension().is_some_and(|x| x == "mcap"));
    if has_mcap {
        return Ok(SourceKind::Bag);
    }
    Err(IngestError::UnknownSource { path: path.to_owned() })
}

fn source_of(kind: SourceKind, path: &Path) -> Result<(SourceInfo, Vec<PathBuf>)> {
    Ok(match kind {
        SourceKind::LeRobot => (lerobot::dataset_source(path)?, Vec::new()),
        SourceKind::ReplayBuffer => (slam_umi::replay_buffer_source(path)?, Vec::new()),
        SourceKind::Trajectory => (slam_umi::trajectory_source(path)?.1, Vec::new()),
        SourceKind::Bag => {
            let (mcaps, source) = vr_teleop::bag_source(path)?;
            (source, mcaps)
        }
    })
}

/// Runs `work` (file reading, hashing, decoding: CPU and blocking I/O) as a long CPU task
/// ([`touchline_store::spawn_cpu_long`]: at most one fewer at once than the cores, so that a
/// server's short CPU work always finds a core), off the async runtime's workers, forwarding
/// its progress events to `progress` on the caller's task.
async fn off_runtime<T: Send + 'static>(
    path: &Path,
    progress: &dyn Progress,
    work: impl FnOnce(&dyn Progress) -> Result<T> + Send + 'static,
) -> Result<T> {
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let mut task = touchline_store::spawn_cpu_long("reading a recording", move || work(&Forward(tx)));
    let joined = loop {
        tokio::select! {
            Some(event) = rx.recv() => event.apply(progress),
            joined = &mut task => break joined,
        }
    };
    while let Ok(event) = rx.try_recv() {
        event.apply(progress);
    }
    joined.map_err(|source| IngestError::Worker {
        path: path.to_owned(),
        source: Box::new(source),
    })?
}

enum Event {
    Start(String, u64),
    Advance(u64),
    Finish,
}

impl Event {
    fn apply(self, progress: &dyn Progress) {
        match self {
            Event::Start(label, total) => progress.start(&label, total),
            Event::Advance(n) => progress.advance(n),
            Event::Finish => progress.finish(),
        }
    }
}

/// Progress of a blocking task, sent to the task that awaits it.
struct Forward(tokio::sync::mpsc::UnboundedSender<Event>);

impl Progress for Forward {
    // A closed channel means the awaiting task is gone: nobody is watching.
    fn start(&self, label: &str, total: u64) {
        let _ = self.0.send(Event::Start(label.to_owned(), total));
    }
    fn advance(&self, n: u64) {
        let _ = self.0.send(Event::Advance(n));
    }
    fn finish(&self) {
        let _ = self.0.send(Event::Finish);
    }
}

/// Ingests one source as one commit. `system` (when given) must match what the files are.
/// The same bytes ingested again change nothing and say so (`already_present`). Reading,
/// hashing and decoding run as CPU tasks, at most one per core at a time.
pub async fn ingest_path(
    store: &Store,
    path: &Path,
    system: Option<CollectionSystem>,
    config: &IngestConfig,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    let owned = path.to_owned();
    let (kind, source, mcaps) = off_runtime(path, progress, move |_| {
        let kind = detect(&owned)?;
        let (source, mcaps) = source_of(kind, &owned)?;
        Ok((kind, source, mcaps))
    })
    .await?;
    if let Some(claimed) = system
        && let Some(reason) = config.systems().refuse(claimed, kind)
    {
        return Err(IngestError::WrongSystem {
            path: path.to_owned(),
            expected: claimed.to_string(),
            reason,
        });
    }
    // The readers file episodes under the claimed system, else by the recording itself.
    let config = IngestConfig {
        system,
        ..config.clone()
    };
    let config = &config;
    let system = system.unwrap_or(kind.system());
    let latest = store.snapshot(None).await?;
    if let Some(existing) = latest.manifest().source(&source.sha256) {
        let mut report = IngestReport::new(&source, system);
        report.version = Some(existing.added_in);
        report.already_present = true;
        // The summary shows the episodes the store already holds for these bytes.
        let ids: std::collections::HashSet<_> = existing.episodes.iter().collect();
        for record in latest.episodes().await?.iter().filter(|e| ids.contains(&e.id)) {
            report.add_episode(record);
        }
        report.notes.push(format!(
            "already ingested in version {} ({} episodes): nothing to do",
            existing.added_in,
            existing.episodes.len()
        ));
        return Ok(report);
    }
    let mut sink = StoreSink::begin(store).await?;
    let upload = config.upload.clone();
    let (owned, config, read_source) = (path.to_owned(), config.clone(), source.clone());
    let (mut report, sink) = off_runtime(path, progress, move |progress| {
        let (path, source, config) = (owned.as_path(), &read_source, &config);
        let mut checked = Plausible::new(&mut sink, path, &config.limits);
        let checked = &mut checked;
        let report = match kind {
            SourceKind::LeRobot => lerobot::read_dataset(path, source, config, checked, progress)?,
            SourceKind::ReplayBuffer => slam_umi::read_replay_buffer(path, source, config, checked, progress)?,
            SourceKind::Trajectory => {
                let (dir, _) = slam_umi::trajectory_source(path)?;
                slam_umi::read_trajectory(&dir, source, config, checked)?
            }
            SourceKind::Bag => vr_teleop::read_bag_source(path, &mcaps, source, config, checked, progress)?,
        };
        Ok((report, sink))
    })
    .await?;
    // The summary shows what is stored: the plausibility checks may have flagged episodes
    // after the reader counted them.
    report.episodes.clear();
    for record in sink.episodes() {
        report.add_episode(record);
    }
    let ids = sink.episodes().iter().map(|e| e.id.clone()).collect();
    let system = report.system;
    let message = format!("ingest {} {} ({} episodes)", system, source.name, report.episodes.len());
    let mut record = source.record(system, ids);
    record.upload = upload;
    match sink.commit(record, message).await? {
        CommitOutcome::Committed { version } => report.version = Some(version),
        CommitOutcome::AlreadyPresent { version, .. } => {
            report.version = Some(version);
            report.already_present = true;
            report.notes.push(format!(
                "a concurrent ingest committed the same bytes in version {version}"
            ));
        }
    }
    Ok(report)
}

/// Ingests every path in turn, each as [`ingest_path`] does; a failure does not stop the
/// others. Returns each path's outcome, in order.
pub async fn ingest_paths(
    store: &Store,
    paths: &[PathBuf],
    system: Option<CollectionSystem>,
    config: &IngestConfig,
    progress: &dyn Progress,
) -> Vec<Result<IngestReport>> {
    let mut outcomes = Vec::with_capacity(paths.len());
    for path in paths {
        outcomes.push(ingest_path(store, path, system, config, progress).await);
    }
    outcomes
}
