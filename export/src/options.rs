//! What an export takes (the selection, where it goes) and what it reports; the selection
//! itself, shared by every format.

use std::path::{Path, PathBuf};

use touchline_store::{EpisodeQuery, EpisodeRecord, EpisodeSelection, Lineage, Snapshot, UseKind, UseRecord};

use crate::error::Result;
use crate::layout::{Encode, ImageSize};

/// What to export and where.
#[derive(Debug, Clone, Default)]
pub struct ExportOptions {
    /// The dataset directory to create.
    pub out: PathBuf,
    /// Replace `out` if it exists and is not empty.
    pub overwrite: bool,
    /// Only episodes this selection picks (docs/QUERY.md).
    pub selection: Option<EpisodeQuery>,
    /// Only these systems (empty: all).
    pub systems: Vec<String>,
    /// Only these tasks (empty: all).
    pub tasks: Vec<String>,
    /// Only these episode ids (empty: all).
    pub episodes: Vec<String>,
    /// The resolution of image features.
    pub image_size: ImageSize,
    /// How streams without a recorded video are written (PNG images or AV1 video).
    pub encode: Encode,
}

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportReport {
    /// The dataset directory.
    pub out: PathBuf,
    /// The store version exported.
    pub version: u64,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: u64,
    /// Bytes of all files written.
    pub bytes: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Tasks, in task_index order.
    pub tasks: Vec<String>,
    /// info.json's `robot_type`.
    pub robot_type: Option<String>,
    /// The feature keys of info.json.
    pub features: Vec<String>,
    /// What a user should know: streams exported from training copies, derived vectors.
    pub notes: Vec<String>,
    /// The store, version and episodes it was made from (also in the export's own metadata,
    /// and registered with the store: `touchline lineage`).
    pub lineage: Lineage,
}

/// The lineage an export of `selected` from `snapshot` records.
pub(crate) fn lineage_of(snapshot: &Snapshot, selected: &[EpisodeRecord]) -> Lineage {
    Lineage {
        store: snapshot.store().location().to_owned(),
        version: snapshot.version(),
        episodes: selected.iter().map(|e| e.id.clone()).collect(),
        spec_sha256: None,
    }
}

/// Registers the export at `out` with the store it was made from. The export is written by
/// then: a registration that fails becomes a note, not a failed export.
pub(crate) async fn register(
    snapshot: &Snapshot,
    kind: UseKind,
    out: &Path,
    lineage: &Lineage,
    notes: &mut Vec<String>,
) {
    let location = std::path::absolute(out).unwrap_or_else(|_| out.to_owned());
    let record = UseRecord::new(kind, location.display().to_string(), lineage.clone());
    if let Err(e) = snapshot.store().register_use(&record).await {
        notes.push(format!(
            "not registered with the store ({}); the export records its lineage itself",
            touchline_store::error_line(&e)
        ));
    }
}

/// The selected episodes of `snapshot`, in the store's order (the selection every command
/// shares, [`touchline_store::EpisodeSelection`]).
pub fn select_episodes(
    snapshot_episodes: &[EpisodeRecord],
    version: u64,
    options: &ExportOptions,
) -> Result<Vec<EpisodeRecord>> {
    let selection = EpisodeSelection {
        query: options.selection.clone(),
        systems: options.systems.clone(),
        tasks: options.tasks.clone(),
        episodes: options.episodes.clone(),
    };
    Ok(selection
        .select(snapshot_episodes, version)?
        .into_iter()
        .cloned()
        .collect())
}
