//! Ingest jobs: runners take queued jobs from the database (or jobs whose runner's lease
//! lapsed: a server that died), unpack archives, run the ingest pipeline with its progress
//! written to the job, and record the outcome. The store's commit protocol makes a job that
//! is run twice land once (the second run finds its bytes present).

use std::convert::Infallible;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Json;
use axum::extract::State;

use crate::extract::{Path as UrlPath, Query};
use axum::response::sse::{Event, KeepAlive, Sse};
use serde::Deserialize;
use tokio::sync::watch;
use touchline_ingest::Progress;
use touchline_store::CollectionSystem;
use utoipa::IntoParams;

use crate::archive::{self, Container, Layout};
use crate::db::{JobRow, JobState, UploadRow};
use crate::error::{ApiError, ErrorBody, Result};
use crate::state::{Reader, Service};

/// The step and count a running job reports.
#[derive(Debug, Clone, Default, PartialEq)]
struct Step {
    stage: String,
    done: u64,
    total: u64,
}

/// A job's or an export's progress, kept for the reporter task to write to its row.
#[derive(Debug, Default)]
pub(crate) struct JobProgress(Mutex<Step>);

impl JobProgress {
    fn get(&self) -> Step {
        self.0.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Now in `stage`, `done` of `total` units.
    pub(crate) fn set(&self, stage: &str, done: u64, total: u64) {
        if let Ok(mut step) = self.0.lock() {
            *step = Step {
                stage: stage.to_owned(),
                done,
                total,
            };
        }
    }
}

/// What a runner holds a lease on: an ingest job, or an export on one attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Leased {
    Job,
    Export { attempt: i64 },
}

impl Progress for JobProgress {
    fn start(&self, label: &str, total: u64) {
        self.set(label, 0, total);
    }
    fn advance(&self, n: u64) {
        if let Ok(mut step) = self.0.lock() {
            step.done = step.done.saturating_add(n);
        }
    }
    fn finish(&self) {}
}

fn as_i64(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

impl Service {
    /// Runs jobs until `shutdown` turns true; then lets the running job finish for
    /// `shutdown_grace_s` and parks it (back to the queue) if it has not.
    pub(crate) async fn run_jobs(self, mut shutdown: watch::Receiver<bool>) {
        let lease_ms = as_i64(self.0.config.job_lease_s.max(1) * 1000);
        loop {
            if *shutdown.borrow() {
                return;
            }
            let claimed = match self.0.db.claim_job(&self.0.owner, lease_ms).await {
                Ok(claimed) => claimed,
                Err(e) => {
                    tracing::error!(error = %touchline_store::error_line(&e), "cannot take a job");
                    None
                }
            };
            let Some((job, upload)) = claimed else {
                // Another replica may queue jobs too: look again within a second.
                let notified = self.0.jobs_queued.notified();
                tokio::select! {
                    () = notified => {}
                    () = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = shutdown.changed() => {}
                }
                continue;
            };
            let work = self.clone().run_job(job.clone(), upload, lease_ms);
            tokio::pin!(work);
            tokio::select! {
                () = &mut work => {}
                _ = wait_true(shutdown.clone()) => {
                    let grace = Duration::from_secs(self.0.config.shutdown_grace_s);
                    if tokio::time::timeout(grace, &mut work).await.is_err() {
                        // Dropping the ingest leaves nothing visible (commits are atomic);
                        // the next server takes the job from the queue.
                        match self.0.db.release_jobs(&self.0.owner).await {
                            Ok(n) => tracing::warn!(job = %job.id, parked = n, "shutdown: job parked for the next start"),
                            Err(e) => tracing::error!(error = %touchline_store::error_line(&e), "cannot park the job"),
                        }
                    }
                    return;
                }
            }
        }
    }

    async fn run_job(self, job: JobRow, upload: UploadRow, lease_ms: i64) {
        let span = tracing::info_span!("job", id = %job.id, upload = %upload.id, attempt = job.attempts);
        let _enter = span.enter();
        let owner = self.0.owner.clone();
        if job.attempts > self.0.config.max_job_attempts {
            let why = format!(
                "the job was started {} times and a server stopped during each; upload the recording again",
                job.attempts - 1
            );
            if let Err(e) = self.0.db.fail_job(&job.id, &why).await {
                tracing::error!(error = %touchline_store::error_line(&e), "cannot fail the job");
            }
            return;
        }
        let progress = Arc::new(JobProgress::default());
        let (done_tx, done_rx) = watch::channel(false);
        let reporter = tokio::spawn(report_progress(
            self.clone(),
            Leased::Job,
            job.id.clone(),
            Arc::clone(&progress),
            lease_ms,
            done_rx,
        ));
        let outcome = self.ingest_upload(&job, &upload, &progress).await;
        let _ = done_tx.send(true);
        let _ = reporter.await;
        let outcome = outcome.map_err(|e| touchline_store::error_line(&e));
        let result = match &outcome {
            Ok(_) => "ok".to_owned(),
            Err(why) => why.clone(),
        };
        tracing::info!(result = %result, "job over");
        if let Err(e) = self.0.db.finish_job(&job.id, &owner, outcome).await {
            tracing::error!(error = %touchline_store::error_line(&e), "cannot record the job's outcome");
        }
        let _ = self.0.db.audit(&upload.created_by, "ingest", &job.id, &result).await;
        let work = self.0.dir.join("jobs").join(&job.id);
        let _ = tokio::fs::remove_dir_all(&work).await;
        crate::uploads::remove_upload_files(Path::new(&upload.path)).await;
        if self.shares_uploads() {
            let key = crate::uploads::shared_upload_key(&upload.id, Path::new(&upload.path));
            if let Err(e) = self.0.store.remove_blob(&key).await {
                tracing::warn!(error = %touchline_store::error_line(&e), "cannot remove the shared upload");
            }
        }
    }

    async fn ingest_upload(
        &self,
        job: &JobRow,
        upload: &UploadRow,
        progress: &Arc<JobProgress>,
    ) -> Result<(serde_json::Value, Option<i64>)> {
        let (container, system, layout) = parse_kind(upload)?;
        let mut source = PathBuf::from(&upload.path);
        let work = self.0.dir.join("jobs").join(&job.id);
        if !source.exists() && self.shares_uploads() {
            // Uploaded to another host: its bytes come through the store.
            progress.start("fetching", 0);
            let key = crate::uploads::shared_upload_key(&upload.id, &source);
            let fetched = work.join("upload").join(source.file_name().unwrap_or_default());
            self.0.store.get_blob(&key, &fetched).await?;
            source = fetched;
        }
        let limits = self.0.ingest.limits.clone();
        let root = match layout {
            Layout::AsIs => source.clone(),
            Layout::Unpack => {
                progress.start("unpacking", 0);
                // A job run again (its server stopped) unpacks from scratch.
                let _ = tokio::fs::remove_dir_all(&work).await;
                let stem = upload_stem(&upload.filename);
                let dest = work.join(stem);
                let (archive_path, dest2) = (source.clone(), dest.clone());
                touchline_store::spawn_cpu("unpacking an upload", move || {
                    archive::unpack(&archive_path, container, &dest2, &limits)?;
                    archive::dataset_root(&dest2)
                })
                .await??
            }
        };
        let config = upload_config(&self.0.ingest, upload);
        let report = touchline_ingest::ingest_path(&self.0.store, &root, system, &config, progress.as_ref())
            .await
            .map_err(|e| {
                ApiError::BadRequest(strip_prefix(&touchline_store::error_line(&e), &work, &source, upload))
            })?;
        let version = report.version.map(as_i64);
        let json = serde_json::to_value(&report).map_err(|e| ApiError::BadRequest(format!("ingest report: {e}")))?;
        Ok((json, version))
    }
}

/// The ingest settings of one upload: its episodes' operator, where the recording names
/// none of its own, is the one the upload named, else the uploading token's name (the
/// service's `[ingest] operator` would name everyone's recordings after one person).
fn upload_config(ingest: &touchline_ingest::IngestConfig, upload: &UploadRow) -> touchline_ingest::IngestConfig {
    let mut config = ingest.clone();
    config.operator = Some(upload.operator.clone().unwrap_or_else(|| upload.created_by.clone()));
    config.upload = Some(touchline_store::UploadOrigin {
        id: upload.id.clone(),
        uploader: upload.created_by.clone(),
    });
    config
}

/// Paths in a failed job's message, as the uploader knows them (inside their archive).
fn strip_prefix(line: &str, work: &Path, source: &Path, upload: &UploadRow) -> String {
    let work = format!("{}/", work.display());
    let line = line.replace(&work, "");
    line.replace(&source.display().to_string(), &upload.filename)
}

fn upload_stem(filename: &str) -> String {
    let stem = [".tar", ".zip"]
        .iter()
        .find_map(|ext| filename.strip_suffix(ext))
        .unwrap_or(filename);
    if stem.is_empty() {
        "dataset".into()
    } else {
        stem.to_owned()
    }
}

/// The upload's `kind` as inspection recorded it: `container:system:layout`.
fn parse_kind(upload: &UploadRow) -> Result<(Container, Option<CollectionSystem>, Layout)> {
    let kind = upload.kind.as_deref().unwrap_or("");
    let corrupt = || ApiError::corrupt_row("uploads.kind", kind);
    let mut parts = kind.split(':');
    let (Some(container), Some(system), Some(layout), None) = (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(corrupt());
    };
    let container = Container::parse(container).ok_or_else(corrupt)?;
    let system = match system {
        "*" => None,
        named => Some(named.parse().map_err(|_| corrupt())?),
    };
    let layout = Layout::parse(layout).ok_or_else(corrupt)?;
    Ok((container, system, layout))
}

pub(crate) async fn wait_true(mut flag: watch::Receiver<bool>) {
    while !*flag.borrow() {
        if flag.changed().await.is_err() {
            // The sender is gone: nobody will ever ask to stop.
            std::future::pending::<()>().await;
        }
    }
}

/// Writes the job's (or export's) progress to the database every quarter second while it
/// changes, and renews its lease; stops when `done` turns true.
pub(crate) async fn report_progress(
    service: Service,
    leased: Leased,
    id: String,
    progress: Arc<JobProgress>,
    lease_ms: i64,
    mut done: watch::Receiver<bool>,
) {
    let mut last: Option<Step> = None;
    let mut renewed = tokio::time::Instant::now();
    let renew_every = Duration::from_millis(u64::try_from(lease_ms / 3).unwrap_or(1000).max(100));
    loop {
        let step = progress.get();
        let changed = last.as_ref() != Some(&step);
        if !step.stage.is_empty() && (changed || renewed.elapsed() >= renew_every) {
            let (db, owner) = (&service.0.db, &service.0.owner);
            let (stage, done, total) = (&step.stage, as_i64(step.done), as_i64(step.total));
            let recorded = match leased {
                Leased::Job => db.job_progress(&id, owner, stage, done, total, lease_ms).await,
                Leased::Export { attempt } => {
                    let lease = crate::db::ExportLease {
                        id: &id,
                        owner,
                        attempt,
                    };
                    db.export_progress(&lease, stage, done, total, lease_ms).await
                }
            };
            match recorded {
                Ok(true) => {}
                Ok(false) => tracing::warn!(id = %id, "the lease lapsed; another runner may hold it"),
                Err(e) => tracing::warn!(error = %touchline_store::error_line(&e), "cannot record progress"),
            }
            renewed = tokio::time::Instant::now();
            last = Some(step);
        }
        tokio::select! {
            _ = done.changed() => return,
            () = tokio::time::sleep(Duration::from_millis(250)) => {}
        }
    }
}

/// Which jobs to list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct JobsQuery {
    /// Only jobs in this state.
    #[param(inline)]
    state: Option<JobState>,
    /// At most this many, newest first (default 100).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<u32>,
}

/// The newest jobs.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs", params(JobsQuery),
    responses((status = 200, body = Vec<JobRow>), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn list_jobs(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(query): Query<JobsQuery>,
) -> Result<Json<Vec<JobRow>>> {
    let limit = crate::extract::limit(query.limit, 100, 1000)? as i64;
    Ok(Json(service.0.db.jobs(query.state, limit).await?))
}

async fn job_row(service: &Service, id: &str) -> Result<JobRow> {
    if uuid::Uuid::parse_str(id).is_err() {
        return Err(ApiError::NotFound(format!("job {id:?}")));
    }
    service
        .0
        .db
        .job(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("job {id}")))
}

/// A job: its state, step and progress, and on failure one sentence why.
#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "The job's id")),
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, body = JobRow), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn get_job(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<JobRow>> {
    Ok(Json(job_row(&service, &id).await?))
}

/// The job's progress as server-sent events: `progress` with the job (JSON) whenever it
/// changes, then one `done` when it is over.
#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs",
    params(("id" = String, Path, description = "The job's id")),
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, description = "Server-sent events", content_type = "text/event-stream", body = String),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn job_events(
    State(service): State<Service>,
    Reader(_caller): Reader,
    UrlPath(id): UrlPath<String>,
) -> Result<Sse<impl futures::Stream<Item = std::result::Result<Event, Infallible>>>> {
    let first = job_row(&service, &id).await?;
    // Read from the database, not this process: the job may run on another replica.
    let stream = futures::stream::unfold(
        (service, Some(first), None::<JobRow>),
        move |(service, next, last)| async move {
            let mut current = match next {
                Some(job) => job,
                None => {
                    if last.as_ref().is_some_and(|j| j.state.is_final()) {
                        return None;
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    match service.0.db.job(last.as_ref().map_or("", |j| j.id.as_str())).await {
                        Ok(Some(job)) => job,
                        _ => return None,
                    }
                }
            };
            // Wait for a change.
            while last.as_ref() == Some(&current) {
                tokio::time::sleep(Duration::from_millis(200)).await;
                current = match service.0.db.job(&current.id).await {
                    Ok(Some(job)) => job,
                    _ => return None,
                };
            }
            let name = if current.state.is_final() { "done" } else { "progress" };
            let event = Event::default()
                .event(name)
                .json_data(&current)
                .unwrap_or_else(|_| Event::default().event(name));
            Some((Ok(event), (service, None, Some(current))))
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}
