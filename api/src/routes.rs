use axum::Router;
use axum::extract::{Query, State};
use axum::response::Html;
use axum::routing::get;
use serde::{Deserialize, Serialize};
use touchline_store::Store;

use crate::error::{ApiError, Result};

#[derive(Debug, Deserialize)]
struct VersionQuery {
    version: Option<u64>,
}

#[derive(Debug, Serialize)]
struct EpisodeJson {
    id: String,
    system: String,
    task: String,
    frames: u32,
    duration_s: f64,
    arms: u8,
    valid: bool,
    invalid_reason: Option<String>,
    media_streams: Vec<String>,
}

async fn health() -> &'static str {
    "ok"
}

async fn info(
    State(store): State<Store>,
    Query(q): Query<VersionQuery>,
) -> Result<axum::Json<touchline_store::StoreInfo>> {
    Ok(axum::Json(store.info(q.version).await?))
}

async fn episodes(State(store): State<Store>, Query(q): Query<VersionQuery>) -> Result<axum::Json<serde_json::Value>> {
    let snapshot = store.snapshot(q.version).await?;
    let episodes: Vec<EpisodeJson> = snapshot
        .episodes()
        .await?
        .into_iter()
        .map(|e| EpisodeJson {
            id: e.id.to_string(),
            system: e.system.as_str().to_owned(),
            task: e.task,
            frames: e.frame_count,
            duration_s: e.duration_s,
            arms: e.arms,
            valid: e.valid,
            invalid_reason: e.invalid_reason,
            media_streams: e.media_streams.iter().map(|s| s.to_string()).collect(),
        })
        .collect();
    Ok(axum::Json(
        serde_json::json!({"version": snapshot.version(), "episodes": episodes}),
    ))
}

async fn dashboard(State(store): State<Store>) -> Result<Html<String>> {
    let snapshot = store.snapshot(None).await?;
    let rows = touchline_viz::rows_from_episodes(&snapshot.episodes().await?);
    Ok(Html(touchline_viz::dashboard_html(
        store.location(),
        snapshot.version(),
        &rows,
    )))
}

/// The service's routes over one store.
pub fn router(store: Store) -> Router {
    Router::new()
        .route("/health", get(health))
        .route("/v1/info", get(info))
        .route("/v1/episodes", get(episodes))
        .route("/dashboard", get(dashboard))
        .with_state(store)
}

/// Serves until the listener fails.
pub async fn serve(listener: tokio::net::TcpListener, store: Store) -> Result<()> {
    axum::serve(listener, router(store)).await.map_err(ApiError::Serve)
}
