//! The exports table: asked-for exports, their runners' leases and progress, and the files
//! they left until those expire.

use sqlx::Row as _;
use sqlx::any::AnyRow;
use touchline_client::{ExportFormat, ExportRequest, ExportRow, ExportState};

use super::{Db, db_error, now_ms};
use crate::error::{ApiError, Result};

/// An export as the server keeps it: the row the client sees, and where its files are.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ExportRecord {
    /// What `GET /v1/exports/{id}` answers.
    pub(crate) row: ExportRow,
    /// Where its files are on the host that ran it (the dataset directory or zip file).
    pub(crate) path: Option<String>,
}

const EXPORT_COLUMNS: &str = "id, request, format, version, episodes, state, stage, done, total, error, report, bytes, \
     path, location, attempts, created_by, created_ms, updated_ms, expires_ms";

/// Where a succeeded export is downloaded from.
pub(crate) fn download_path(id: &str) -> String {
    format!("/v1/exports/{id}/dataset.tar")
}

fn export_from(row: &AnyRow) -> Result<ExportRecord> {
    let get = |e| ApiError::Database {
        context: "reading an export row",
        source: e,
    };
    let request: String = row.try_get("request").map_err(get)?;
    let request: ExportRequest =
        serde_json::from_str(&request).map_err(|_| ApiError::corrupt_row("exports.request", &request))?;
    let state: String = row.try_get("state").map_err(get)?;
    let state = ExportState::from_name(&state).ok_or_else(|| ApiError::corrupt_row("exports.state", &state))?;
    let format: String = row.try_get("format").map_err(get)?;
    if ExportFormat::from_name(&format) != Some(request.format) {
        return Err(ApiError::corrupt_row("exports.format", &format));
    }
    let report: Option<String> = row.try_get("report").map_err(get)?;
    let id: String = row.try_get("id").map_err(get)?;
    let location: Option<String> = row.try_get("location").map_err(get)?;
    // Through the service in either case (from the bucket for a store in one).
    let download = (state == ExportState::Succeeded).then(|| download_path(&id));
    Ok(ExportRecord {
        row: ExportRow {
            request,
            state,
            stage: row.try_get("stage").map_err(get)?,
            done: row.try_get("done").map_err(get)?,
            total: row.try_get("total").map_err(get)?,
            error: row.try_get("error").map_err(get)?,
            report: report.and_then(|r| serde_json::from_str(&r).ok()),
            version: row.try_get("version").map_err(get)?,
            episodes: row.try_get("episodes").map_err(get)?,
            bytes: row.try_get("bytes").map_err(get)?,
            download,
            location,
            attempts: row.try_get("attempts").map_err(get)?,
            created_by: row.try_get("created_by").map_err(get)?,
            created_ms: row.try_get("created_ms").map_err(get)?,
            updated_ms: row.try_get("updated_ms").map_err(get)?,
            expires_ms: row.try_get("expires_ms").map_err(get)?,
            id,
        },
        path: row.try_get("path").map_err(get)?,
    })
}

/// What a runner holds: the export, as claimed by `owner` on attempt `attempt`. Updates
/// match all three, so a runner whose lease lapsed (and whose export another runner, maybe of
/// the same process, took over) changes nothing.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExportLease<'a> {
    pub(crate) id: &'a str,
    pub(crate) owner: &'a str,
    pub(crate) attempt: i64,
}

/// How a runner's export ended.
#[derive(Debug, Clone)]
pub(crate) enum ExportOutcome {
    /// Written: its report, the bytes its files take, where they are, and until when.
    Succeeded {
        report: serde_json::Value,
        bytes: i64,
        path: Option<String>,
        location: Option<String>,
        expires_ms: i64,
    },
    /// Stopped, with one sentence why.
    Failed(String),
}

impl Db {
    /// Records a new export of `episodes` episodes of `version`, queued.
    pub(crate) async fn create_export(
        &self,
        request: &ExportRequest,
        version: i64,
        episodes: i64,
        created_by: &str,
    ) -> Result<ExportRow> {
        let id = uuid::Uuid::new_v4().to_string();
        let now = now_ms();
        let text = serde_json::to_string(request).map_err(|e| ApiError::BadRequest(format!("export request: {e}")))?;
        sqlx::query(
            "INSERT INTO exports (id, request, format, version, episodes, state, stage, done, total, lease_until_ms, \
             attempts, created_by, created_ms, updated_ms) \
             VALUES ($1, $2, $3, $4, $5, 'queued', 'queued', 0, 0, 0, 0, $6, $7, $7)",
        )
        .bind(&id)
        .bind(text)
        .bind(request.format.as_str())
        .bind(version)
        .bind(episodes)
        .bind(created_by)
        .bind(now)
        .execute(&self.pool)
        .await
        .map_err(db_error("recording an export"))?;
        Ok(self
            .export(&id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("export {id}")))?
            .row)
    }

    /// The export `id`.
    pub(crate) async fn export(&self, id: &str) -> Result<Option<ExportRecord>> {
        let row = sqlx::query(&format!("SELECT {EXPORT_COLUMNS} FROM exports WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("reading an export"))?;
        row.as_ref().map(export_from).transpose()
    }

    /// The newest `limit` exports, newest first, optionally in one state.
    pub(crate) async fn exports(&self, state: Option<ExportState>, limit: i64) -> Result<Vec<ExportRow>> {
        let by_state =
            format!("SELECT {EXPORT_COLUMNS} FROM exports WHERE state = $1 ORDER BY created_ms DESC, id LIMIT $2");
        let all = format!("SELECT {EXPORT_COLUMNS} FROM exports ORDER BY created_ms DESC, id LIMIT $1");
        let rows = match state {
            Some(state) => sqlx::query(&by_state).bind(state.as_str()).bind(limit),
            None => sqlx::query(&all).bind(limit),
        }
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("listing exports"))?;
        rows.iter().map(|r| export_from(r).map(|e| e.row)).collect()
    }

    /// Exports waiting or being written, and the bytes the succeeded ones keep: what a new
    /// export is refused over.
    pub(crate) async fn export_load(&self) -> Result<(i64, i64)> {
        let row = sqlx::query(
            // PostgreSQL's SUM of BIGINT is NUMERIC: cast back, as SQLite's already is.
            "SELECT \
             CAST(COALESCE(SUM(CASE WHEN state IN ('queued', 'running') THEN 1 ELSE 0 END), 0) AS BIGINT) AS pending, \
             CAST(COALESCE(SUM(CASE WHEN state = 'succeeded' THEN bytes ELSE 0 END), 0) AS BIGINT) AS kept \
             FROM exports",
        )
        .fetch_one(&self.pool)
        .await
        .map_err(db_error("counting exports"))?;
        let get = db_error("counting exports");
        let pending: i64 = row.try_get("pending").map_err(get)?;
        let kept: i64 = row.try_get("kept").map_err(db_error("counting exports"))?;
        Ok((pending, kept))
    }

    /// Takes the oldest export that is queued or whose runner's lease lapsed, for `owner`
    /// until `lease_ms` from now (checked again in the update, as `claim_job` does).
    pub(crate) async fn claim_export(&self, owner: &str, lease_ms: i64) -> Result<Option<ExportRecord>> {
        let now = now_ms();
        let candidate = sqlx::query(
            "SELECT id FROM exports WHERE state = 'queued' OR (state = 'running' AND lease_until_ms < $1) \
             ORDER BY created_ms, id LIMIT 1",
        )
        .bind(now)
        .fetch_optional(&self.pool)
        .await
        .map_err(db_error("looking for an export"))?;
        let Some(candidate) = candidate else { return Ok(None) };
        let id: String = candidate.try_get("id").map_err(db_error("reading an export row"))?;
        let claimed = sqlx::query(
            "UPDATE exports SET state = 'running', stage = 'starting', owner = $1, lease_until_ms = $2, \
             attempts = attempts + 1, updated_ms = $3 \
             WHERE id = $4 AND (state = 'queued' OR (state = 'running' AND lease_until_ms < $3))",
        )
        .bind(owner)
        .bind(now + lease_ms)
        .bind(now)
        .bind(&id)
        .execute(&self.pool)
        .await
        .map_err(db_error("claiming an export"))?;
        if claimed.rows_affected() != 1 {
            return Ok(None);
        }
        self.export(&id).await
    }

    /// Records a running export's progress and extends its lease; false when `owner` no
    /// longer holds it.
    pub(crate) async fn export_progress(
        &self,
        lease: &ExportLease<'_>,
        stage: &str,
        done: i64,
        total: i64,
        lease_ms: i64,
    ) -> Result<bool> {
        let now = now_ms();
        let updated = sqlx::query(
            "UPDATE exports SET stage = $1, done = $2, total = $3, lease_until_ms = $4, updated_ms = $5 \
             WHERE id = $6 AND owner = $7 AND attempts = $8 AND state = 'running'",
        )
        .bind(stage)
        .bind(done)
        .bind(total)
        .bind(now + lease_ms)
        .bind(now)
        .bind(lease.id)
        .bind(lease.owner)
        .bind(lease.attempt)
        .execute(&self.pool)
        .await
        .map_err(db_error("recording export progress"))?;
        Ok(updated.rows_affected() == 1)
    }

    /// Ends the export `lease` holds; false when it no longer holds it (its lease lapsed and
    /// another runner, maybe of this process, took the export over: the row is that one's).
    pub(crate) async fn finish_export(&self, lease: &ExportLease<'_>, outcome: ExportOutcome) -> Result<bool> {
        let now = now_ms();
        let query = match outcome {
            ExportOutcome::Succeeded {
                report,
                bytes,
                path,
                location,
                expires_ms,
            } => sqlx::query(
                "UPDATE exports SET state = 'succeeded', stage = 'done', report = $1, bytes = $2, path = $3, \
                 location = $4, expires_ms = $5, error = NULL, updated_ms = $6 \
                 WHERE id = $7 AND state = 'running' AND owner = $8 AND attempts = $9",
            )
            .bind(report.to_string())
            .bind(bytes)
            .bind(path)
            .bind(location)
            .bind(expires_ms),
            ExportOutcome::Failed(why) => sqlx::query(
                "UPDATE exports SET state = 'failed', error = $1, bytes = $2, path = $3, location = $4, \
                 expires_ms = $5, updated_ms = $6 \
                 WHERE id = $7 AND state = 'running' AND owner = $8 AND attempts = $9",
            )
            .bind(why)
            .bind(None::<i64>)
            .bind(None::<String>)
            .bind(None::<String>)
            .bind(None::<i64>),
        };
        let finished = query
            .bind(now)
            .bind(lease.id)
            .bind(lease.owner)
            .bind(lease.attempt)
            .execute(&self.pool)
            .await
            .map_err(db_error("finishing an export"))?;
        Ok(finished.rows_affected() == 1)
    }

    /// Fails an export whatever its owner (one that ran out of attempts).
    pub(crate) async fn fail_export(&self, id: &str, why: &str) -> Result<()> {
        sqlx::query("UPDATE exports SET state = 'failed', error = $1, updated_ms = $2 WHERE id = $3")
            .bind(why)
            .bind(now_ms())
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(db_error("failing an export"))?;
        Ok(())
    }

    /// Succeeded exports whose time is up at `now` (a row this build cannot read is logged
    /// and skipped, not a reason to stop expiring the others).
    pub(crate) async fn expirable_exports(&self, now: i64) -> Result<Vec<ExportRecord>> {
        let rows = sqlx::query(&format!(
            "SELECT {EXPORT_COLUMNS} FROM exports WHERE state = 'succeeded' AND expires_ms <= $1"
        ))
        .bind(now)
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("looking for expired exports"))?;
        Ok(rows
            .iter()
            .filter_map(|row| match export_from(row) {
                Ok(record) => Some(record),
                Err(e) => {
                    tracing::warn!(error = %touchline_store::error_line(&e), "an export row this build cannot read");
                    None
                }
            })
            .collect())
    }

    /// Marks a succeeded export `expired` once its files are removed; false when another
    /// sweeper marked it first.
    pub(crate) async fn mark_expired(&self, id: &str) -> Result<bool> {
        let marked = sqlx::query(
            "UPDATE exports SET state = 'expired', stage = 'expired', updated_ms = $1 WHERE id = $2 AND state = 'succeeded'",
        )
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await
        .map_err(db_error("expiring an export"))?;
        Ok(marked.rows_affected() == 1)
    }

    /// Hands `owner`'s running exports back to the queue (graceful shutdown parks them).
    pub(crate) async fn release_exports(&self, owner: &str) -> Result<u64> {
        let done = sqlx::query(
            "UPDATE exports SET state = 'queued', stage = 'queued', owner = NULL, lease_until_ms = 0, updated_ms = $1 \
             WHERE owner = $2 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(owner)
        .execute(&self.pool)
        .await
        .map_err(db_error("parking exports"))?;
        Ok(done.rows_affected())
    }
}
