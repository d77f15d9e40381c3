//! One epoch (or one rank's shard of it) of contrastive pairs drawn from a snapshot, written
//! as an Arrow IPC stream (what `pyarrow.ipc.open_stream` reads), with how fast it went.

use std::io::Write;
use std::sync::Arc;
use std::time::Instant;

use arrow::ipc::writer::StreamWriter;
use futures::StreamExt as _;
use serde::Serialize;
use touchline_store::Snapshot;

use crate::error::{Result, TransformError};
use crate::pairs::{PairSampler, PairSpec};

/// Which part of which epoch to draw, and with how much parallelism.
#[derive(Debug, Clone)]
pub struct DrawOptions {
    /// Epoch to draw (draws and the noising fraction depend on it).
    pub epoch: u32,
    /// This process's rank: it gets the batches `b` with `b mod world_size = rank`.
    pub rank: usize,
    /// Number of ranks sharing the epoch.
    pub world_size: usize,
    /// Stop after this many batches.
    pub limit: Option<usize>,
    /// Batches assembled at once (the bytes do not depend on it).
    pub concurrency: usize,
}

impl Default for DrawOptions {
    fn default() -> Self {
        DrawOptions {
            epoch: 0,
            rank: 0,
            world_size: 1,
            limit: None,
            concurrency: 2 * std::thread::available_parallelism().map_or(1, usize::from),
        }
    }
}

/// What a draw produced.
#[derive(Debug, Clone, Serialize)]
pub struct DrawReport {
    /// The store version drawn from.
    pub version: u64,
    /// The epoch drawn.
    pub epoch: u32,
    /// This rank.
    pub rank: usize,
    /// Ranks sharing the epoch.
    pub world_size: usize,
    /// Batches assembled at once.
    pub concurrency: usize,
    /// Episodes sampled.
    pub episodes: usize,
    /// Samples in the whole epoch (all ranks).
    pub epoch_samples: usize,
    /// Batches drawn.
    pub batches: usize,
    /// Samples drawn.
    pub samples: usize,
    /// In-memory size of the batches drawn.
    pub bytes: usize,
    /// Wall time of the draw (s).
    pub seconds: f64,
    /// Samples per second.
    pub samples_per_s: f64,
    /// Megabytes of batches per second.
    pub mb_per_s: f64,
    /// Selected episodes not sampled (too short for `min_dt`), with the reason.
    pub excluded: Vec<(String, String)>,
    /// Episodes whose groups are shorter than `group_size` (too short for a whole group).
    pub shortened: Vec<String>,
}

/// Draws the batches `options` names from `snapshot` under `spec`, writing them to `out` as
/// one Arrow IPC stream when given.
pub async fn draw_pairs(
    snapshot: Snapshot,
    spec: PairSpec,
    options: &DrawOptions,
    out: Option<&mut dyn Write>,
) -> Result<DrawReport> {
    let version = snapshot.version();
    let sampler = Arc::new(PairSampler::new(snapshot, spec).await?);
    let plan = Arc::new(sampler.plan(options.epoch)?);
    let mut batches = sampler.shard(&plan, options.rank, options.world_size)?;
    if let Some(limit) = options.limit {
        batches.truncate(limit);
    }
    let arrow_error = |source| TransformError::Arrow {
        context: "writing the pair batches as an Arrow IPC stream".into(),
        source: Box::new(source),
    };
    let mut writer = match out {
        Some(out) => Some(StreamWriter::try_new(out, &sampler.schema()).map_err(arrow_error)?),
        None => None,
    };
    let started = Instant::now();
    let (mut count, mut samples, mut bytes) = (0usize, 0usize, 0usize);
    let mut stream = Box::pin(sampler.stream(Arc::clone(&plan), batches, options.concurrency));
    while let Some(batch) = stream.next().await {
        let batch = batch?;
        count += 1;
        samples += batch.num_rows();
        bytes += batch.get_array_memory_size();
        if let Some(writer) = writer.as_mut() {
            writer.write(&batch).map_err(arrow_error)?;
        }
    }
    if let Some(writer) = writer.as_mut() {
        writer.finish().map_err(arrow_error)?;
    }
    let seconds = started.elapsed().as_secs_f64();
    let ids = sampler.episode_ids();
    Ok(DrawReport {
        version,
        epoch: options.epoch,
        rank: options.rank,
        world_size: options.world_size,
        concurrency: options.concurrency,
        episodes: ids.len(),
        epoch_samples: plan.samples.len(),
        batches: count,
        samples,
        bytes,
        seconds,
        samples_per_s: samples as f64 / seconds.max(1e-9),
        mb_per_s: bytes as f64 / 1e6 / seconds.max(1e-9),
        excluded: sampler
            .excluded()
            .iter()
            .map(|(id, why)| (id.to_string(), why.clone()))
            .collect(),
        shortened: plan
            .shortened
            .iter()
            .filter_map(|&e| ids.get(e as usize).map(ToString::to_string))
            .collect(),
    })
}
