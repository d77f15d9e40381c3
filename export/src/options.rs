//! What an export takes (the selection, where it goes) and what it reports; the selection
//! itself, shared by every format.

use std::path::PathBuf;

use touchline_store::{EpisodeQuery, EpisodeRecord, EpisodeSelection};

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
