//! The touchline HTTP service. Routes so far: `GET /health`, `GET /v1/info`
//! (`store info` as JSON, `?version=N` for an older snapshot), `GET /v1/episodes`, and
//! `GET /dashboard` (the comparison page of touchline-viz). Uploads, jobs and batch
//! streaming come with later issues.
//!
//! ```no_run
//! # async fn run() -> Result<(), touchline_api::ApiError> {
//! let store = touchline_store::Store::local("touchline-store")?;
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:8080").await.map_err(touchline_api::ApiError::Bind)?;
//! touchline_api::serve(listener, store).await
//! # }
//! ```

#![warn(unreachable_pub)]
#![warn(missing_docs)]
#![warn(clippy::too_many_lines)]
#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod error;
mod routes;

pub use error::{ApiError, Result};
pub use routes::{router, serve};
