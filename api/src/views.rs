//! What people look at: the dashboard page (public by default, like `/metrics`: aggregates,
//! paths and scores, no images; a reader's token with `dashboard_needs_token`), computed once
//! per store version, an episode's drill-down page, and Rerun recordings (.rrd) of episodes:
//! from the dashboard without camera images, from `/v1/recording` (a reader's token) with them.
//! A recording streams as it is written, one episode at a time on a blocking thread, and a
//! request may select at most [`MAX_RECORDING_EPISODES`] episodes and images of at most
//! [`MAX_IMAGE_EPISODES`] per system (docs/SERVICE.md, "Recordings").

use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use serde::Deserialize;
use touchline_store::{CollectionSystem, EpisodeId};
use touchline_viz::{Selection, VizError};
use tracing::Instrument as _;
use utoipa::IntoParams;

use crate::dashboard_cache::Rendered;
use crate::error::{ApiError, ErrorBody, Result};
use crate::extract::{Path as UrlPath, Query};
use crate::reads::{episode_id, snapshot};
use crate::state::{Reader, Service, Viewer};

/// The most episodes one recording may select: what is held while it streams does not grow
/// with them (one episode at a time), but its bytes and time do (the demo's 45 episodes are
/// 8.6 MB); a larger selection is refused (422) before anything is read but the episode table.
/// The OpenAPI document states it in `recording_v1`'s responses: keep them equal.
pub(crate) const MAX_RECORDING_EPISODES: usize = 200;

/// The most episodes per system one recording draws with images (`images`): images are most
/// of a recording's bytes. More is refused (400); `RecordingQuery::images` states it as the
/// parameter's maximum: keep them equal.
pub(crate) const MAX_IMAGE_EPISODES: usize = 8;

/// Pieces of a recording (about 1 MiB each) encoded ahead of the client: a slow client holds
/// the writing back, not the server's memory.
const PIECES_IN_FLIGHT: usize = 2;

/// Where the service's pages link.
const EPISODE_HREF: &str = "/dashboard/episodes/{id}";
const RECORDING_HREF: &str = "/dashboard/episodes/{id}/recording.rrd";
/// Where the drill-down's edit form sends its edits (the API's own route).
const EDIT_API: &str = "/v1/episodes/{id}";

/// The dashboard of the store's latest version: from the cache, or computed now (the data's
/// reads decode on the CPU runtime, the aggregate and the page render as CPU tasks).
pub(crate) async fn rendered(service: &Service) -> Result<Arc<Rendered>> {
    let cache = &service.0.dashboard;
    let latest = service.0.store.latest_version().await?;
    if let Some(hit) = cache.get(latest) {
        return Ok(hit);
    }
    let _computing = cache.computing().await;
    // Computed meanwhile, for this version or a newer one another request saw first.
    if let Some(hit) = cache.get_at_least(latest) {
        return Ok(hit);
    }
    let mut data = touchline_viz::dashboard_data(&service.0.store, Some(latest)).await?;
    data.episode_href = EPISODE_HREF.into();
    data.recording_href = Some(RECORDING_HREF.into());
    data.edit_api = Some(EDIT_API.into());
    service.0.metrics.dashboard_renders.inc();
    let rendered = touchline_store::spawn_cpu("rendering the dashboard", move || {
        let html = Bytes::from(touchline_viz::dashboard_html(&data));
        Arc::new(Rendered { data, html })
    })
    .await?;
    cache.keep(&rendered);
    Ok(rendered)
}

/// Keeps a viewed dashboard fresh: every `every`, if a version landed since the page was
/// computed (from this server's jobs or any other writer of the store), computes the new
/// one, so that the next viewer does not wait for it. Ends when `stop` turns true.
pub(crate) async fn keep_fresh(
    service: Service,
    every: std::time::Duration,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut failures = FailureLog::default();
    loop {
        tokio::select! {
            () = tokio::time::sleep(every) => {}
            _ = stop.wait_for(|stopped| *stopped) => return,
        }
        if !service.0.dashboard.viewed() {
            continue;
        }
        match rendered(&service).await {
            Ok(_) => {
                if let Some(attempts) = failures.succeeded() {
                    tracing::info!(failed_attempts = attempts, "refreshing the dashboard works again");
                }
            }
            Err(error) => {
                let line = touchline_store::error_line(&error);
                if let Some(attempts) = failures.failed(&line, tokio::time::Instant::now()) {
                    tracing::warn!(error = %line, failed_attempts = attempts, "refreshing the dashboard");
                }
            }
        }
    }
}

/// When a repeated failure is worth a log line: when it starts, when its cause changes and
/// every [`FailureLog::REPEAT`] while it lasts (the store unreachable for an hour is 12
/// lines, not 720).
#[derive(Debug, Default)]
struct FailureLog {
    /// The last cause logged, when, and the failed attempts so far.
    failing: Option<(String, tokio::time::Instant, u64)>,
}

impl FailureLog {
    const REPEAT: std::time::Duration = std::time::Duration::from_secs(300);

    /// A failure with cause `line` at `now`: the attempts so far where it is to be logged.
    fn failed(&mut self, line: &str, now: tokio::time::Instant) -> Option<u64> {
        let attempts = self.failing.as_ref().map_or(0, |f| f.2) + 1;
        match &mut self.failing {
            Some((last, logged, count)) if last == line && now.duration_since(*logged) < Self::REPEAT => {
                *count = attempts;
                None
            }
            _ => {
                self.failing = Some((line.to_owned(), now, attempts));
                Some(attempts)
            }
        }
    }

    /// A success: the failed attempts before it, where there were any.
    fn succeeded(&mut self) -> Option<u64> {
        self.failing.take().map(|f| f.2)
    }
}

/// The comparison page of the collection systems (public unless `dashboard_needs_token`).
#[utoipa::path(get, path = "/dashboard", tag = "views",
    responses((status = 200, description = "HTML", content_type = "text/html", body = String),
        (status = 401, description = "The service's dashboard needs a reader token (`dashboard_needs_token`), sent as a bearer token or as the password of HTTP Basic authentication", body = ErrorBody)))]
pub(crate) async fn dashboard(State(service): State<Service>, _viewer: Viewer) -> Result<Response> {
    let page = rendered(&service).await?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/html; charset=utf-8"),
        )],
        page.html.clone(),
    )
        .into_response())
}

/// One episode: its metrics, its trajectory, its scores and a link to its recording.
#[utoipa::path(get, path = "/dashboard/episodes/{id}", tag = "views",
    params(("id" = String, Path, description = "The episode's id")),
    responses((status = 200, description = "HTML", content_type = "text/html", body = String), (status = 404, body = ErrorBody)))]
pub(crate) async fn dashboard_episode(
    State(service): State<Service>,
    _viewer: Viewer,
    UrlPath(id): UrlPath<String>,
) -> Result<Html<String>> {
    let id = episode_id(&id)?;
    let page = rendered(&service).await?;
    let card = page
        .data
        .episodes
        .iter()
        .find(|c| c.record.id == id)
        .ok_or_else(|| ApiError::NotFound(format!("episode {:?}", id.as_str())))?;
    Ok(Html(touchline_viz::episode_html(&page.data, card)))
}

/// The dashboard's recording of one episode (no camera images: the page is public).
#[utoipa::path(get, path = "/dashboard/episodes/{id}/recording.rrd", tag = "views",
    params(("id" = String, Path, description = "The episode's id")),
    responses((status = 200, description = "A Rerun recording", content_type = "application/octet-stream", body = Vec<u8>), (status = 404, body = ErrorBody)))]
pub(crate) async fn dashboard_recording(
    State(service): State<Service>,
    _viewer: Viewer,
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
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    version: Option<u64>,
    /// Episode ids, comma-separated (default: all that match the other filters). At most 200
    /// episodes may match (422 past it).
    episodes: Option<String>,
    /// Only this collection system.
    #[param(inline)]
    system: Option<CollectionSystem>,
    /// Only this task.
    task: Option<String>,
    /// Camera and tactile images for this many episodes per system (default 1, at most 8:
    /// images are most of a recording's bytes).
    #[param(minimum = 0, maximum = 8)]
    images: Option<usize>,
}

/// A Rerun recording of the selected episodes, with the default blueprint, streamed as it is
/// written (one episode at a time: the server's memory for it does not grow with the
/// selection). At most 200 episodes may match, images of at most 8 per system.
#[utoipa::path(get, path = "/v1/recording", tag = "views", params(RecordingQuery),
    responses((status = 200, description = "A Rerun recording (.rrd), streamed: its first bytes come at once, and a stream cut short (an error while writing) ends without the .rrd footer", content_type = "application/octet-stream", body = Vec<u8>),
        (status = 400, description = "A malformed parameter, or `images` above 8", body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 422, description = "The selection matches more than 200 episodes (a recording's most): narrow it with `episodes`, `system` or `task`", body = ErrorBody)),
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
    let images = q.images.unwrap_or(1);
    if images > MAX_IMAGE_EPISODES {
        return Err(ApiError::BadRequest(format!(
            "images={images}: a recording draws images of at most {MAX_IMAGE_EPISODES} episodes per system \
             (they are most of its bytes)"
        )));
    }
    let selection = Selection {
        episodes,
        systems: q.system.into_iter().collect(),
        tasks: q.task.into_iter().collect(),
        image_episodes_per_system: images,
    };
    recording(&service, q.version, selection, "touchline").await
}

/// The service's runtime, waited on from a recording's blocking thread (where a future can be
/// waited for, not awaited).
struct Runtime(tokio::runtime::Handle);

impl touchline_viz::BlockOn for Runtime {
    fn block_on<F: std::future::Future>(&self, future: F) -> F::Output {
        self.0.block_on(future)
    }
}

/// Streams the recording of `selection`: the episodes are counted from the episode table and
/// the bound checked before anything else is read; then one blocking thread reads, logs and
/// encodes one episode at a time (all CPU work, off the runtime's threads) and sends the
/// pieces as they are encoded. A client that goes away makes the next send fail, which stops
/// the writing; an error once the answer has begun cuts the stream (the client sees a broken
/// body, never a short recording that looks whole).
async fn recording(service: &Service, version: Option<u64>, selection: Selection, name: &str) -> Result<Response> {
    let snapshot = snapshot(service, version).await?;
    let plan = touchline_viz::plan_recording(&snapshot, &selection).await?;
    if plan.len() > MAX_RECORDING_EPISODES {
        return Err(ApiError::Unprocessable(format!(
            "the selection matches {} episodes, and a recording holds at most {MAX_RECORDING_EPISODES}: \
             narrow it with `episodes`, `system` or `task`",
            plan.len()
        )));
    }
    let disposition = format!("attachment; filename=\"{name}-v{}.rrd\"", snapshot.version());
    let (tx, mut rx) = tokio::sync::mpsc::channel::<std::io::Result<Bytes>>(PIECES_IN_FLIGHT);
    let cut = tx.clone();
    let runtime = Runtime(tokio::runtime::Handle::current());
    // A thread of tokio's blocking pool, not a CPU task: it waits on the client between
    // pieces, and a slow client holding one of the CPU pool's permits would hold back every
    // other CPU task of the service (the reads it makes decode on the CPU runtime).
    let writing = tokio::task::spawn_blocking(move || {
        // `blocking_send` on this thread (a blocking-pool thread, outside any `block_on`) and
        // on the SDK's own: it waits while the client catches up.
        let emit = move |piece: Vec<u8>| tx.blocking_send(Ok(Bytes::from(piece))).is_ok();
        touchline_viz::stream_rrd(&snapshot, &plan, &Default::default(), &runtime, emit)
    });
    tokio::spawn(
        async move {
            let line = match writing.await {
                Ok(Ok(_)) | Ok(Err(VizError::ReaderGone)) => return,
                Ok(Err(e)) => touchline_store::error_line(&e),
                Err(e) => format!("the recording thread: {e}"),
            };
            tracing::error!(error = %line, "recording stream failed");
            // The body ends with this error, which the client sees as a broken answer.
            let _ = cut.send(Err(std::io::Error::other(line))).await;
        }
        .in_current_span(),
    );
    let body = Body::from_stream(futures::stream::poll_fn(move |cx| rx.poll_recv(cx)));
    let mut response = (StatusCode::OK, body).into_response();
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

/// The views' part of the OpenAPI document.
#[derive(utoipa::OpenApi)]
#[openapi(paths(dashboard, dashboard_episode, dashboard_recording, recording_v1))]
pub(crate) struct ViewsDoc;

#[cfg(test)]
mod tests {
    #[test]
    fn a_lasting_failure_is_logged_when_it_starts_changes_and_every_five_minutes() {
        let start = tokio::time::Instant::now();
        let at = |s: u64| start + std::time::Duration::from_secs(s);
        let mut log = super::FailureLog::default();
        assert_eq!(log.failed("store unreachable", at(0)), Some(1));
        assert_eq!(log.failed("store unreachable", at(5)), None);
        assert_eq!(log.failed("store unreachable", at(299)), None);
        assert_eq!(log.failed("store unreachable", at(300)), Some(4));
        assert_eq!(log.failed("a corrupt file", at(305)), Some(5));
        assert_eq!(log.succeeded(), Some(5));
        assert_eq!(log.succeeded(), None);
        assert_eq!(log.failed("store unreachable", at(310)), Some(1));
    }
}
