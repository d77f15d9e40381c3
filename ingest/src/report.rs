//! What an ingest did, for the summary table, and progress reporting.

use serde::Serialize;
use touchline_store::{CollectionSystem, EpisodeRecord};

use crate::sink::SourceInfo;

/// Progress of a long step; the CLI draws bars, tests ignore it.
pub trait Progress: Send + Sync {
    /// A step of `total` units begins.
    fn start(&self, label: &str, total: u64);
    /// `n` more units are done.
    fn advance(&self, n: u64);
    /// The step is over.
    fn finish(&self);
}

/// Reports nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _label: &str, _total: u64) {}
    fn advance(&self, _n: u64) {}
    fn finish(&self) {}
}

/// One episode as the summary shows it.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    /// Its id.
    pub id: String,
    /// Its frames.
    pub frames: u32,
    /// Its length (s).
    pub duration_s: f64,
    /// Whether it is valid data.
    pub valid: bool,
    /// Why not, where invalid.
    pub reason: Option<String>,
}

/// The summary of one source's ingest.
#[derive(Debug, Clone, Serialize)]
pub struct IngestReport {
    /// The recording's path.
    pub source: String,
    /// Its sha256 (its identity).
    pub sha256: String,
    /// The system that recorded it.
    pub system: CollectionSystem,
    /// Bytes read.
    pub bytes: u64,
    /// The episodes it became.
    pub episodes: Vec<EpisodeSummary>,
    /// Channels or features that were not read, with why.
    pub skipped_channels: Vec<String>,
    /// What was odd but not wrong.
    pub warnings: Vec<String>,
    /// Choices made for the user (detected topics, ...).
    pub notes: Vec<String>,
    /// The version committed, or the one that already held this source.
    pub version: Option<u64>,
    /// Whether the same bytes were already in the store (nothing was written).
    pub already_present: bool,
}

impl IngestReport {
    /// An empty report of `source`.
    pub fn new(source: &SourceInfo, system: CollectionSystem) -> Self {
        IngestReport {
            source: source.root.display().to_string(),
            sha256: source.sha256.clone(),
            system,
            bytes: source.bytes,
            episodes: Vec::new(),
            skipped_channels: Vec::new(),
            warnings: Vec::new(),
            notes: Vec::new(),
            version: None,
            already_present: false,
        }
    }

    /// Counts one episode written.
    pub fn add_episode(&mut self, record: &EpisodeRecord) {
        self.episodes.push(EpisodeSummary {
            id: record.id.to_string(),
            frames: record.frame_count,
            duration_s: record.duration_s,
            valid: record.valid,
            reason: record.invalid_reason.clone(),
        });
    }

    /// Frames over all episodes.
    pub fn frames(&self) -> u64 {
        self.episodes.iter().map(|e| u64::from(e.frames)).sum()
    }

    /// Recorded seconds over all episodes.
    pub fn duration_s(&self) -> f64 {
        self.episodes.iter().map(|e| e.duration_s).sum()
    }
}
