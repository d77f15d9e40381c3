//! The routes, their OpenAPI document, the layers every request passes (request id,
//! tracing span, metrics, body limits, timeouts) and serving with a graceful shutdown.

use std::future::Future;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, Request};
use axum::routing::{get, patch, post};
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;
use utoipa::OpenApi as _;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};

use crate::error::{ApiError, Result};
use crate::state::Service;
use crate::{admin, batches, exports, jobs, reads, uploads};

/// Counts every request by its route pattern and status (`/metrics`).
async fn track(
    axum::extract::State(service): axum::extract::State<Service>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let method = request.method().to_string();
    let route = request
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let started = std::time::Instant::now();
    let response = next.run(request).await;
    let seconds = started.elapsed().as_secs_f64();
    service
        .0
        .metrics
        .record_request(method, route, response.status().as_u16(), seconds);
    response
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "operation",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
async fn metrics(axum::extract::State(service): axum::extract::State<Service>) -> Result<axum::response::Response> {
    use axum::response::IntoResponse as _;
    // Counted from the database at scrape time, so every replica reports the same.
    let counts = service.0.db.job_counts().await?;
    let text = service
        .0
        .metrics
        .render(counts.into_iter().map(|(state, n)| (state.as_str().to_owned(), n)))?;
    Ok((
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

/// Whether the service is up (no token needed).
#[utoipa::path(get, path = "/healthz", tag = "operation",
    responses((status = 200, description = "Serving", content_type = "text/plain", body = String)))]
async fn healthz() -> &'static str {
    "ok"
}

/// This document (no token needed).
#[utoipa::path(get, path = "/openapi.json", tag = "operation",
    responses((status = 200, description = "The OpenAPI 3 document", body = Object)))]
async fn openapi_json() -> axum::Json<utoipa::openapi::OpenApi> {
    axum::Json(openapi())
}

struct BearerScheme;

impl utoipa::Modify for BearerScheme {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

#[derive(utoipa::OpenApi)]
#[openapi(
    info(title = "touchline", description = "Uploads of visuo-tactile demonstrations, ingest jobs, reads of the versioned store, and training batches as Arrow IPC streams. Every /v1 route needs `Authorization: Bearer <token>` (roles reader < uploader < admin)."),
    paths(
        healthz, openapi_json, metrics,
        uploads::upload, uploads::create_resumable, uploads::patch_upload, uploads::get_upload,
        jobs::list_jobs, jobs::get_job, jobs::job_events,
        exports::create_export, exports::list_exports, exports::get_export, exports::download_export,
        batches::batches,
        reads::info, reads::episodes, reads::episode, reads::frames, reads::media, reads::stats,
        crate::edits::patch_episode, crate::edits::edit_selection, crate::edits::episode_lineage,
        admin::list_tokens, admin::create_token, admin::revoke_token, admin::audit,
    ),
    modifiers(&BearerScheme),
    tags(
        (name = "uploads", description = "Recordings in"),
        (name = "jobs", description = "Ingest jobs"),
        (name = "exports", description = "Datasets out: LeRobot and UMI exports of a selection"),
        (name = "batches", description = "Training batches out"),
        (name = "reads", description = "The store's contents"),
        (name = "curation", description = "Edits of episodes, each one commit (docs/CURATION.md)"),
        (name = "views", description = "The dashboard and Rerun recordings"),
        (name = "admin", description = "Tokens and the audit log"),
        (name = "operation", description = "Health, metrics, this document"),
    )
)]
struct ApiDoc;

/// The OpenAPI 3 document of every route this build serves (the quality and dashboard routes
/// with their features).
pub fn openapi() -> utoipa::openapi::OpenApi {
    #[allow(unused_mut)]
    let mut doc = ApiDoc::openapi();
    #[cfg(feature = "quality")]
    doc.merge(crate::quality::QualityDoc::openapi());
    #[cfg(feature = "dashboard")]
    doc.merge(crate::views::ViewsDoc::openapi());
    doc
}

/// The service's routes.
pub fn router(service: Service) -> Router {
    let config = &service.0.config;
    let timeout = Duration::from_secs(config.request_timeout_s.max(1));
    // Requests that answer at once: bounded bodies and a time limit.
    let quick = Router::new()
        .route("/v1/info", get(reads::info))
        .route("/v1/episodes", get(reads::episodes))
        .route(
            "/v1/episodes/{id}",
            get(reads::episode).patch(crate::edits::patch_episode),
        )
        .route("/v1/episodes/edit", post(crate::edits::edit_selection))
        .route("/v1/episodes/{id}/frames", get(reads::frames))
        .route("/v1/episodes/{id}/lineage", get(crate::edits::episode_lineage))
        .route("/v1/episodes/{id}/media/{stream}/{frame}", get(reads::media))
        .route("/v1/stats", get(reads::stats))
        .route("/v1/jobs", get(jobs::list_jobs))
        .route("/v1/jobs/{id}", get(jobs::get_job))
        .route("/v1/exports", get(exports::list_exports).post(exports::create_export))
        .route("/v1/exports/{id}", get(exports::get_export))
        .route("/v1/uploads/resumable", post(uploads::create_resumable))
        .route("/v1/uploads/{id}", get(uploads::get_upload))
        .route("/v1/tokens", get(admin::list_tokens).post(admin::create_token))
        .route("/v1/tokens/{name}", axum::routing::delete(admin::revoke_token))
        .route("/v1/audit", get(admin::audit))
        .route("/healthz", get(healthz))
        .route("/health", get(healthz))
        .route("/openapi.json", get(openapi_json))
        .route("/metrics", get(metrics));
    #[cfg(feature = "quality")]
    let quick = quick.route("/v1/quality", get(crate::quality::quality));
    #[cfg(feature = "dashboard")]
    let quick = quick
        .route("/dashboard", get(crate::views::dashboard))
        .route("/dashboard/episodes/{id}", get(crate::views::dashboard_episode));
    let quick = quick
        .layer(TimeoutLayer::with_status_code(
            axum::http::StatusCode::REQUEST_TIMEOUT,
            timeout,
        ))
        .layer(DefaultBodyLimit::max(config.max_json_bytes));
    // Streams: as long as the bytes flow. Uploads bound their size themselves.
    let streams = Router::new()
        .route("/v1/uploads", post(uploads::upload))
        .route("/v1/uploads/{id}", patch(uploads::patch_upload));
    // A recording with images takes as long as its frames take to encode.
    #[cfg(feature = "dashboard")]
    let streams = streams.route("/v1/recording", get(crate::views::recording_v1)).route(
        "/dashboard/episodes/{id}/recording.rrd",
        get(crate::views::dashboard_recording),
    );
    let streams = streams
        .layer(DefaultBodyLimit::disable())
        .route("/v1/batches", post(batches::batches))
        .route("/v1/jobs/{id}/events", get(jobs::job_events))
        .route("/v1/exports/{id}/dataset.tar", get(exports::download_export))
        .layer(DefaultBodyLimit::max(config.max_json_bytes));
    let request_id = HeaderName::from_static("x-request-id");
    quick
        .merge(streams)
        .route_layer(axum::middleware::from_fn_with_state(service.clone(), track))
        .with_state(service)
        .layer(axum::middleware::from_fn(crate::error::name_the_request))
        .layer(TraceLayer::new_for_http().make_span_with(|request: &Request<_>| {
            let id = request
                .headers()
                .get("x-request-id")
                .and_then(|v| v.to_str().ok())
                .unwrap_or("-");
            tracing::info_span!("request", method = %request.method(), uri = %request.uri(), request_id = %id)
        }))
        .layer(PropagateRequestIdLayer::new(request_id.clone()))
        .layer(SetRequestIdLayer::new(request_id, MakeRequestUuid))
}

/// Serves `service` on `listener` and runs its ingest jobs, until `shutdown` resolves; then
/// stops accepting, lets requests and running jobs finish for `shutdown_grace_s`, and parks
/// jobs that have not (the next start takes them from the queue).
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: Service,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    // The runners live inside this future (not spawned): if it is dropped, as when the
    // process dies, they stop with it and their jobs' leases lapse.
    let runners = run_everything(&service, service.0.config.job_runners, &stop_rx);
    let grace = Duration::from_secs(service.0.config.shutdown_grace_s);
    let (stopping_tx, stopping_rx) = tokio::sync::oneshot::channel::<()>();
    let signal = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
        let _ = stopping_tx.send(());
    };
    let limits = crate::server::ConnectionLimits {
        header_timeout: Duration::from_secs(service.0.config.header_timeout_s.max(1)),
        max_connections: service.0.config.max_connections,
    };
    let server = crate::server::serve_connections(listener, router(service.clone()), limits, signal);
    let server = async move {
        server.await;
        Ok::<(), ApiError>(())
    };
    // Once asked to stop, connections get `grace` to finish (a batch stream may run long).
    let server = async move {
        tokio::pin!(server);
        tokio::select! {
            served = &mut server => served,
            () = async {
                let _ = stopping_rx.await;
                tokio::time::sleep(grace).await;
            } => Ok(()),
        }
    };
    // A viewed dashboard is computed again off the runtime as soon as a version lands.
    #[cfg(feature = "dashboard")]
    let runners = {
        let refresh = service.0.config.dashboard_refresh_s;
        let fresh = async move {
            if refresh > 0 {
                crate::views::keep_fresh(service, Duration::from_secs(refresh), stop_rx).await;
            }
        };
        async move { tokio::join!(runners, fresh) }
    };
    let (served, _) = tokio::join!(server, runners);
    served
}

/// Runs the service's ingest jobs and exports without serving HTTP (`touchline worker`):
/// `runners` ingest jobs and `export_runners` exports at once, taken from the database that
/// every replica and worker shares, until `shutdown`; then running jobs get
/// `shutdown_grace_s` to finish and are parked if they have not.
pub async fn work(service: Service, runners: usize, shutdown: impl Future<Output = ()> + Send + 'static) {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let runners = run_everything(&service, runners.max(1), &stop_rx);
    let signal = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    tokio::join!(signal, runners);
}

/// The background work of a server or worker until `stop`: `job_runners` ingest runners,
/// `export_runners` export runners, and the removal of expired exports (checked every
/// minute, or every `export_keep_s` where that is shorter).
fn run_everything(
    service: &Service,
    job_runners: usize,
    stop: &tokio::sync::watch::Receiver<bool>,
) -> impl Future<Output = ()> + Send + 'static {
    let jobs = futures::future::join_all((0..job_runners).map(|_| service.clone().run_jobs(stop.clone())));
    let exports = futures::future::join_all(
        (0..service.0.config.export_runners).map(|_| service.clone().run_exports(stop.clone())),
    );
    let every = Duration::from_secs(service.0.config.export_keep_s.clamp(1, 60));
    let expiry = service.clone().expire_exports(every, stop.clone());
    async move {
        tokio::join!(jobs, exports, expiry);
    }
}
