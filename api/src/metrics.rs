//! `/metrics` in the Prometheus text format: requests by route and status, bytes in and out,
//! the time to assemble a batch, batch streams open, and jobs by state (counted from the
//! database at scrape time, so every replica reports the same).

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::error::Result;
use crate::state::Service;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    method: String,
    route: String,
    status: u16,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct JobLabels {
    state: String,
}

/// The service's metrics.
#[derive(Debug)]
pub(crate) struct Metrics {
    registry: Registry,
    requests: Family<RequestLabels, Counter>,
    request_seconds: Histogram,
    pub(crate) upload_bytes: Counter,
    pub(crate) batch_bytes: Counter,
    pub(crate) batches: Counter,
    pub(crate) batch_seconds: Histogram,
    pub(crate) streams_open: Gauge,
    jobs: Family<JobLabels, Gauge>,
}

impl Metrics {
    pub(crate) fn new() -> Self {
        let mut registry = Registry::with_prefix("touchline");
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register("http_requests", "HTTP requests answered", requests.clone());
        let request_seconds = Histogram::new(exponential_buckets(0.0005, 2.0, 18));
        registry.register(
            "http_request_duration_seconds",
            "Time to the response's head",
            request_seconds.clone(),
        );
        let upload_bytes = Counter::default();
        registry.register("upload_bytes", "Bytes of uploads received", upload_bytes.clone());
        let batch_bytes = Counter::default();
        registry.register("batch_bytes", "Bytes of Arrow batch streams sent", batch_bytes.clone());
        let batches = Counter::default();
        registry.register("batches", "Training batches sent", batches.clone());
        let batch_seconds = Histogram::new(exponential_buckets(0.001, 2.0, 16));
        registry.register(
            "batch_latency_seconds",
            "Time from asking the sampler for a batch to having it encoded",
            batch_seconds.clone(),
        );
        let streams_open = Gauge::default();
        registry.register("batch_streams_open", "Batch streams being served", streams_open.clone());
        let jobs = Family::<JobLabels, Gauge>::default();
        registry.register("jobs", "Ingest jobs by state", jobs.clone());
        Metrics {
            registry,
            requests,
            request_seconds,
            upload_bytes,
            batch_bytes,
            batches,
            batch_seconds,
            streams_open,
            jobs,
        }
    }
}

/// Counts every request by its route pattern (not its path: ids would explode the labels).
pub(crate) async fn track(State(service): State<Service>, request: Request, next: Next) -> Response {
    let method = request.method().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let started = Instant::now();
    let response = next.run(request).await;
    let metrics = &service.0.metrics;
    metrics.request_seconds.observe(started.elapsed().as_secs_f64());
    metrics
        .requests
        .get_or_create(&RequestLabels {
            method,
            route,
            status: response.status().as_u16(),
        })
        .inc();
    response
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "operation",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
pub(crate) async fn metrics(State(service): State<Service>) -> Result<Response> {
    let metrics = &service.0.metrics;
    for (state, n) in service.0.db.job_counts().await? {
        metrics
            .jobs
            .get_or_create(&JobLabels {
                state: state.as_str().to_owned(),
            })
            .set(n);
    }
    let mut text = String::new();
    prometheus_client::encoding::text::encode(&mut text, &metrics.registry)
        .map_err(|_| crate::error::ApiError::BadRequest("metrics could not be encoded".into()))?;
    Ok((
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}
