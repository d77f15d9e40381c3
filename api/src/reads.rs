//! Reads of the store: info, episodes (filtered, paginated), one episode with its quality
//! metrics, an episode's frames (JSON for a small range, Arrow IPC for any), a frame's
//! media (the original encoded bytes, or the training copy as PNG) and normalisation
//! statistics (the quality aggregate is `quality.rs`, behind its feature). Every read takes `?version=N`.

use arrow::ipc::writer::StreamWriter;
use arrow::record_batch::RecordBatch;
use axum::Json;
use axum::extract::State;

use crate::extract::{Path as UrlPath, Query};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use touchline_store::{EpisodeId, EpisodeRecord, FrameIndex, StreamName, TableName, TrackingState};
use utoipa::{IntoParams, ToSchema};

use crate::error::{ApiError, ErrorBody, Result};
use crate::state::{Reader, Service};
use touchline_client::ARROW_STREAM;

/// 2^53 - 1: the bound the document states for counts and versions, the largest integer a
/// JSON number holds exactly in every client.
const MAX_JSON_INTEGER: u64 = (1 << 53) - 1;

/// Which version to read.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct VersionQuery {
    /// The store version (default: the latest).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    pub(crate) version: Option<u64>,
}

/// Which episodes to list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct EpisodesQuery {
    /// The store version (default: the latest).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    version: Option<u64>,
    /// Only this collection system.
    #[param(inline)]
    system: Option<touchline_store::CollectionSystem>,
    /// Only this task.
    task: Option<String>,
    /// Only valid (`true`) or invalid (`false`) episodes.
    valid: Option<bool>,
    /// Skip this many (default 0).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    offset: Option<u64>,
    /// At most this many (default 100).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<u64>,
}

/// One episode in a list.
#[derive(Debug, Serialize, ToSchema)]
pub struct EpisodeSummary {
    /// Its id.
    pub id: String,
    /// Collection system.
    pub system: String,
    /// Task label.
    pub task: String,
    /// Frames.
    pub frames: u32,
    /// Duration (s).
    pub duration_s: f64,
    /// Arms (grippers).
    pub arms: u8,
    /// Whether it is usable.
    pub valid: bool,
    /// Why not, where it is not.
    pub invalid_reason: Option<String>,
    /// Image streams it has.
    pub media_streams: Vec<String>,
}

fn summary(e: &EpisodeRecord) -> EpisodeSummary {
    EpisodeSummary {
        id: e.id.to_string(),
        system: e.system.as_str().to_owned(),
        task: e.task.clone(),
        frames: e.frame_count,
        duration_s: e.duration_s,
        arms: e.arms,
        valid: e.valid,
        invalid_reason: e.invalid_reason.clone(),
        media_streams: e.media_streams.iter().map(ToString::to_string).collect(),
    }
}

/// A page of episodes.
#[derive(Debug, Serialize, ToSchema)]
pub struct EpisodePage {
    /// The version read.
    pub version: u64,
    /// Episodes that match, in all.
    pub total: u64,
    /// Skipped.
    pub offset: u64,
    /// Page size asked.
    pub limit: u64,
    /// This page.
    pub episodes: Vec<EpisodeSummary>,
}

/// One episode with everything the store knows of it.
#[derive(Debug, Serialize, ToSchema)]
pub struct EpisodeDetail {
    /// The version read.
    pub version: u64,
    /// The summary.
    #[serde(flatten)]
    pub episode: EpisodeSummary,
    /// Operator, where recorded.
    pub operator: Option<String>,
    /// Whether the attempt succeeded, where recorded.
    pub success: Option<bool>,
    /// Frame rate (Hz).
    pub fps: f64,
    /// The recording's sha256.
    pub source_sha256: String,
    /// The recording's name.
    pub source_name: String,
    /// Joint names, where joints were recorded.
    pub joint_names: Vec<String>,
    /// Tactile sensors with force fields.
    pub force_sensors: Vec<String>,
    /// Trajectory-quality metrics (docs/METRICS.md), once `touchline quality` ran.
    #[schema(value_type = Option<Object>)]
    pub quality: Option<touchline_store::EpisodeQuality>,
    /// Joint-space metrics (docs/METRICS.md), where joints were recorded.
    #[schema(value_type = Option<Object>)]
    pub joint_quality: Option<touchline_store::JointQuality>,
}

pub(crate) async fn snapshot(service: &Service, version: Option<u64>) -> Result<touchline_store::Snapshot> {
    Ok(service.0.store.snapshot(version).await?)
}

pub(crate) fn episode_id(raw: &str) -> Result<EpisodeId> {
    EpisodeId::new(raw.to_owned()).map_err(|_| ApiError::NotFound(format!("episode {raw:?}")))
}

/// The store's summary (`touchline store info` as JSON).
#[utoipa::path(get, path = "/v1/info", tag = "reads", params(VersionQuery),
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, body = Object), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn info(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(q): Query<VersionQuery>,
) -> Result<Json<touchline_store::StoreInfo>> {
    Ok(Json(service.0.store.info(q.version).await?))
}

/// Episodes, filtered and paginated.
#[utoipa::path(get, path = "/v1/episodes", tag = "reads", params(EpisodesQuery),
    responses((status = 200, body = EpisodePage), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn episodes(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(q): Query<EpisodesQuery>,
) -> Result<Json<EpisodePage>> {
    let snapshot = snapshot(&service, q.version).await?;
    let system = q.system;
    let matching: Vec<EpisodeRecord> = snapshot
        .episodes()
        .await?
        .into_iter()
        .filter(|e| system.is_none_or(|s| e.system == s))
        .filter(|e| q.task.as_ref().is_none_or(|t| &e.task == t))
        .filter(|e| q.valid.is_none_or(|v| e.valid == v))
        .collect();
    let offset = q.offset.unwrap_or(0);
    // The document's bound (the largest integer every JSON client reads exactly).
    if offset > MAX_JSON_INTEGER {
        return Err(ApiError::BadRequest(format!(
            "offset={offset}: at most {MAX_JSON_INTEGER}"
        )));
    }
    let limit = crate::extract::limit(q.limit, 100, 1000)?;
    let page = matching
        .iter()
        .skip(usize::try_from(offset).unwrap_or(usize::MAX))
        .take(usize::try_from(limit).unwrap_or(usize::MAX))
        .map(summary)
        .collect();
    Ok(Json(EpisodePage {
        version: snapshot.version(),
        total: matching.len() as u64,
        offset,
        limit,
        episodes: page,
    }))
}

/// One episode, with its quality metrics.
#[utoipa::path(get, path = "/v1/episodes/{id}", tag = "reads",
    params(("id" = String, Path, description = "The episode's id"), VersionQuery),
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, body = EpisodeDetail), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn episode(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
    Query(q): Query<VersionQuery>,
) -> Result<Json<EpisodeDetail>> {
    let snapshot = snapshot(&service, q.version).await?;
    let e = snapshot.episode(&episode_id(&id)?).await?;
    Ok(Json(EpisodeDetail {
        version: snapshot.version(),
        episode: summary(&e),
        operator: e.operator.clone(),
        success: e.success,
        fps: e.fps,
        source_sha256: e.source_sha256.clone(),
        source_name: e.source_name.clone(),
        joint_names: e.joint_names.clone(),
        force_sensors: e.force_sensors.clone(),
        quality: e.quality,
        joint_quality: e.joint_quality,
    }))
}

/// Which frames, and in which form.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct FramesQuery {
    /// The store version (default: the latest).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    version: Option<u64>,
    /// The first frame (default 0; past the episode's end: no frames).
    #[param(minimum = 0, maximum = 4294967295.0)]
    start: Option<u32>,
    /// One past the last frame (default: the episode's end; at least `start`, 422 otherwise).
    #[param(minimum = 0, maximum = 4294967295.0)]
    end: Option<u32>,
    /// `json` (at most 1000 frames) or `arrow` (any range; also chosen by
    /// `Accept: application/vnd.apache.arrow.stream`).
    #[param(inline)]
    format: Option<FramesFormat>,
}

/// How frames are sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub(crate) enum FramesFormat {
    /// JSON, at most 1000 frames.
    Json,
    /// An Arrow IPC stream of the store's `frames` columns.
    Arrow,
}

/// One frame as JSON.
#[derive(Debug, Serialize, ToSchema)]
pub struct FrameJson {
    /// Frame index.
    pub index: u32,
    /// Time since the episode's start (s).
    pub timestamp_s: f64,
    /// Per arm.
    pub arms: Vec<ArmJson>,
    /// Joint positions, where recorded.
    pub joint_positions: Option<Vec<f32>>,
    /// Force/torque per sensor [fx, fy, fz, tx, ty, tz].
    pub wrench: Vec<[f32; 6]>,
}

/// One arm's state in a frame.
#[derive(Debug, Serialize, ToSchema)]
pub struct ArmJson {
    /// End effector position in the robot base frame (m); null where tracking was lost.
    pub position: Option<[f64; 3]>,
    /// Its orientation, unit quaternion [w, x, y, z].
    pub quaternion_wxyz: Option<[f64; 4]>,
    /// Gripper opening (m).
    pub gripper_width: f32,
    /// `tracked`, `interpolated` or `lost`.
    pub tracking: String,
}

/// A page of frames as JSON.
#[derive(Debug, Serialize, ToSchema)]
pub struct FramePage {
    /// The version read.
    pub version: u64,
    /// The episode.
    pub episode: String,
    /// The frames.
    pub frames: Vec<FrameJson>,
}

const JSON_FRAMES: u32 = 1000;

fn wants_arrow(q: &FramesQuery, headers: &HeaderMap) -> Result<bool> {
    match q.format {
        Some(FramesFormat::Arrow) => Ok(true),
        Some(FramesFormat::Json) => Ok(false),
        None => Ok(headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.contains(ARROW_STREAM))),
    }
}

fn tracking_name(t: TrackingState) -> String {
    format!("{t:?}").to_lowercase()
}

/// An episode's frames: JSON for up to 1000, an Arrow IPC stream (the store's `frames`
/// columns) for any range.
#[utoipa::path(get, path = "/v1/episodes/{id}/frames", tag = "reads",
    params(("id" = String, Path, description = "The episode's id"), FramesQuery),
    responses((status = 200, description = "JSON (format=json, the default) or an Arrow IPC stream (format=arrow)",
            content((FramePage = "application/json"), (Vec<u8> = "application/vnd.apache.arrow.stream"))),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 422, description = "`start` past `end`", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn frames(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
    Query(q): Query<FramesQuery>,
    headers: HeaderMap,
) -> Result<Response> {
    let arrow = wants_arrow(&q, &headers)?;
    let snapshot = snapshot(&service, q.version).await?;
    let id = episode_id(&id)?;
    let record = snapshot.episode(&id).await?;
    if let (Some(start), Some(end)) = (q.start, q.end)
        && start > end
    {
        // Well-formed numbers that make no range: the document cannot say `start <= end`.
        return Err(ApiError::Unprocessable(format!("start={start} is past end={end}")));
    }
    // A range past the episode's end holds no frames, as a slice past a list's end does.
    let end = q.end.unwrap_or(record.frame_count).min(record.frame_count);
    let start = q.start.unwrap_or(0).min(end);
    if arrow {
        let batches = snapshot.scan_episode(&TableName::Frames, &id).await?;
        let schema = batches
            .first()
            .map_or_else(touchline_store::frames_schema, RecordBatch::schema);
        let mut writer = StreamWriter::try_new(Vec::new(), &schema).map_err(|source| ApiError::Arrow {
            context: "writing frames",
            source,
        })?;
        let mut row = 0u32;
        for batch in &batches {
            let n = u32::try_from(batch.num_rows()).unwrap_or(u32::MAX);
            let (from, to) = (start.max(row), end.min(row + n));
            if from < to {
                let slice = batch.slice((from - row) as usize, (to - from) as usize);
                writer.write(&slice).map_err(|source| ApiError::Arrow {
                    context: "writing frames",
                    source,
                })?;
            }
            row += n;
        }
        writer.finish().map_err(|source| ApiError::Arrow {
            context: "writing frames",
            source,
        })?;
        let bytes = writer.into_inner().map_err(|source| ApiError::Arrow {
            context: "writing frames",
            source,
        })?;
        return Ok(([(header::CONTENT_TYPE, ARROW_STREAM)], bytes).into_response());
    }
    if end - start > JSON_FRAMES {
        return Err(ApiError::BadRequest(format!(
            "{} frames asked as JSON, at most {JSON_FRAMES}: narrow start/end or ask format=arrow",
            end - start
        )));
    }
    let frames = snapshot
        .frames(&id)
        .await?
        .into_iter()
        .filter(|f| (start..end).contains(&f.index.0))
        .map(|f| FrameJson {
            index: f.index.0,
            timestamp_s: f.timestamp_s,
            arms: f
                .arms
                .iter()
                .map(|a| ArmJson {
                    position: a
                        .base_from_ee
                        .map(|p| [p.translation.x, p.translation.y, p.translation.z]),
                    quaternion_wxyz: a.base_from_ee.map(|p| {
                        let q = p.rotation.quaternion();
                        [q.w, q.i, q.j, q.k]
                    }),
                    gripper_width: a.gripper_width,
                    tracking: tracking_name(a.tracking),
                })
                .collect(),
            joint_positions: f.joint_positions,
            wrench: f.wrench,
        })
        .collect();
    Ok(Json(FramePage {
        version: snapshot.version(),
        episode: id.to_string(),
        frames,
    })
    .into_response())
}

/// Which copy of a frame's image.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct MediaQuery {
    /// The store version (default: the latest).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    version: Option<u64>,
    /// `original` (the recorded encoded bytes, where the store keeps them) or `training`
    /// (the training-resolution copy as PNG; the default).
    #[param(inline)]
    variant: Option<MediaVariant>,
}

/// Which copy of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub(crate) enum MediaVariant {
    /// The recorded encoded bytes (JPEG, PNG), where the store keeps them.
    Original,
    /// The training-resolution copy, as PNG.
    Training,
}

fn content_type(encoding: &str) -> &'static str {
    match encoding {
        "jpeg" | "jpg" => "image/jpeg",
        "png" => "image/png",
        _ => "application/octet-stream",
    }
}

/// One frame's image of one stream.
#[utoipa::path(get, path = "/v1/episodes/{id}/media/{stream}/{frame}", tag = "reads",
    params(("id" = String, Path, description = "The episode's id"), ("stream" = String, Path, description = "The image stream"),
        ("frame" = u32, Path, description = "The frame index", minimum = 0, maximum = 4294967295.0), MediaQuery),
    responses((status = 200, description = "The image", content_type = "image/png", body = Vec<u8>),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn media(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath((id, stream, frame)): UrlPath<(String, String, u32)>,
    Query(q): Query<MediaQuery>,
) -> Result<Response> {
    let original = q.variant == Some(MediaVariant::Original);
    let snapshot = snapshot(&service, q.version).await?;
    let id = episode_id(&id)?;
    let stream_name = StreamName::new(stream.clone()).map_err(|_| ApiError::NotFound(format!("stream {stream:?}")))?;
    let record = snapshot.episode(&id).await?;
    if !record.media_streams.contains(&stream_name) {
        return Err(ApiError::NotFound(format!("stream {stream} of episode {id}")));
    }
    let samples = snapshot
        .take(&[(id.clone(), FrameIndex(frame))], std::slice::from_ref(&stream_name))
        .await?;
    let media = samples
        .into_iter()
        .next()
        .and_then(|s| {
            s.media
                .into_iter()
                .find(|(name, _)| *name == stream_name)
                .map(|(_, m)| m)
        })
        .ok_or_else(|| ApiError::NotFound(format!("frame {frame} of stream {stream} of episode {id}")))?;
    if original {
        let (Some(bytes), Some(encoding)) = (media.original, media.encoding) else {
            return Err(ApiError::NotFound(format!(
                "the original bytes of frame {frame} of stream {stream} (the store keeps only the training copy of video frames)"
            )));
        };
        return Ok(([(header::CONTENT_TYPE, content_type(&encoding))], bytes).into_response());
    }
    // Compressing is CPU work: a CPU task, off the threads that serve requests.
    let png = touchline_store::spawn_cpu("encoding a frame as PNG", move || {
        let image = &media.image;
        let mut png = Vec::new();
        image::ImageEncoder::write_image(
            image::codecs::png::PngEncoder::new(&mut png),
            image.pixels(),
            image.width(),
            image.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map(|()| png)
    })
    .await?
    .map_err(|e| ApiError::BadRequest(format!("encoding the frame as PNG: {e}")))?;
    Ok(([(header::CONTENT_TYPE, HeaderValue::from_static("image/png"))], png).into_response())
}

/// Normalisation statistics per feature, overall and per system (computed in memory where
/// the version has none stored).
#[utoipa::path(get, path = "/v1/stats", tag = "reads", params(VersionQuery),
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, body = Object), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn stats(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(q): Query<VersionQuery>,
) -> Result<Json<serde_json::Value>> {
    let snapshot = snapshot(&service, q.version).await?;
    let update = touchline_transforms::dataset_stats(&snapshot).await?;
    Ok(Json(serde_json::json!({
        "version": update.version,
        "episodes": update.stats.episodes.len(),
        "stats": update.stats.summaries(),
    })))
}
