//! `POST /v1/batches`: the pair sampler's batches as one Arrow IPC stream. The body is the
//! pair spec of `touchline pairs --spec` with the draw's coordinates beside it (store
//! version, epoch, rank, world size, `start_batch`, `limit`), so the same body gives the same
//! bytes from any replica, and `start_batch = k` gives exactly the batches from k on.
//! Batches are assembled at most `batches_in_flight` ahead of the client, so a slow client
//! holds little memory, and a client that goes away stops the work for it.

use std::sync::Arc;
use std::time::Instant;

use arrow::ipc::writer::StreamWriter;
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures::StreamExt as _;
use serde::{Deserialize, Serialize};
use touchline_transforms::PairSpec;
use utoipa::ToSchema;

use crate::error::{ApiError, ErrorBody, Result};
use crate::state::{Reader, Service};

/// The media type of the answer.
pub const ARROW_STREAM: &str = "application/vnd.apache.arrow.stream";

/// Where in which epoch a stream of batches starts, beside the pair spec.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Cursor {
    /// The store version to draw from (default: the latest when the request arrives; give
    /// it for byte-identical answers across time).
    #[serde(default)]
    pub version: Option<u64>,
    /// The epoch (draws and the noising fraction depend on it).
    #[serde(default)]
    pub epoch: u32,
    /// This rank: it gets the batches b with b mod world_size = rank.
    #[serde(default)]
    pub rank: usize,
    /// Ranks sharing the epoch.
    #[serde(default = "one")]
    pub world_size: usize,
    /// The first batch of this rank's shard to send (resume after a dropped connection).
    #[serde(default)]
    pub start_batch: usize,
    /// At most this many batches.
    #[serde(default)]
    pub limit: Option<usize>,
}

fn one() -> usize {
    1
}

impl Default for Cursor {
    fn default() -> Self {
        Cursor {
            version: None,
            epoch: 0,
            rank: 0,
            world_size: 1,
            start_batch: 0,
            limit: None,
        }
    }
}

/// A batch request: a pair spec and a cursor, as one JSON object.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BatchRequest {
    /// What to sample.
    pub spec: PairSpec,
    /// Where to start.
    pub cursor: Cursor,
}

const CURSOR_FIELDS: [&str; 6] = ["version", "epoch", "rank", "world_size", "start_batch", "limit"];

impl BatchRequest {
    /// Parses the JSON object: the cursor's fields, and every other field into the pair spec
    /// (which refuses fields it does not know).
    pub fn from_json(bytes: &[u8]) -> Result<Self> {
        let value: serde_json::Value =
            serde_json::from_slice(bytes).map_err(|e| ApiError::BadRequest(format!("batch request: not JSON: {e}")))?;
        let serde_json::Value::Object(mut fields) = value else {
            return Err(ApiError::BadRequest(
                "batch request: expected a JSON object (a pair spec)".into(),
            ));
        };
        let mut cursor = serde_json::Map::new();
        for name in CURSOR_FIELDS {
            if let Some(v) = fields.remove(name) {
                cursor.insert(name.to_owned(), v);
            }
        }
        let cursor: Cursor = serde_json::from_value(serde_json::Value::Object(cursor))
            .map_err(|e| ApiError::BadRequest(format!("batch request: {e}")))?;
        let spec: PairSpec = serde_json::from_value(serde_json::Value::Object(fields))
            .map_err(|e| ApiError::BadRequest(format!("batch request: pair spec: {e}")))?;
        if cursor.world_size == 0 || cursor.rank >= cursor.world_size {
            return Err(ApiError::BadRequest(format!(
                "batch request: rank {} of world_size {}: expected 0 <= rank < world_size",
                cursor.rank, cursor.world_size
            )));
        }
        Ok(BatchRequest { spec, cursor })
    }

    /// The JSON object [`Self::from_json`] reads.
    pub fn to_json(&self) -> Result<serde_json::Value> {
        let mut value =
            serde_json::to_value(&self.spec).map_err(|e| ApiError::BadRequest(format!("pair spec: {e}")))?;
        let cursor = serde_json::to_value(&self.cursor).map_err(|e| ApiError::BadRequest(format!("cursor: {e}")))?;
        if let (serde_json::Value::Object(spec), serde_json::Value::Object(cursor)) = (&mut value, cursor) {
            for (k, v) in cursor {
                if !v.is_null() {
                    spec.insert(k, v);
                }
            }
        }
        Ok(value)
    }
}

/// The request body as the OpenAPI document shows it: the pair spec's fields and the
/// cursor's side by side in one object.
#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct BatchBody {
    #[serde(flatten)]
    spec: PairSpec,
    #[serde(flatten)]
    cursor: Cursor,
}

struct IpcChunks {
    writer: StreamWriter<Vec<u8>>,
}

impl IpcChunks {
    fn take(&mut self) -> Bytes {
        Bytes::from(std::mem::take(self.writer.get_mut()))
    }
}

fn arrow_error(context: &'static str) -> impl FnOnce(arrow::error::ArrowError) -> ApiError {
    move |source| ApiError::Arrow { context, source }
}

/// Training batches: the pair sampler's batches for this spec and cursor as one Arrow IPC
/// stream (`pyarrow.ipc.open_stream` reads it). With `negatives` off (group_size 1, noise
/// none) the same stream feeds base-policy training.
#[utoipa::path(post, path = "/v1/batches", tag = "batches",
    request_body(content = BatchBody, content_type = "application/json",
        description = "A pair spec (the JSON `touchline pairs --spec` takes) with version, epoch, rank, world_size, start_batch and limit beside its fields"),
    responses(
        (status = 200, description = "Arrow IPC stream of the batches (schema in docs/FORMAT.md)", content_type = "application/vnd.apache.arrow.stream", body = Vec<u8>,
            headers(("x-touchline-version" = u64, description = "The store version drawn from"),
                    ("x-touchline-batches" = u64, description = "Batches in this answer"),
                    ("x-touchline-shard-batches" = u64, description = "Batches in this rank's whole shard"))),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 413, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn batches(State(service): State<Service>, Reader(_caller): Reader, body: Bytes) -> Result<Response> {
    let request = BatchRequest::from_json(&body)?;
    request.spec.check()?;
    let version = match request.cursor.version {
        Some(v) => v,
        None => service.0.store.latest_version().await?,
    };
    let cursor = request.cursor.clone();
    let sampler = service.sampler(version, request.spec).await?;
    let plan = Arc::new(sampler.plan(cursor.epoch)?);
    let shard = sampler.shard(&plan, cursor.rank, cursor.world_size)?;
    let shard_len = shard.len();
    let batches: Vec<_> = shard
        .into_iter()
        .skip(cursor.start_batch)
        .take(cursor.limit.unwrap_or(usize::MAX))
        .collect();
    let count = batches.len();
    let in_flight = service.0.config.batches_in_flight.max(1);
    let permit = Arc::clone(&service.0.streams)
        .acquire_owned()
        .await
        .map_err(|_| ApiError::Conflict("the server is shutting down".into()))?;
    let writer = StreamWriter::try_new(Vec::new(), &sampler.schema()).map_err(arrow_error("writing the schema"))?;
    let mut chunks = IpcChunks { writer };
    let head = chunks.take();
    // One message per batch, at most `in_flight` assembled ahead; the sender's end sees the
    // client go away (the body is dropped) and stops.
    let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<Bytes, std::io::Error>>(1);
    let metrics_service = service.clone();
    tokio::spawn(async move {
        let _permit = permit;
        let metrics = &metrics_service.0.metrics;
        metrics.streams_open.inc();
        if tx.send(Ok(head)).await.is_err() {
            metrics.streams_open.dec();
            return;
        }
        let mut stream = Box::pin(sampler.stream(plan, batches, in_flight));
        let mut asked = Instant::now();
        while let Some(batch) = stream.next().await {
            let message = batch
                .map_err(ApiError::from)
                .and_then(|batch| chunks.writer.write(&batch).map_err(arrow_error("writing a batch")))
                .map(|()| chunks.take());
            match message {
                Ok(bytes) => {
                    metrics.batch_seconds.observe(asked.elapsed().as_secs_f64());
                    metrics.batches.inc();
                    metrics.batch_bytes.inc_by(bytes.len() as u64);
                    if tx.send(Ok(bytes)).await.is_err() {
                        break;
                    }
                    asked = Instant::now();
                }
                Err(e) => {
                    // The head is sent: all that is left is to cut the stream, which the
                    // reader sees as an error, never as a short epoch.
                    tracing::error!(error = %touchline_store::error_line(&e), "batch stream failed");
                    let _ = tx
                        .send(Err(std::io::Error::other(touchline_store::error_line(&e))))
                        .await;
                    metrics.streams_open.dec();
                    return;
                }
            }
        }
        if chunks.writer.finish().is_ok() {
            let _ = tx.send(Ok(chunks.take())).await;
        }
        metrics.streams_open.dec();
    });
    let body = Body::from_stream(tokio_stream(rx));
    let mut response = (StatusCode::OK, body).into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(ARROW_STREAM));
    headers.insert("x-touchline-version", HeaderValue::from(version));
    headers.insert("x-touchline-batches", HeaderValue::from(count));
    headers.insert("x-touchline-shard-batches", HeaderValue::from(shard_len));
    Ok(response)
}

fn tokio_stream<T>(mut rx: tokio::sync::mpsc::Receiver<T>) -> impl futures::Stream<Item = T> {
    futures::stream::poll_fn(move |cx| rx.poll_recv(cx))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_body_is_a_pair_spec_with_a_cursor_beside_it() {
        let request =
            BatchRequest::from_json(br#"{"seed": 7, "batch_size": 4, "start_batch": 3, "rank": 1, "world_size": 2}"#)
                .unwrap();
        assert_eq!(request.spec.seed, 7);
        assert_eq!(request.spec.batch_size, 4);
        assert_eq!(request.cursor.start_batch, 3);
        assert_eq!((request.cursor.rank, request.cursor.world_size), (1, 2));
        let again = BatchRequest::from_json(request.to_json().unwrap().to_string().as_bytes()).unwrap();
        assert_eq!(again, request);
    }

    #[test]
    fn unknown_fields_and_bad_ranks_are_refused_by_name() {
        let err = BatchRequest::from_json(br#"{"batchsize": 4}"#).unwrap_err();
        assert!(err.to_string().contains("batchsize"), "{err}");
        let err = BatchRequest::from_json(br#"{"rank": 2, "world_size": 2}"#).unwrap_err();
        assert!(err.to_string().contains("rank 2 of world_size 2"), "{err}");
        let err = BatchRequest::from_json(b"[1]").unwrap_err();
        assert!(err.to_string().contains("expected a JSON object"), "{err}");
    }
}
