//! The touchline dataset service (its Rust client is touchline-client). Lab members upload recordings
//! (`POST /v1/uploads`, resumable with `PATCH`), which become ingest jobs run by the server
//! (`GET /v1/jobs/{id}`, `/events` as server-sent events); training jobs stream batches of
//! the pair sampler as Arrow IPC (`POST /v1/batches`, deterministic, sharded, resumable from a
//! cursor); everyone reads episodes, frames, media, quality and statistics at any version,
//! and exports a selection as a LeRobot dataset or UMI replay buffer (`POST /v1/exports`, a
//! job whose dataset downloads as a tar stream).
//! Tokens with roles (reader < uploader < admin), uploads, jobs and an audit log live in
//! SQLite (default) or PostgreSQL (replicas sharing a store) through one code path; the
//! OpenAPI document is generated from the handlers (`/openapi.json`).
//!
//! ```no_run
//! # async fn run() -> Result<(), touchline_api::ApiError> {
//! use touchline_api::{Service, ServiceConfig, serve};
//! let store = touchline_store::Store::builder(std::path::Path::new("touchline-store")).open().await?;
//! let config = ServiceConfig::default();
//! let dir = config.dir_for(std::path::Path::new("touchline-store"));
//! let database = config.database_for(std::path::Path::new("touchline-store"));
//! let service = Service::open(store, dir, &database, config, Default::default()).await?;
//! let token = service.db().create_token("trainer", touchline_api::Role::Reader).await?;
//! println!("Authorization: Bearer {}", token.token);
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:8080").await.map_err(touchline_api::ApiError::Bind)?;
//! serve(listener, service, async { let _ = tokio::signal::ctrl_c().await; }).await
//! # }
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod admin;
mod archive;
mod batches;
#[cfg(feature = "dashboard")]
mod dashboard_cache;
mod db;
mod edits;
mod error;
mod exports;
mod extract;
mod jobs;
mod metrics;
#[cfg(feature = "quality")]
mod quality;
mod reads;
mod routes;
mod server;
mod state;
mod uploads;
#[cfg(feature = "dashboard")]
mod views;

// The wire types are touchline-client's (the server answers what the client reads).
pub use db::{AuditEntry, Caller, Db, NewToken, Role, TokenInfo, now_ms};
pub use error::{ApiError, ErrorBody, Result};
pub use reads::{ArmJson, EpisodeDetail, EpisodePage, EpisodeSummary, FrameJson, FramePage};
pub use routes::{openapi, router, serve, work};
pub use state::{Service, ServiceConfig};
pub use touchline_client::{
    ARROW_STREAM, BatchRequest, Cursor, ExportRequest, ExportRow, ExportState, JobRow, JobState, UploadAccepted,
    UploadRow, UploadState,
};
