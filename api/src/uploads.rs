//! Uploads: the body streams to a file in the service directory while its sha256 is
//! computed, never held whole; `POST /v1/uploads` takes a whole recording in one request,
//! `POST /v1/uploads/resumable` + `PATCH /v1/uploads/{id}` (tus-style `Upload-Offset`)
//! take it in pieces that continue from the last byte the server has. Once every byte is in,
//! the upload is inspected (container, archive safety, system) and becomes a job, or the
//! job of the same bytes uploaded before.

use std::path::{Path, PathBuf};
use std::str::FromStr as _;
use std::sync::Arc;

use axum::Json;
use axum::body::Body;
use axum::extract::State;

use crate::extract::{Path as UrlPath, Query};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use futures::StreamExt as _;
use serde::Deserialize;
use sha2::{Digest as _, Sha256};
use tokio::io::AsyncWriteExt as _;
use tokio::sync::Mutex;
use touchline_client::UploadAccepted;
use touchline_store::CollectionSystem;
use utoipa::IntoParams;

use crate::archive::{self, Container};
use crate::db::{NewUpload, UploadRow, UploadState};
use crate::error::{ApiError, ErrorBody, Result};
use crate::state::{Partial, Reader, Service, Uploader};

/// Where a recording is from.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct UploadQuery {
    /// The recording's file name (kept as the episodes' source name).
    filename: Option<String>,
    /// The collection system; detected from the bytes when absent, refused when it disagrees.
    #[param(inline)]
    system: Option<CollectionSystem>,
    /// Who collected the recording: its episodes' operator where the recording names none
    /// (default: the token's name). One line of printable text.
    #[param(min_length = 1, max_length = 128)]
    operator: Option<String>,
}

/// A resumable upload's announcement.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct ResumableQuery {
    /// The recording's file name.
    filename: Option<String>,
    /// The collection system (detected when absent).
    #[param(inline)]
    system: Option<CollectionSystem>,
    /// The total size in bytes (at most `max_upload_bytes`, 413 past it).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    size: u64,
    /// Who collected the recording (as for `POST /v1/uploads`).
    #[param(min_length = 1, max_length = 128)]
    operator: Option<String>,
}

/// The operator an upload names, refused (422) when it is blank, longer than 128 characters
/// or holds control characters: it becomes a label in every quality table.
fn parse_operator(operator: Option<&str>) -> Result<Option<String>> {
    let Some(raw) = operator else { return Ok(None) };
    let trimmed = raw.trim();
    // A line break is refused, not trimmed away: it would say the value was not what was meant.
    if trimmed.is_empty() || trimmed.chars().count() > 128 || raw.chars().any(char::is_control) {
        return Err(ApiError::Unprocessable(format!(
            "operator={raw:?}: expected one line of 1 to 128 printable characters"
        )));
    }
    Ok(Some(trimmed.to_owned()))
}

fn parse_system(system: Option<&str>) -> Result<Option<CollectionSystem>> {
    system
        .map(|s| {
            serde_json::from_value::<CollectionSystem>(serde_json::Value::String(s.to_owned()))
                .map_err(|e| ApiError::BadRequest(format!("system={s:?}: {e}")))
        })
        .transpose()
}

/// A file name that is safe to create: its last component, in a small alphabet.
fn safe_filename(name: Option<&str>) -> String {
    let last = name
        .unwrap_or("")
        .rsplit(['/', '\\'])
        .next()
        .unwrap_or("")
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_') {
                c
            } else {
                '_'
            }
        })
        .collect::<String>();
    let trimmed = last.trim_start_matches('.');
    if trimmed.is_empty() {
        "upload".to_owned()
    } else {
        trimmed.chars().take(200).collect()
    }
}

impl Service {
    fn upload_path(&self, id: &str, filename: &str) -> PathBuf {
        self.0.dir.join("uploads").join(id).join(filename)
    }

    async fn upload_lock(&self, id: &str) -> Arc<Mutex<Option<Partial>>> {
        let mut locks = self.0.upload_locks.lock().await;
        Arc::clone(locks.entry(id.to_owned()).or_default())
    }

    async fn forget_upload(&self, id: &str) {
        self.0.upload_locks.lock().await.remove(id);
    }

    async fn new_upload(
        &self,
        caller: &str,
        filename: Option<&str>,
        system: Option<CollectionSystem>,
        operator: Option<&str>,
        size: Option<u64>,
    ) -> Result<UploadRow> {
        let operator = parse_operator(operator)?;
        // A system no one configured is refused before a byte is stored (a lab names its
        // own in [[ingest.systems]]).
        if let Some(system) = system
            && !self.0.ingest.systems().knows(system)
        {
            // Well-formed (the pattern of a system's name) but not one this service knows:
            // which systems it knows is its configuration, not the document's.
            return Err(ApiError::Unprocessable(format!(
                "system={system}: not a known system (known: {}); a lab names its own in [[ingest.systems]]",
                self.0.ingest.systems().names().join(", ")
            )));
        }
        let max = self.0.config.max_upload_bytes;
        if let Some(size) = size
            && size > max
        {
            return Err(ApiError::TooLarge(format!(
                "the upload has {size} bytes, past service.max_upload_bytes = {max}"
            )));
        }
        let filename = safe_filename(filename);
        let id = uuid::Uuid::new_v4().to_string();
        let path = self.upload_path(&id, &filename);
        if let Some(parent) = path.parent() {
            tokio::fs::create_dir_all(parent).await.map_err(ApiError::io(parent))?;
        }
        tokio::fs::File::create(&path).await.map_err(ApiError::io(&path))?;
        let size = size.map(|s| i64::try_from(s).unwrap_or(i64::MAX));
        let system = system.map(|s| s.to_string());
        let path = path.to_string_lossy();
        self.0
            .db
            .create_upload(&NewUpload {
                id: &id,
                filename: &filename,
                system: system.as_deref(),
                declared_size: size,
                path: &path,
                created_by: caller,
                operator: operator.as_deref(),
            })
            .await
    }

    /// Appends `body` to the upload at `offset` (which must be the bytes the server has);
    /// returns the bytes it has now. A body cut short keeps what arrived.
    async fn append(&self, upload: &UploadRow, offset: u64, body: Body) -> Result<(u64, Option<Partial>)> {
        if upload.state != UploadState::Receiving {
            return Err(ApiError::Conflict(format!(
                "upload {} is {:?}, not receiving bytes",
                upload.id, upload.state
            )));
        }
        let lock = self.upload_lock(&upload.id).await;
        let mut partial = lock.lock().await;
        let path = PathBuf::from(&upload.path);
        let have = tokio::fs::metadata(&path).await.map_err(ApiError::io(&path))?.len();
        if offset != have {
            return Err(ApiError::Conflict(format!(
                "upload {}: the server has {have} bytes; send Upload-Offset: {have}",
                upload.id
            )));
        }
        let mut state = match partial.take() {
            Some(p) if p.offset == have => p,
            // After a restart: hash what is on disk again, at disk speed.
            _ => rehash(&path).await?,
        };
        let max = self.0.config.max_upload_bytes;
        let declared = upload.declared_size.and_then(|s| u64::try_from(s).ok());
        let mut file = tokio::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .await
            .map_err(ApiError::io(&path))?;
        let mut stream = body.into_data_stream();
        let mut outcome = Ok(());
        while let Some(chunk) = stream.next().await {
            let chunk = match chunk {
                Ok(chunk) => chunk,
                Err(e) => {
                    outcome = Err(ApiError::BadRequest(format!("the upload's body was cut short: {e}")));
                    break;
                }
            };
            let after = state.offset + chunk.len() as u64;
            if after > max || declared.is_some_and(|d| after > d) {
                let limit = declared.map_or(format!("service.max_upload_bytes = {max}"), |d| {
                    format!("the announced size {d}")
                });
                outcome = Err(ApiError::TooLarge(format!("the upload passes {limit} bytes")));
                break;
            }
            if let Err(e) = file.write_all(&chunk).await {
                outcome = Err(ApiError::io(&path)(e));
                break;
            }
            state.hasher.update(&chunk);
            state.offset = after;
            self.0.metrics.upload_bytes.inc_by(chunk.len() as u64);
        }
        file.flush().await.map_err(ApiError::io(&path))?;
        let received = i64::try_from(state.offset).unwrap_or(i64::MAX);
        self.0.db.set_received(&upload.id, received).await?;
        match outcome {
            Ok(()) => {
                let offset = state.offset;
                Ok((offset, Some(state)))
            }
            Err(e @ ApiError::TooLarge(_)) => {
                drop(partial);
                self.refuse(upload, &e).await?;
                Err(e)
            }
            Err(e) => {
                *partial = Some(state);
                Err(e)
            }
        }
    }

    async fn refuse(&self, upload: &UploadRow, why: &ApiError) -> Result<()> {
        self.0.db.refuse_upload(&upload.id).await?;
        remove_upload_files(Path::new(&upload.path)).await;
        self.forget_upload(&upload.id).await;
        self.0
            .db
            .audit(
                &upload.created_by,
                "upload",
                &upload.id,
                &touchline_store::error_line(why),
            )
            .await
    }

    /// Every byte is in: inspect, then queue a job (or find the first job of these bytes).
    async fn finish(&self, upload: &UploadRow, partial: Partial) -> Result<UploadAccepted> {
        let sha256 = hex::encode(partial.hasher.finalize());
        let path = PathBuf::from(&upload.path);
        let claimed = parse_system(upload.system.as_deref())?;
        let limits = self.0.ingest.limits.clone();
        let systems = self.0.ingest.systems.clone();
        let inspected = {
            let path = path.clone();
            touchline_store::spawn_cpu("inspecting an upload", move || -> Result<archive::Inspected> {
                let mut head = [0u8; 512];
                let n = read_head(&path, &mut head)?;
                let container = archive::sniff(head.get(..n).unwrap_or(&[])).ok_or_else(|| {
                    ApiError::Unsupported(
                        "the upload is not an MCAP file, a zip or a tar archive (by its first bytes); nothing was stored"
                            .into(),
                    )
                })?;
                archive::inspect(&path, container, claimed, touchline_ingest::Systems(&systems), &limits)
            })
            .await?
        };
        let inspected = match inspected {
            Ok(i) => i,
            Err(e) => {
                self.refuse(upload, &e).await?;
                return Err(e);
            }
        };
        // Ingest names sources by their file name: give MCAP files and zarr zips theirs.
        let path = name_for_ingest(&path, &inspected).await?;
        if path.to_string_lossy() != upload.path {
            self.0.db.set_path(&upload.id, &path.to_string_lossy()).await?;
        }
        // What the job needs to know, so that it does not read the archive again to learn it.
        let kind = format!(
            "{}:{}:{}",
            inspected.container.as_str(),
            // `*`: no claim, the ingest files the episodes by the recording.
            inspected.system.map_or("*".to_owned(), |s| s.to_string()),
            inspected.layout.as_str()
        );
        // A runner on another host reads the bytes from the store: they are there before
        // the job can be claimed.
        let shared = shared_upload_key(&upload.id, &path);
        if self.shares_uploads()
            && let Err(e) = self.0.store.put_blob(&shared, &path).await
        {
            let e = ApiError::from(e);
            self.refuse(upload, &e).await?;
            return Err(e);
        }
        let (job, duplicate) = self.0.db.complete_upload(&upload.id, &sha256, &kind).await?;
        self.forget_upload(&upload.id).await;
        if duplicate {
            remove_upload_files(&path).await;
            if self.shares_uploads() {
                let _ = self.0.store.remove_blob(&shared).await;
            }
        } else {
            self.0.jobs_queued.notify_waiters();
        }
        let result = if duplicate {
            format!("ok: duplicate of job {}", job.id)
        } else {
            format!("ok: job {}", job.id)
        };
        self.0
            .db
            .audit(&upload.created_by, "upload", &upload.id, &result)
            .await?;
        let upload = self
            .0
            .db
            .upload(&upload.id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("upload {}", upload.id)))?;
        Ok(UploadAccepted { upload, job, duplicate })
    }
}

fn read_head(path: &Path, head: &mut [u8]) -> Result<usize> {
    use std::io::Read as _;
    let mut file = std::fs::File::open(path).map_err(ApiError::io(path))?;
    let mut n = 0;
    while n < head.len() {
        let got = file
            .read(head.get_mut(n..).unwrap_or(&mut []))
            .map_err(ApiError::io(path))?;
        if got == 0 {
            break;
        }
        n += got;
    }
    Ok(n)
}

async fn name_for_ingest(path: &Path, inspected: &archive::Inspected) -> Result<PathBuf> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let wanted = match (inspected.container, inspected.layout) {
        (Container::Mcap, _) if !name.ends_with(".mcap") => format!("{name}.mcap"),
        (Container::Zip, archive::Layout::AsIs) if !name.ends_with(".zip") => format!("{name}.zarr.zip"),
        _ => return Ok(path.to_owned()),
    };
    let target = path.with_file_name(wanted);
    tokio::fs::rename(path, &target).await.map_err(ApiError::io(&target))?;
    Ok(target)
}

async fn rehash(path: &Path) -> Result<Partial> {
    let path = path.to_owned();
    touchline_store::spawn_cpu("hashing an upload", move || {
        let mut file = std::fs::File::open(&path).map_err(ApiError::io(&path))?;
        let mut hasher = Sha256::new();
        let offset = std::io::copy(&mut file, &mut hasher).map_err(ApiError::io(&path))?;
        Ok(Partial { hasher, offset })
    })
    .await?
}

/// Removes an upload's file and its folder.
pub(crate) async fn remove_upload_files(path: &Path) {
    let _ = tokio::fs::remove_file(path).await;
    if let Some(parent) = path.parent() {
        let _ = tokio::fs::remove_dir(parent).await;
    }
}

fn content_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| u64::from_str(v).ok())
}

fn accepted(accepted: UploadAccepted) -> Response {
    let status = if accepted.duplicate {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    (status, Json(accepted)).into_response()
}

/// Uploads a whole recording (an MCAP file, or a zip or tar of a LeRobot dataset, a UMI
/// replay buffer or a SLAM-UMI folder) in one request; answers with its ingest job.
#[utoipa::path(post, path = "/v1/uploads", tag = "uploads", params(UploadQuery),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The recording's bytes"),
    responses(
        (status = 202, description = "Queued for ingest", body = UploadAccepted),
        (status = 200, description = "The same bytes were uploaded before: their job", body = UploadAccepted),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 413, description = "Larger than the service's `max_upload_bytes` (`[service]` of touchline.toml)", body = ErrorBody),
        (status = 415, description = "The bytes are not a recording touchline reads: an MCAP file, or a zip or tar of a LeRobot dataset, a UMI replay buffer or a SLAM-UMI folder (the body is binary, so the document cannot say more)", body = ErrorBody),
        (status = 422, description = "Well-formed but refused: an unknown collection system, an operator that is not one line of printable text, an unsafe archive entry, a recording of another system than named", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn upload(
    State(service): State<Service>,
    Uploader(caller): Uploader,
    Query(query): Query<UploadQuery>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response> {
    let upload = service
        .new_upload(
            &caller.name,
            query.filename.as_deref(),
            query.system,
            query.operator.as_deref(),
            content_length(&headers),
        )
        .await?;
    let (_, partial) = service.append(&upload, 0, body).await?;
    let partial = partial.ok_or_else(|| ApiError::BadRequest("the upload's body was cut short".into()))?;
    let upload = service
        .0
        .db
        .upload(&upload.id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("upload {}", upload.id)))?;
    Ok(accepted(service.finish(&upload, partial).await?))
}

/// Announces a recording of `size` bytes to be sent in pieces with `PATCH /v1/uploads/{id}`.
#[utoipa::path(post, path = "/v1/uploads/resumable", tag = "uploads", params(ResumableQuery),
    responses(
        (status = 201, description = "Send the bytes with PATCH from Upload-Offset 0", body = UploadRow),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 413, description = "Larger than the service's `max_upload_bytes` (`[service]` of touchline.toml)", body = ErrorBody),
        (status = 422, description = "An unknown collection system, or an operator that is not one line of printable text", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn create_resumable(
    State(service): State<Service>,
    Uploader(caller): Uploader,
    Query(query): Query<ResumableQuery>,
) -> Result<Response> {
    let upload = service
        .new_upload(
            &caller.name,
            query.filename.as_deref(),
            query.system,
            query.operator.as_deref(),
            Some(query.size),
        )
        .await?;
    service
        .0
        .db
        .audit(&caller.name, "upload.create", &upload.id, "ok")
        .await?;
    let mut response = (StatusCode::CREATED, Json(&upload)).into_response();
    insert_offset(&mut response, 0, upload.declared_size);
    if let Ok(location) = HeaderValue::from_str(&format!("/v1/uploads/{}", upload.id)) {
        response.headers_mut().insert(axum::http::header::LOCATION, location);
    }
    Ok(response)
}

fn insert_offset(response: &mut Response, offset: u64, length: Option<i64>) {
    response
        .headers_mut()
        .insert("upload-offset", HeaderValue::from(offset));
    if let Some(length) = length {
        response
            .headers_mut()
            .insert("upload-length", HeaderValue::from(length));
    }
}

fn upload_offset(headers: &HeaderMap) -> Result<u64> {
    headers
        .get("upload-offset")
        .ok_or_else(|| ApiError::BadRequest("PATCH needs an Upload-Offset header (the bytes the server has)".into()))?
        .to_str()
        .ok()
        .and_then(|v| u64::from_str(v.trim()).ok())
        .ok_or_else(|| ApiError::BadRequest("Upload-Offset: expected a number of bytes".into()))
}

async fn upload_row(service: &Service, id: &str) -> Result<UploadRow> {
    if uuid::Uuid::parse_str(id).is_err() {
        return Err(ApiError::NotFound(format!("upload {id:?}")));
    }
    service
        .0
        .db
        .upload(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("upload {id}")))
}

/// Appends bytes to a resumable upload from `Upload-Offset`; the last piece answers with the
/// ingest job.
#[utoipa::path(patch, path = "/v1/uploads/{id}", tag = "uploads",
    params(("id" = String, Path, description = "The upload's id"),
           ("Upload-Offset" = u64, Header, description = "Bytes the server has (from HEAD)", minimum = 0, maximum = 9007199254740991.0)),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The next bytes (tus clients send application/offset+octet-stream, also accepted)"),
    responses(
        (status = 202, description = "Every byte is in: queued for ingest", body = UploadAccepted),
        (status = 200, description = "Every byte is in; the same bytes came before", body = UploadAccepted),
        (status = 204, description = "Appended; more bytes to come (Upload-Offset says how many the server has)"),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, description = "Upload-Offset is not what the server has", body = ErrorBody),
        (status = 413, description = "Larger than the service's `max_upload_bytes` (`[service]` of touchline.toml)", body = ErrorBody),
        (status = 415, description = "The bytes are not a recording touchline reads: an MCAP file, or a zip or tar of a LeRobot dataset, a UMI replay buffer or a SLAM-UMI folder (the body is binary, so the document cannot say more)", body = ErrorBody),
        (status = 422, description = "Well-formed but refused: an unknown collection system, an operator that is not one line of printable text, an unsafe archive entry, a recording of another system than named", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn patch_upload(
    State(service): State<Service>,
    Uploader(_caller): Uploader,
    UrlPath(id): UrlPath<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response> {
    let offset = upload_offset(&headers)?;
    let upload = upload_row(&service, &id).await?;
    let (have, partial) = service.append(&upload, offset, body).await?;
    let declared = upload.declared_size.and_then(|s| u64::try_from(s).ok());
    if declared == Some(have)
        && let Some(partial) = partial
    {
        let upload = upload_row(&service, &id).await?;
        let mut response = accepted(service.finish(&upload, partial).await?);
        insert_offset(&mut response, have, upload.declared_size);
        return Ok(response);
    }
    if let Some(partial) = partial {
        *service.upload_lock(&id).await.lock().await = Some(partial);
    }
    let mut response = StatusCode::NO_CONTENT.into_response();
    insert_offset(&mut response, have, upload.declared_size);
    Ok(response)
}

/// An upload: its state, the bytes the server has (also as `Upload-Offset`), its job.
#[utoipa::path(get, path = "/v1/uploads/{id}", tag = "uploads",
    params(("id" = String, Path, description = "The upload's id")),
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, body = UploadRow), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn get_upload(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
) -> Result<Response> {
    let upload = upload_row(&service, &id).await?;
    let have = tokio::fs::metadata(&upload.path).await.map_or(0, |m| m.len());
    let have = if upload.state == UploadState::Receiving {
        have
    } else {
        upload.received.max(0) as u64
    };
    let length = upload.declared_size;
    let mut response = Json(upload).into_response();
    insert_offset(&mut response, have, length);
    Ok(response)
}

/// The store object that carries an upload's bytes to a runner on another host.
pub(crate) fn shared_upload_key(upload_id: &str, path: &Path) -> String {
    let name = path
        .file_name()
        .map_or_else(|| "upload".into(), |n| n.to_string_lossy().into_owned());
    format!("_uploads/{upload_id}/{name}")
}
