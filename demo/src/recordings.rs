//! The demo's recordings: every system's sample recordings written by the simulator, then
//! ingested into the store, each failure kept beside the reports of the sources that went in.
//! Here, above both crates, so that the simulator does not depend on ingest.

use std::path::{Path, PathBuf};

use touchline_ingest::{IngestConfig, IngestError, IngestReport, Progress, ingest_paths};
use touchline_sim::{SimulateOptions, Written, simulate};
use touchline_store::Store;

use crate::error::{DemoError, Result};

/// The recordings written and what their ingest did.
#[derive(Debug)]
pub struct DemoIngest {
    /// The recordings written.
    pub written: Vec<Written>,
    /// What ingest did with each source that went in.
    pub reports: Vec<IngestReport>,
    /// Sources that failed to ingest, with why (the others went in).
    pub failures: Vec<(PathBuf, IngestError)>,
}

/// Writes the sample recordings of `options` under `recordings` (on a thread of its own: the
/// simulator runs its encoders on one plain thread per core) and ingests each into `store`.
pub async fn simulate_and_ingest(
    recordings: &Path,
    store: &Store,
    options: &SimulateOptions,
    ingest: &IngestConfig,
    progress: &dyn Progress,
) -> Result<DemoIngest> {
    let (dir, simulate_options) = (recordings.to_owned(), options.clone());
    let written = tokio::task::spawn_blocking(move || simulate(&dir, &simulate_options))
        .await
        .map_err(|e| DemoError::Thread {
            stage: "the simulator",
            reason: e.to_string(),
        })?
        .map_err(|source| DemoError::Simulate {
            path: recordings.to_owned(),
            source,
        })?;
    let paths: Vec<PathBuf> = written.iter().map(|w| w.path.clone()).collect();
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for (path, outcome) in paths
        .iter()
        .zip(ingest_paths(store, &paths, None, ingest, progress).await)
    {
        match outcome {
            Ok(report) => reports.push(report),
            Err(error) => failures.push((path.clone(), error)),
        }
    }
    Ok(DemoIngest {
        written,
        reports,
        failures,
    })
}
