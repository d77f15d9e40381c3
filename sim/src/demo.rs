//! The demo's recordings: every system's sample recordings written, then ingested into a
//! store, each failure kept beside the reports of the sources that went in.

use std::path::{Path, PathBuf};

use touchline_ingest::{IngestConfig, IngestError, IngestReport, Progress, ingest_paths};
use touchline_store::Store;

use crate::error::{Result, SimError};
use crate::{SimulateOptions, Written, simulate};

/// What the demo simulates and how it ingests.
#[derive(Debug, Clone, Default)]
pub struct DemoOptions {
    /// The recordings to write.
    pub simulate: SimulateOptions,
    /// How to ingest them.
    pub ingest: IngestConfig,
}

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

/// Writes sample recordings of every system under `recordings` (on a blocking thread: the
/// encoders are CPU work) and ingests each into `store`.
pub async fn simulate_and_ingest(
    recordings: &Path,
    store: &Store,
    options: &DemoOptions,
    progress: &dyn Progress,
) -> Result<DemoIngest> {
    let (dir, simulate_options) = (recordings.to_owned(), options.simulate.clone());
    let written = tokio::task::spawn_blocking(move || simulate(&dir, &simulate_options))
        .await
        .map_err(|source| SimError::Worker {
            path: recordings.to_owned(),
            source,
        })??;
    let paths: Vec<PathBuf> = written.iter().map(|w| w.path.clone()).collect();
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for (path, outcome) in paths
        .iter()
        .zip(ingest_paths(store, &paths, None, &options.ingest, progress).await)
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
