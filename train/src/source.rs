//! [`BatchSource`] over a local store: the same sampler the service streams from.

use std::sync::Arc;

use arrow::array::RecordBatch;
use futures::StreamExt;
use touchline_store::{Lineage, Store};
use touchline_transforms::{PairSampler, PairSpec};

use crate::error::{Result, TrainError, invalid};
use crate::trainer::BatchSource;

/// What a [`LocalSource`]'s sampler keeps of decoded frames (1 GiB: the demo's TacUMI
/// images at 64 px are 44 MB; 7,000 images at 224 px).
pub const FRAME_CACHE_BYTES: usize = 1 << 30;

/// Pair batches drawn in process from a store snapshot.
#[derive(Debug)]
pub struct LocalSource {
    sampler: Arc<PairSampler>,
    runtime: tokio::runtime::Runtime,
    version: u64,
    store: String,
}

impl LocalSource {
    /// Opens `version` (latest: `None`) of `store` and builds the sampler of `spec`.
    pub fn new(store: &Store, version: Option<u64>, spec: PairSpec) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| invalid("runtime", "a tokio runtime", e))?;
        let (sampler, version) = runtime.block_on(async {
            let snapshot = store.snapshot(version).await?;
            let version = snapshot.version();
            Ok::<_, TrainError>((PairSampler::new(snapshot, spec).await?, version))
        })?;
        // A run draws every frame once an epoch: its images, embeddings and force fields
        // are read and decoded once, not once per epoch (most of a small CPM's step).
        sampler.set_frame_cache(FRAME_CACHE_BYTES);
        Ok(LocalSource {
            sampler: Arc::new(sampler),
            runtime,
            version,
            store: store.location().to_owned(),
        })
    }

    /// The sampler (its normaliser, layout and the episodes it left out).
    pub fn sampler(&self) -> &Arc<PairSampler> {
        &self.sampler
    }

    /// Runs `future` on this source's runtime (for [`crate::episode_scores`] and the like).
    pub fn block_on<F: std::future::Future>(&self, future: F) -> F::Output {
        self.runtime.block_on(future)
    }
}

impl BatchSource for LocalSource {
    fn epoch(&mut self, epoch: u32, start: usize) -> Result<Box<dyn Iterator<Item = Result<RecordBatch>> + '_>> {
        let plan = Arc::new(self.sampler.plan(epoch)?);
        let batches: Vec<_> = self.sampler.shard(&plan, 0, 1)?.into_iter().skip(start).collect();
        // Two batches in flight: the next is assembled while the model trains on this one.
        let mut stream = self.sampler.stream(plan, batches, 2);
        let runtime = &self.runtime;
        Ok(Box::new(std::iter::from_fn(move || {
            runtime.block_on(stream.next()).map(|r| r.map_err(TrainError::from))
        })))
    }

    fn batches_per_epoch(&mut self) -> Result<usize> {
        let plan = self.sampler.plan(0)?;
        Ok(self.sampler.shard(&plan, 0, 1)?.len())
    }

    fn version(&self) -> Option<u64> {
        Some(self.version)
    }

    fn lineage(&self) -> Option<Lineage> {
        Some(Lineage {
            store: self.store.clone(),
            version: self.version,
            episodes: self.sampler.episode_ids(),
            spec_sha256: Some(spec_sha256(self.sampler.spec())),
        })
    }
}

/// sha256 of the spec's JSON (its fields in declaration order, so one spec gives one hash).
pub(crate) fn spec_sha256(spec: &PairSpec) -> String {
    use sha2::Digest as _;
    let json = serde_json::to_vec(spec).unwrap_or_default();
    hex::encode(sha2::Sha256::digest(&json))
}
