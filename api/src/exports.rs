//! Exports through the service: `POST /v1/exports` checks the selection at once (a bad
//! expression, an empty or oversized selection are answered then, not by a failed job) and
//! queues an export of a fixed version; runners write it with `touchline-export` as `touchline
//! export` does; `GET /v1/exports/{id}` gives its state and `GET /v1/exports/{id}/dataset.tar`
//! the dataset as a tar stream, built from the files as it is sent (no second copy on disk).
//! For a store in a bucket the runner puts the tar beside the store (`_exports/<id>.tar`) and
//! the export names its object. Files are removed `export_keep_s` after the export succeeded.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use tokio::sync::watch;
use touchline_client::{ExportEncode, ExportFormat, ExportImageSize, ExportRequest, ExportRow, ExportState};
use touchline_export::{Encode, ExportOptions, ImageSize};
use touchline_store::EpisodeQuery;
use utoipa::IntoParams;

use crate::db::{Created, ExportLimits, ExportOutcome, ExportRecord, now_ms};
use crate::error::{ApiError, ErrorBody, Result};
use crate::extract::{Json, Path as UrlPath, Query};
use crate::jobs::{JobProgress, Leased, report_progress, wait_true};
use crate::state::{Reader, Service};

/// The bucket prefix of exports of a store in a bucket (beside `_uploads/`; `gc` keeps to the
/// store's own files).
const BUCKET_PREFIX: &str = "_exports";

/// The bounds the OpenAPI document states for an export request (`ExportRequest`'s schema),
/// enforced: a request past them is malformed (400), as the schema says.
fn check_bounds(request: &ExportRequest) -> Result<()> {
    const MAX_VERSION: u64 = (1 << 53) - 1;
    if let Some(version) = request.version
        && !(1..=MAX_VERSION).contains(&version)
    {
        return Err(ApiError::BadRequest(format!(
            "version: {version}; expected 1 to {MAX_VERSION}"
        )));
    }
    if let Some(text) = &request.selection
        && text.chars().count() > 4096
    {
        return Err(ApiError::BadRequest(format!(
            "where: {} characters; expected at most 4096",
            text.chars().count()
        )));
    }
    for (field, len, max) in [
        ("systems", request.systems.len(), 64),
        ("tasks", request.tasks.len(), 1024),
        ("episodes", request.episodes.len(), 10_000),
    ] {
        if len > max {
            return Err(ApiError::BadRequest(format!(
                "{field}: {len} items; expected at most {max}"
            )));
        }
    }
    Ok(())
}

/// The export's options, writing to `out`; errors name the request's field.
fn options(request: &ExportRequest, out: PathBuf) -> Result<ExportOptions> {
    check_bounds(request)?;
    let selection = request
        .selection
        .as_deref()
        .map(|text| {
            text.parse::<EpisodeQuery>()
                .map_err(|e| ApiError::Unprocessable(format!("where: {}", touchline_store::error_line(&e))))
        })
        .transpose()?;
    if request.format == ExportFormat::Umi
        && (request.image_size != ExportImageSize::default() || request.encode != ExportEncode::default())
    {
        return Err(ApiError::Unprocessable(
            "image_size and encode are options of a LeRobot export; a UMI export writes the store's frames as JPEG XL"
                .into(),
        ));
    }
    Ok(ExportOptions {
        out,
        overwrite: false,
        selection,
        systems: request.systems.clone(),
        tasks: request.tasks.clone(),
        episodes: request.episodes.clone(),
        image_size: match request.image_size {
            ExportImageSize::Original => ImageSize::Original,
            ExportImageSize::Training => ImageSize::Training,
        },
        encode: match request.encode {
            ExportEncode::Png => Encode::Png,
            ExportEncode::Av1 => Encode::Av1,
        },
    })
}

fn as_i64(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

/// Asks for an export of a selection of one store version: answered at once with the queued
/// export (`Location` names it); a runner writes it. The selection is checked now: an
/// expression that does not parse, a selection with no episode or more than
/// `export_max_episodes` are 422; more than `export_max_pending` exports waiting, or the kept
/// exports' files over `export_max_bytes`, are 429.
#[utoipa::path(post, path = "/v1/exports", tag = "exports", request_body = ExportRequest,
    responses((status = 202, description = "Queued", body = ExportRow),
        (status = 400, description = "A malformed body", body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 404, description = "No such version", body = ErrorBody),
        (status = 413, description = "The body is larger than `max_json_bytes`", body = ErrorBody),
        (status = 415, description = "The body is not JSON", body = ErrorBody),
        (status = 422, description = "The selection is empty, too large, or does not parse", body = ErrorBody),
        (status = 429, description = "Too many exports waiting or kept", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn create_export(
    State(service): State<Service>,
    Reader(caller): Reader,
    Json(mut request): Json<ExportRequest>,
) -> Result<Response> {
    let config = &service.0.config;
    check_bounds(&request)?;
    let snapshot = service.0.store.snapshot(request.version).await?;
    let version = snapshot.version();
    let options = options(&request, PathBuf::new())?;
    let episodes = snapshot.episodes().await?;
    let selected = touchline_export::select_episodes(&episodes, version, &options)
        .map_err(|e| ApiError::Unprocessable(touchline_store::error_line(&e)))?;
    if selected.len() > config.export_max_episodes {
        return Err(ApiError::Unprocessable(format!(
            "the selection holds {} episodes; one export takes at most {} (export_max_episodes): narrow it with where, systems, tasks or episodes",
            selected.len(),
            config.export_max_episodes
        )));
    }
    // The version is fixed now: the export is of what was asked for, whatever lands meanwhile.
    request.version = Some(version);
    let limits = ExportLimits {
        pending: i64::try_from(config.export_max_pending).unwrap_or(i64::MAX),
        bytes: i64::try_from(config.export_max_bytes).unwrap_or(i64::MAX),
    };
    let created = service
        .0
        .db
        .create_export(
            &request,
            (as_i64(version), as_i64(selected.len() as u64)),
            &caller.name,
            limits,
        )
        .await?;
    let row = match created {
        Created::Queued(row) => *row,
        Created::TooManyPending(pending) => {
            return Err(ApiError::TooMany(format!(
                "{pending} exports are waiting or being written, the most this service takes (export_max_pending); ask again when one is done"
            )));
        }
        Created::TooManyBytes(kept) => {
            return Err(ApiError::TooMany(format!(
                "the exports kept for download take {kept} bytes, the most this service keeps (export_max_bytes); ask again when one expires"
            )));
        }
    };
    let _ = service.0.db.audit(&caller.name, "export", &row.id, "queued").await;
    service.0.exports_queued.notify_waiters();
    let mut response = (StatusCode::ACCEPTED, axum::Json(&row)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/v1/exports/{}", row.id)) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    Ok(response)
}

async fn export_record(service: &Service, id: &str) -> Result<ExportRecord> {
    if uuid::Uuid::parse_str(id).is_err() {
        return Err(ApiError::NotFound(format!("export {id:?}")));
    }
    service
        .0
        .db
        .export(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("export {id}")))
}

/// An export: its state and progress, on failure one sentence why, and once written where
/// its dataset is (`download`, or `location` in the store's bucket) and until when.
#[utoipa::path(get, path = "/v1/exports/{id}", tag = "exports",
    params(("id" = String, Path, description = "The export's id")),
    responses((status = 200, body = ExportRow), (status = 400, description = "A malformed parameter", body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn get_export(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
) -> Result<axum::Json<ExportRow>> {
    Ok(axum::Json(export_record(&service, &id).await?.row))
}

/// Which exports to list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct ExportsQuery {
    /// Only exports in this state.
    #[param(inline)]
    state: Option<ExportState>,
    /// At most this many, newest first (default 100).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<u32>,
}

/// The newest exports.
#[utoipa::path(get, path = "/v1/exports", tag = "exports", params(ExportsQuery),
    responses((status = 200, body = Vec<ExportRow>), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn list_exports(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(query): Query<ExportsQuery>,
) -> Result<axum::Json<Vec<ExportRow>>> {
    let limit = crate::extract::limit(query.limit, 100, 1000)? as i64;
    Ok(axum::Json(service.0.db.exports(query.state, limit).await?))
}

/// The name of an export's top entry in its tar (and of the tar): what `tar x` makes.
fn entry_name(row: &ExportRow) -> String {
    let short: String = row.id.chars().take(8).collect();
    match row.request.format {
        ExportFormat::Lerobot => format!("touchline-v{}-{short}", row.version),
        ExportFormat::Umi => format!("touchline-v{}-{short}.zarr.zip", row.version),
    }
}

/// A `Write` that sends what is written as pieces of a response body.
struct BodyWriter {
    tx: tokio::sync::mpsc::Sender<std::io::Result<Bytes>>,
    piece: Vec<u8>,
}

/// Bytes sent to the client at a time (and at most four pieces wait for it).
const PIECE: usize = 1 << 20;

impl BodyWriter {
    fn send(&mut self) -> std::io::Result<()> {
        if self.piece.is_empty() {
            return Ok(());
        }
        let piece = std::mem::replace(&mut self.piece, Vec::with_capacity(PIECE));
        self.tx
            .blocking_send(Ok(Bytes::from(piece)))
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the client went away"))
    }
}

impl std::io::Write for BodyWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.piece.extend_from_slice(buf);
        if self.piece.len() >= PIECE {
            self.send()?;
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.send()
    }
}

/// Writes the tar of `path` (a directory or one file) as `name` to `out`.
fn write_tar(path: &Path, name: &str, out: impl std::io::Write) -> std::io::Result<()> {
    let mut tar = tar::Builder::new(out);
    tar.follow_symlinks(false);
    if path.is_dir() {
        tar.append_dir_all(name, path)?;
    } else {
        tar.append_path_with_name(path, name)?;
    }
    tar.into_inner()?.flush()
}

/// The dataset of a succeeded export as a tar stream (a directory for LeRobot, the
/// `.zarr.zip` for UMI), made from its files as it is sent. 409 while it is not written yet
/// or failed; 410 once its files expired; an export in a bucket is read from there.
#[utoipa::path(get, path = "/v1/exports/{id}/dataset.tar", tag = "exports",
    params(("id" = String, Path, description = "The export's id")),
    responses((status = 200, description = "The dataset as a tar", content_type = "application/x-tar", body = Vec<u8>),
        (status = 400, description = "A malformed parameter", body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, description = "Not written (yet)", body = ErrorBody),
        (status = 410, description = "Its files expired", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn download_export(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
) -> Result<Response> {
    let record = export_record(&service, &id).await?;
    let row = &record.row;
    match row.state {
        ExportState::Succeeded => {}
        ExportState::Expired => {
            return Err(ApiError::Gone(format!(
                "export {id}: its files were removed {} s after it was written (export_keep_s); ask for it again",
                service.0.config.export_keep_s
            )));
        }
        ExportState::Failed => {
            return Err(ApiError::Conflict(format!(
                "export {id} failed: {}",
                row.error.as_deref().unwrap_or("no reason recorded")
            )));
        }
        ExportState::Queued | ExportState::Running => {
            return Err(ApiError::Conflict(format!(
                "export {id} is {} ({}: {} of {}); its dataset is ready when its state is succeeded",
                row.state.as_str(),
                row.stage,
                row.done,
                row.total
            )));
        }
    }
    let name = entry_name(row);
    let disposition = HeaderValue::from_str(&format!("attachment; filename=\"{name}.tar\""))
        .unwrap_or(HeaderValue::from_static("attachment"));
    let body = if let Some(location) = &row.location {
        let key = format!("{BUCKET_PREFIX}/{id}.tar");
        match service.0.store.blob_stream(&key).await {
            Ok(stream) => Body::from_stream(stream),
            // Removed between the row's read and this one: its time is up.
            Err(_) if row.expires_ms.is_some_and(|t| t <= now_ms()) => {
                return Err(ApiError::Gone(format!(
                    "export {id}: its files were removed (export_keep_s)"
                )));
            }
            Err(e) => {
                tracing::error!(location = %location, error = %touchline_store::error_line(&e), "cannot read an export");
                return Err(ApiError::Store(e));
            }
        }
    } else {
        let path = PathBuf::from(record.path.as_deref().unwrap_or_default());
        if !path.exists() {
            return Err(ApiError::Conflict(format!(
                "export {id}: its files are not on this server (another replica wrote them); ask that one, or use a store in a bucket"
            )));
        }
        // Each download holds a blocking thread while it is read: as many at once as batch
        // streams (`max_streams`), the rest wait for a slot.
        let permit = Arc::clone(&service.0.streams)
            .acquire_owned()
            .await
            .map_err(|_| ApiError::Internal("the stream slots are closed".into()))?;
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let writer = BodyWriter {
            tx: tx.clone(),
            piece: Vec::with_capacity(PIECE),
        };
        // Reading files and framing them is blocking I/O: off the runtime's threads.
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            if let Err(e) = write_tar(&path, &name, writer) {
                if e.kind() != std::io::ErrorKind::BrokenPipe {
                    tracing::error!(path = %path.display(), error = %e, "cannot send an export");
                }
                let _ = tx.blocking_send(Err(e));
            }
        });
        Body::from_stream(tokio_stream_of(rx))
    };
    let mut response = (StatusCode::OK, body).into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/x-tar"));
    headers.insert(header::CONTENT_DISPOSITION, disposition);
    Ok(response)
}

/// The pieces `rx` receives, as a stream.
fn tokio_stream_of(
    rx: tokio::sync::mpsc::Receiver<std::io::Result<Bytes>>,
) -> impl futures::Stream<Item = std::io::Result<Bytes>> {
    futures::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|item| (item, rx)) })
}

impl Service {
    /// Runs exports until `shutdown` turns true; a running one is parked (back to the queue)
    /// if it has not finished within `shutdown_grace_s`.
    pub(crate) async fn run_exports(self, mut shutdown: watch::Receiver<bool>) {
        let lease_ms = as_i64(self.0.config.job_lease_s.max(1) * 1000);
        loop {
            if *shutdown.borrow() {
                return;
            }
            let claimed = match self.0.db.claim_export(&self.0.owner, lease_ms).await {
                Ok(claimed) => claimed,
                Err(e) => {
                    tracing::error!(error = %touchline_store::error_line(&e), "cannot take an export");
                    None
                }
            };
            let Some(record) = claimed else {
                let notified = self.0.exports_queued.notified();
                tokio::select! {
                    () = notified => {}
                    () = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = shutdown.changed() => {}
                }
                continue;
            };
            let (id, attempt) = (record.row.id.clone(), record.row.attempts);
            let work = self.clone().run_export(record, lease_ms);
            tokio::pin!(work);
            tokio::select! {
                () = &mut work => {}
                _ = wait_true(shutdown.clone()) => {
                    let grace = Duration::from_secs(self.0.config.shutdown_grace_s);
                    if tokio::time::timeout(grace, &mut work).await.is_err() {
                        let lease = crate::db::ExportLease { id: &id, owner: &self.0.owner, attempt };
                        match self.0.db.release_export(&lease).await {
                            Ok(parked) => tracing::warn!(export = %id, parked, "shutdown: export parked for the next start"),
                            Err(e) => tracing::error!(error = %touchline_store::error_line(&e), "cannot park the export"),
                        }
                    }
                    return;
                }
            }
        }
    }

    /// Where an export's files are written on this host: one directory per attempt, so that
    /// a runner whose lease lapsed never writes into (or removes) its successor's files.
    fn export_dir(&self, id: &str) -> PathBuf {
        self.0.dir.join("exports").join(id)
    }

    fn attempt_dir(&self, row: &ExportRow) -> PathBuf {
        self.export_dir(&row.id).join(row.attempts.to_string())
    }

    async fn run_export(self, record: ExportRecord, lease_ms: i64) {
        let row = record.row;
        let span = tracing::info_span!("export", id = %row.id, attempt = row.attempts);
        let _enter = span.enter();
        if row.attempts > self.0.config.max_job_attempts {
            let why = format!(
                "the export was started {} times and a server stopped during each; ask for it again",
                row.attempts - 1
            );
            if let Err(e) = self.0.db.fail_export(&row.id, &why).await {
                tracing::error!(error = %touchline_store::error_line(&e), "cannot fail the export");
            }
            return;
        }
        let progress = Arc::new(JobProgress::default());
        let (done_tx, done_rx) = watch::channel(false);
        let reporter = tokio::spawn(report_progress(
            self.clone(),
            Leased::Export { attempt: row.attempts },
            row.id.clone(),
            Arc::clone(&progress),
            lease_ms,
            done_rx,
        ));
        let outcome = self.write_export(&row, &progress).await;
        let _ = done_tx.send(true);
        let _ = reporter.await;
        let work = self.attempt_dir(&row);
        let outcome = match outcome {
            Ok(done) => done,
            Err(e) => {
                let _ = tokio::fs::remove_dir_all(&work).await;
                let _ = tokio::fs::remove_dir(self.export_dir(&row.id)).await;
                ExportOutcome::Failed(touchline_store::error_line(&e).replace(&format!("{}/", work.display()), ""))
            }
        };
        let result = match &outcome {
            ExportOutcome::Succeeded { .. } => "ok".to_owned(),
            ExportOutcome::Failed(why) => why.clone(),
        };
        tracing::info!(result = %result, "export over");
        let lease = crate::db::ExportLease {
            id: &row.id,
            owner: &self.0.owner,
            attempt: row.attempts,
        };
        match self.0.db.finish_export(&lease, outcome).await {
            Ok(true) => {}
            Ok(false) => {
                // Another runner took the export over: the row and its files are that one's.
                tracing::warn!("the export's lease lapsed before it was written; its files are removed");
                let _ = tokio::fs::remove_dir_all(&work).await;
                return;
            }
            Err(e) => tracing::error!(error = %touchline_store::error_line(&e), "cannot record the export's outcome"),
        }
        let _ = self.0.db.audit(&row.created_by, "export.done", &row.id, &result).await;
    }

    async fn write_export(&self, row: &ExportRow, progress: &Arc<JobProgress>) -> Result<ExportOutcome> {
        let work = self.attempt_dir(row);
        // An attempt starts from scratch (an earlier one's files go when the export expires).
        let _ = tokio::fs::remove_dir_all(&work).await;
        tokio::fs::create_dir_all(&work).await.map_err(ApiError::io(&work))?;
        let out = match row.request.format {
            ExportFormat::Lerobot => work.join("dataset"),
            ExportFormat::Umi => work.join("dataset.zarr.zip"),
        };
        let options = options(&row.request, out.clone())?;
        let version = u64::try_from(row.version).ok();
        let snapshot = self.0.store.snapshot(version).await?;
        progress.set("exporting episodes", 0, u64::try_from(row.episodes).unwrap_or(0));
        let report_progress = |done: usize, total: usize| progress.set("exporting episodes", done as u64, total as u64);
        let report = match row.request.format {
            ExportFormat::Lerobot => touchline_export::export_lerobot(&snapshot, &options, &report_progress).await,
            ExportFormat::Umi => touchline_export::export_umi(&snapshot, &options, &report_progress).await,
        }
        .map_err(|e| ApiError::Unprocessable(touchline_store::error_line(&e)))?;
        let mut json = serde_json::to_value(&report).map_err(|e| ApiError::Internal(format!("export report: {e}")))?;
        // The server's own paths are not the client's business.
        if let Some(object) = json.as_object_mut() {
            object.remove("out");
        }
        let expires_ms = now_ms().saturating_add(as_i64(self.0.config.export_keep_s).saturating_mul(1000));
        if self.0.store.is_local() {
            // The report's bytes are the export's files as published (the export measures
            // them once, before the rename).
            return Ok(ExportOutcome::Succeeded {
                report: json,
                bytes: as_i64(report.bytes),
                path: Some(out.display().to_string()),
                location: None,
                expires_ms,
            });
        }
        // A store in a bucket: the tar goes beside it, readable from any replica.
        progress.set("uploading", 0, 0);
        let tar = work.join("dataset.tar");
        let (from, to, name) = (out.clone(), tar.clone(), entry_name(row));
        tokio::task::spawn_blocking(move || {
            let file = std::fs::File::create(&to)?;
            write_tar(&from, &name, std::io::BufWriter::new(file))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("writing the export's tar: {e}")))?
        .map_err(ApiError::io(&tar))?;
        let key = format!("{BUCKET_PREFIX}/{}.tar", row.id);
        let bytes = self.0.store.put_blob(&key, &tar).await?;
        let _ = tokio::fs::remove_dir_all(&work).await;
        // The export's directory too, unless another attempt still writes there.
        let _ = tokio::fs::remove_dir(self.export_dir(&row.id)).await;
        Ok(ExportOutcome::Succeeded {
            report: json,
            bytes: as_i64(bytes),
            path: None,
            location: Some(self.0.store.url_of(&key)),
            expires_ms,
        })
    }

    /// Removes the files of exports whose time is up, every `every` until `shutdown`.
    pub(crate) async fn expire_exports(self, every: Duration, mut shutdown: watch::Receiver<bool>) {
        loop {
            match self.0.db.expirable_exports(now_ms()).await {
                Ok(due) => {
                    for record in due {
                        self.expire(&record).await;
                    }
                }
                Err(e) => tracing::warn!(error = %touchline_store::error_line(&e), "cannot look for expired exports"),
            }
            tokio::select! {
                () = tokio::time::sleep(every) => {}
                _ = shutdown.changed() => return,
            }
        }
    }

    /// Removes an expired export's files, then marks it: a removal that fails is tried again
    /// at the next sweep, and the kept bytes count it until it is gone. A bucket's export is
    /// removed by any server; a host's only by the servers that share its service directory
    /// (another host's sweeper leaves it to that host's).
    async fn expire(&self, record: &ExportRecord) {
        let id = &record.row.id;
        if record.row.location.is_some() {
            if let Err(e) = self.0.store.remove_blob(&format!("{BUCKET_PREFIX}/{id}.tar")).await {
                tracing::warn!(export = %id, error = %touchline_store::error_line(&e), "cannot remove an expired export");
                return;
            }
        } else if !record
            .path
            .as_deref()
            .is_some_and(|p| Path::new(p).starts_with(&self.0.dir))
        {
            return;
        }
        match tokio::fs::remove_dir_all(self.export_dir(id)).await {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                tracing::warn!(export = %id, error = %e, "cannot remove an expired export");
                return;
            }
            _ => {}
        }
        match self.0.db.mark_expired(id).await {
            Ok(true) => tracing::info!(export = %id, "expired export removed"),
            Ok(false) => {}
            Err(e) => {
                tracing::warn!(export = %id, error = %touchline_store::error_line(&e), "cannot mark an export expired")
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(format: ExportFormat) -> ExportRequest {
        ExportRequest {
            format,
            version: None,
            selection: None,
            systems: Vec::new(),
            tasks: Vec::new(),
            episodes: Vec::new(),
            image_size: ExportImageSize::default(),
            encode: ExportEncode::default(),
        }
    }

    #[test]
    fn a_bad_expression_is_refused_naming_the_field() {
        let mut asked = request(ExportFormat::Lerobot);
        asked.selection = Some("valid and (".into());
        let error = options(&asked, PathBuf::new()).unwrap_err();
        assert_eq!(error.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(error.to_string().starts_with("where: "), "{error}");
    }

    #[test]
    fn requests_past_the_documented_bounds_are_malformed() {
        let mut asked = request(ExportFormat::Lerobot);
        asked.version = Some(0);
        assert_eq!(
            options(&asked, PathBuf::new()).unwrap_err().status(),
            StatusCode::BAD_REQUEST
        );
        asked.version = Some(1 << 53);
        assert_eq!(
            options(&asked, PathBuf::new()).unwrap_err().status(),
            StatusCode::BAD_REQUEST
        );
        asked.version = Some((1 << 53) - 1);
        let out = PathBuf::from("out");
        assert_eq!(options(&asked, out.clone()).unwrap().out, out);
        asked.selection = Some("a".repeat(4097));
        assert!(
            options(&asked, PathBuf::new())
                .unwrap_err()
                .to_string()
                .contains("at most 4096")
        );
        asked.selection = None;
        asked.systems = vec!["tacumi".into(); 65];
        assert!(
            options(&asked, PathBuf::new())
                .unwrap_err()
                .to_string()
                .starts_with("systems: 65 items")
        );
    }

    #[test]
    fn lerobot_options_are_refused_for_umi() {
        let mut asked = request(ExportFormat::Umi);
        asked.encode = ExportEncode::Av1;
        let error = options(&asked, PathBuf::new()).unwrap_err();
        assert!(error.to_string().contains("options of a LeRobot export"), "{error}");
        let asked = request(ExportFormat::Lerobot);
        let made = options(&asked, PathBuf::from("x")).unwrap();
        assert_eq!(made.out, PathBuf::from("x"));
        assert!(!made.overwrite);
    }

    #[test]
    fn a_tar_holds_the_directory_under_its_name() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("d/meta")).unwrap();
        std::fs::write(dir.path().join("d/meta/info.json"), b"{}").unwrap();
        let mut bytes = Vec::new();
        write_tar(&dir.path().join("d"), "touchline-v3-abc", &mut bytes).unwrap();
        let mut archive = tar::Archive::new(bytes.as_slice());
        let names: Vec<String> = archive
            .entries()
            .unwrap()
            .map(|e| e.unwrap().path().unwrap().display().to_string())
            .collect();
        assert!(
            names.contains(&"touchline-v3-abc/meta/info.json".to_owned()),
            "{names:?}"
        );
    }
}
