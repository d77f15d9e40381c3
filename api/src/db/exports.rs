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
    // Known fields only: a row a newer build stored reads on.
    let mut parse = serde_json::Deserializer::from_str(&request);
    let request =
        ExportRequest::deserialize_known(&mut parse).map_err(|_| ApiError::corrupt_row("exports.request", &request))?;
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

/// The bounds a new export is refused over.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExportLimits {
    /// Exports waiting or being written.
    pub(crate) pending: i64,
    /// Bytes the succeeded exports keep.
    pub(crate) bytes: i64,
}

/// What asking for a new export gave.
#[derive(Debug)]
pub(crate) enum Created {
    /// Queued.
    Queued(Box<ExportRow>),
    /// Refused: this many exports are waiting or being written.
    TooManyPending(i64),
    /// Refused: the kept exports take this many bytes.
    TooManyBytes(i64),
}

impl Db {
    /// Records a new export of `episodes` episodes of `version`, queued, unless `limits`
    /// are reached: the count and the insert are one statement (and on PostgreSQL one
    /// transaction under an advisory lock), so that requests at once cannot all pass a count
    /// that each read before the others inserted.
    pub(crate) async fn create_export(
        &self,
        request: &ExportRequest,
        (version, episodes): (i64, i64),
        created_by: &str,
        limits: ExportLimits,
    ) -> Result<Created> {
        let id = uuid::Uuid::new_v4().to_string();
        let now = now_ms();
        let text = serde_json::to_string(request).map_err(|e| ApiError::BadRequest(format!("export request: {e}")))?;
        let insert = sqlx::query(
            "INSERT INTO exports (id, request, format, version, episodes, state, stage, done, total, lease_until_ms, \
             attempts, created_by, created_ms, updated_ms) \
             SELECT $1, $2, $3, $4, $5, 'queued', 'queued', 0, 0, 0, 0, $6, $7, $7 \
             WHERE (SELECT COUNT(*) FROM exports WHERE state IN ('queued', 'running')) < $8 \
             AND (SELECT COALESCE(SUM(CASE WHEN state = 'succeeded' THEN bytes ELSE 0 END), 0) FROM exports) < $9",
        )
        .bind(&id)
        .bind(text)
        .bind(request.format.as_str())
        .bind(version)
        .bind(episodes)
        .bind(created_by)
        .bind(now)
        .bind(limits.pending)
        .bind(limits.bytes);
        let inserted = if self.is_postgres() {
            let mut txn = self.pool.begin().await.map_err(db_error("recording an export"))?;
            // One lock for every export insert (the key is arbitrary, fixed): PostgreSQL's
            // statements read the table as it was when they began.
            sqlx::query("SELECT pg_advisory_xact_lock(7305416911)")
                .execute(&mut *txn)
                .await
                .map_err(db_error("recording an export"))?;
            let done = insert
                .execute(&mut *txn)
                .await
                .map_err(db_error("recording an export"))?;
            txn.commit().await.map_err(db_error("recording an export"))?;
            done
        } else {
            // SQLite runs one writing statement at a time.
            insert
                .execute(&self.pool)
                .await
                .map_err(db_error("recording an export"))?
        };
        if inserted.rows_affected() != 1 {
            let (pending, kept) = self.export_load().await?;
            return Ok(if pending >= limits.pending {
                Created::TooManyPending(pending)
            } else {
                Created::TooManyBytes(kept)
            });
        }
        Ok(Created::Queued(Box::new(
            self.export(&id)
                .await?
                .ok_or_else(|| ApiError::NotFound(format!("export {id}")))?
                .row,
        )))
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
    async fn export_load(&self) -> Result<(i64, i64)> {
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
        // (state, stage, report, error, bytes, path, location, expires_ms)
        type Columns = (
            &'static str,
            Option<&'static str>,
            Option<String>,
            Option<String>,
            Option<i64>,
            Option<String>,
            Option<String>,
            Option<i64>,
        );
        let columns: Columns = match outcome {
            ExportOutcome::Succeeded {
                report,
                bytes,
                path,
                location,
                expires_ms,
            } => (
                "succeeded",
                Some("done"),
                Some(report.to_string()),
                None,
                Some(bytes),
                path,
                location,
                Some(expires_ms),
            ),
            // A failure keeps the stage it failed in.
            ExportOutcome::Failed(why) => ("failed", None, None, Some(why), None, None, None, None),
        };
        let (state, stage, report, error, bytes, path, location, expires_ms) = columns;
        let query = sqlx::query(
            "UPDATE exports SET state = $1, stage = COALESCE($2, stage), report = $3, error = $4, bytes = $5, \
             path = $6, location = $7, expires_ms = $8, updated_ms = $9 \
             WHERE id = $10 AND state = 'running' AND owner = $11 AND attempts = $12",
        )
        .bind(state)
        .bind(stage)
        .bind(report)
        .bind(error)
        .bind(bytes)
        .bind(path)
        .bind(location)
        .bind(expires_ms);
        let finished = query
            .bind(now_ms())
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

    /// Hands the export `lease` holds back to the queue (graceful shutdown parks it): that
    /// one only, so that another runner of this process finishing its own within the grace
    /// keeps it.
    pub(crate) async fn release_export(&self, lease: &ExportLease<'_>) -> Result<bool> {
        let done = sqlx::query(
            "UPDATE exports SET state = 'queued', stage = 'queued', owner = NULL, lease_until_ms = 0, updated_ms = $1 \
             WHERE id = $2 AND owner = $3 AND attempts = $4 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(lease.id)
        .bind(lease.owner)
        .bind(lease.attempt)
        .execute(&self.pool)
        .await
        .map_err(db_error("parking an export"))?;
        Ok(done.rows_affected() == 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> ExportRequest {
        serde_json::from_str(r#"{"format": "lerobot"}"#).unwrap()
    }

    #[tokio::test]
    async fn a_parked_export_is_the_one_its_runner_held_and_bounds_hold_in_the_insert() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::connect(&format!("sqlite://{}", dir.path().join("t.db").display()))
            .await
            .unwrap();
        let limits = ExportLimits {
            pending: 2,
            bytes: 1 << 40,
        };
        let mut ids = Vec::new();
        for _ in 0..2 {
            match db.create_export(&request(), (1, 1), "lab", limits).await.unwrap() {
                Created::Queued(row) => ids.push(row.id),
                other => panic!("{other:?}"),
            }
        }
        assert!(matches!(
            db.create_export(&request(), (1, 1), "lab", limits).await.unwrap(),
            Created::TooManyPending(2)
        ));
        // Two runners of one process (one owner) hold one export each.
        let (a, b) = (
            db.claim_export("proc", 60_000).await.unwrap().unwrap(),
            db.claim_export("proc", 60_000).await.unwrap().unwrap(),
        );
        let lease = |r: &ExportRecord| (r.row.id.clone(), r.row.attempts);
        let ((a_id, a_attempt), (b_id, b_attempt)) = (lease(&a), lease(&b));
        let parked = db
            .release_export(&ExportLease {
                id: &a_id,
                owner: "proc",
                attempt: a_attempt,
            })
            .await
            .unwrap();
        assert!(parked);
        let state = |id: String| {
            let db = db.clone();
            async move { db.export(&id).await.unwrap().unwrap().row.state }
        };
        assert_eq!(state(a_id.clone()).await, ExportState::Queued);
        assert_eq!(
            state(b_id.clone()).await,
            ExportState::Running,
            "the other runner's export is kept"
        );
        // A lease of an earlier attempt parks nothing.
        let stale = ExportLease {
            id: &b_id,
            owner: "proc",
            attempt: b_attempt - 1,
        };
        assert!(!db.release_export(&stale).await.unwrap());
        assert_eq!(state(b_id).await, ExportState::Running);
    }
}
