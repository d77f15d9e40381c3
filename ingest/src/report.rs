//! What an ingest did, for the summary table, and progress reporting.

use serde::Serialize;
use touchline_store::{CollectionSystem, EpisodeRecord};

use crate::sink::SourceInfo;

/// Progress of a long step; the CLI draws bars, tests ignore it.
pub trait Progress: Send + Sync {
    fn start(&self, label: &str, total: u64);
    fn advance(&self, n: u64);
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

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    pub id: String,
    pub frames: u32,
    pub duration_s: f64,
    pub valid: bool,
    pub reason: Option<String>,
}

/// The summary of one source's ingest.
#[derive(Debug, Clone, Serialize)]
pub struct IngestReport {
    pub source: String,
    pub sha256: String,
    pub system: CollectionSystem,
    pub bytes: u64,
    pub episodes: Vec<EpisodeSummary>,
    /// Channels or features that were not read, with why.
    pub skipped_channels: Vec<String>,
    pub warnings: Vec<String>,
    /// Choices made for the user (detected topics, ...).
    pub notes: Vec<String>,
    /// The version committed, or the one that already held this source.
    pub version: Option<u64>,
    pub already_present: bool,
}

impl IngestReport {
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

    pub fn add_episode(&mut self, record: &EpisodeRecord) {
        self.episodes.push(EpisodeSummary {
            id: record.id.to_string(),
            frames: record.frame_count,
            duration_s: record.duration_s,
            valid: record.valid,
            reason: record.invalid_reason.clone(),
        });
    }

    pub fn frames(&self) -> u64 {
        self.episodes.iter().map(|e| u64::from(e.frames)).sum()
    }

    pub fn duration_s(&self) -> f64 {
        self.episodes.iter().map(|e| e.duration_s).sum()
    }
}
