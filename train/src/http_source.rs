//! [`BatchSource`] over the service: pair batches from `POST /v1/batches`, drawn by the
//! server's sampler exactly as [`crate::LocalSource`] draws them in process.

use arrow::array::RecordBatch;
use futures::StreamExt as _;
use touchline_client::{BatchRequest, Client, ClientError, Cursor};
use touchline_transforms::PairSpec;

use crate::error::Result;
use crate::trainer::BatchSource;

/// Pair batches streamed from a server, on the caller's runtime (the trainer is synchronous:
/// it blocks on the runtime between steps, so it must run off the runtime's own threads).
#[derive(Debug)]
pub struct HttpSource {
    client: Client,
    spec: PairSpec,
    version: Option<u64>,
    episodes: Option<Vec<touchline_store::EpisodeId>>,
    runtime: tokio::runtime::Handle,
}

impl HttpSource {
    /// Batches of `spec` from the server `client` talks to; the store version is pinned by
    /// the first answer (every epoch draws from the same data).
    pub fn new(client: Client, spec: PairSpec, runtime: tokio::runtime::Handle) -> Self {
        HttpSource {
            client,
            spec,
            version: None,
            episodes: None,
            runtime,
        }
    }

    fn request(&self, epoch: u32, start: usize, limit: Option<usize>) -> BatchRequest {
        BatchRequest {
            spec: self.spec.clone(),
            cursor: Cursor {
                version: self.version,
                epoch,
                rank: 0,
                world_size: 1,
                start_batch: start,
                limit,
            },
        }
    }
}

impl BatchSource for HttpSource {
    fn epoch(&mut self, epoch: u32, start: usize) -> Result<Box<dyn Iterator<Item = Result<RecordBatch>> + '_>> {
        let request = self.request(epoch, start, None);
        let mut stream = self.runtime.block_on(self.client.batches(&request))?;
        let runtime = self.runtime.clone();
        Ok(Box::new(std::iter::from_fn(move || {
            runtime.block_on(stream.next()).map(|r| r.map_err(Into::into))
        })))
    }

    fn batches_per_epoch(&mut self) -> Result<usize> {
        let request = self.request(0, 0, Some(0));
        let response = self.runtime.block_on(self.client.batch_bytes(&request))?;
        let header = |name: &str| {
            response
                .headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.parse::<u64>().ok())
        };
        if self.version.is_none() {
            self.version = header("x-touchline-version");
        }
        let batches = header("x-touchline-shard-batches").ok_or_else(|| ClientError::Remote {
            status: response.status().as_u16(),
            message: "the answer has no x-touchline-shard-batches header".into(),
        })?;
        // The stream's schema names the episodes the spec resolved to (`touchline.pairs`):
        // the run's lineage. An answer without it leaves the lineage unknown, not the run.
        if self.episodes.is_none()
            && let Ok(body) = self.runtime.block_on(response.bytes())
        {
            self.episodes = resolved_episodes(&body);
        }
        Ok(usize::try_from(batches).unwrap_or(usize::MAX))
    }

    fn version(&self) -> Option<u64> {
        self.version
    }

    fn lineage(&self) -> Option<touchline_store::Lineage> {
        Some(touchline_store::Lineage {
            store: self.client.base_url().to_owned(),
            version: self.version?,
            episodes: self.episodes.clone()?,
            spec_sha256: Some(crate::source::spec_sha256(&self.spec)),
        })
    }
}

/// The episode ids in an Arrow IPC stream's `touchline.pairs` schema metadata.
fn resolved_episodes(body: &[u8]) -> Option<Vec<touchline_store::EpisodeId>> {
    let reader = arrow::ipc::reader::StreamReader::try_new(std::io::Cursor::new(body), None).ok()?;
    let pairs: serde_json::Value = serde_json::from_str(reader.schema().metadata().get("touchline.pairs")?).ok()?;
    pairs
        .get("episodes")?
        .as_array()?
        .iter()
        .map(|id| touchline_store::EpisodeId::new(id.as_str()?).ok())
        .collect()
}
