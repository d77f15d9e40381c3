//! What people look at: the dashboard page (public, like `/metrics`: aggregates, paths and
//! scores, no images), an episode's drill-down page, and Rerun recordings (.rrd) of episodes:
//! from the dashboard without camera images, from `/v1/recording` (a reader's token) with them.

use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{Html, IntoResponse, Response};
use serde::Deserialize;
use touchline_store::{CollectionSystem, EpisodeId};
use touchline_viz::{DashboardData, Selection};
use utoipa::IntoParams;

use crate::error::{ApiError, ErrorBody, Result};
use crate::extract::{Path as UrlPath, Query};
use crate::reads::{episode_id, snapshot};
use crate::state::{Reader, Service};

/// Where the service's pages link.
const EPISODE_HREF: &str = "/dashboard/episodes/{id}";
const RECORDING_HREF: &str = "/dashboard/episodes/{id}/recording.rrd";

async fn data(service: &Service) -> Result<DashboardData> {
    let mut data = touchline_viz::dashboard_data(&service.0.store, None).await?;
    data.episode_href = EPISODE_HREF.into();
    data.recording_href = Some(RECORDING_HREF.into());
    Ok(data)
}

/// The comparison page of the collection systems.
#[utoipa::path(get, path = "/dashboard", tag = "views",
    responses((status = 200, description = "HTML", content_type = "text/html", body = String)))]
pub(crate) async fn dashboard(State(service): State<Service>) -> Result<Html<String>> {
    Ok(Html(touchline_viz::dashboard_html(&data(&service).await?)))
}

/// One episode: its metrics, its trajectory, its scores and a link to its recording.
#[utoipa::path(get, path = "/dashboard/episodes/{id}", tag = "views",
    params(("id" = String, Path, description = "The episode's id")),
    responses((status = 200, description = "HTML", content_type = "text/html", body = String), (status = 404, body = ErrorBody)))]
pub(crate) async fn dashboard_episode(
    State(service): State<Service>,
    UrlPath(id): UrlPath<String>,
) -> Result<Html<String>> {
    let id = episode_id(&id)?;
    let data = data(&service).await?;
    let card = data
        .episodes
        .iter()
        .find(|c| c.record.id == id)
        .ok_or_else(|| ApiError::NotFound(format!("episode {:?}", id.as_str())))?;
    Ok(Html(touchline_viz::episode_html(&data, card)))
}

/// The dashboard's recording of one episode (no camera images: the page is public).
#[utoipa::path(get, path = "/dashboard/episodes/{id}/recording.rrd", tag = "views",
    params(("id" = String, Path, description = "The episode's id")),
    responses((status = 200, description = "A Rerun recording", content_type = "application/octet-stream", body = Vec<u8>), (status = 404, body = ErrorBody)))]
pub(crate) async fn dashboard_recording(
    State(service): State<Service>,
    UrlPath(id): UrlPath<String>,
) -> Result<Response> {
    let id = episode_id(&id)?;
    let selection = Selection {
        episodes: vec![id.clone()],
        ..Default::default()
    };
    recording(&service, None, selection, id.as_str()).await
}

/// Which episodes a recording holds.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct RecordingQuery {
    /// The store version (default: the latest).
    version: Option<u64>,
    /// Episode ids, comma-separated (default: all that match the other filters).
    episodes: Option<String>,
    /// Only this collection system.
    #[param(inline)]
    system: Option<CollectionSystem>,
    /// Only this task.
    task: Option<String>,
    /// Camera and tactile images for this many episodes per system (default 1).
    images: Option<usize>,
}

/// A Rerun recording of the selected episodes, with the default blueprint.
#[utoipa::path(get, path = "/v1/recording", tag = "views", params(RecordingQuery),
    responses((status = 200, description = "A Rerun recording (.rrd)", content_type = "application/octet-stream", body = Vec<u8>), (status = 400, description = "A malformed parameter", body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn recording_v1(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(q): Query<RecordingQuery>,
) -> Result<Response> {
    let episodes = q
        .episodes
        .as_deref()
        .map(|list| {
            list.split(',')
                .filter(|s| !s.is_empty())
                .map(episode_id)
                .collect::<Result<Vec<EpisodeId>>>()
        })
        .transpose()?
        .unwrap_or_default();
    let selection = Selection {
        episodes,
        systems: q.system.into_iter().collect(),
        tasks: q.task.into_iter().collect(),
        image_episodes_per_system: q.images.unwrap_or(1),
    };
    recording(&service, q.version, selection, "touchline").await
}

async fn recording(service: &Service, version: Option<u64>, selection: Selection, name: &str) -> Result<Response> {
    let snapshot = snapshot(service, version).await?;
    let views = touchline_viz::load_views(&snapshot, &selection, &Default::default()).await?;
    // Logging and encoding is CPU work: off the runtime's threads.
    let (bytes, _) = tokio::task::spawn_blocking(move || touchline_viz::rrd_bytes(&views))
        .await
        .map_err(|e| ApiError::Internal(format!("the recording thread: {e}")))??;
    let disposition = format!("attachment; filename=\"{name}-v{}.rrd\"", snapshot.version());
    let mut response = bytes.into_response();
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    if let Ok(value) = HeaderValue::from_str(&disposition) {
        headers.insert(header::CONTENT_DISPOSITION, value);
    }
    Ok(response)
}
