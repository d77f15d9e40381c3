//! The service's database: tokens, uploads, jobs and the audit log, in SQLite (embedded
//! default) or PostgreSQL (several replicas over one store) through sqlx's `Any` driver and
//! one set of portable migrations, so both run the same statements.

mod exports;

pub(crate) use exports::{Created, ExportLease, ExportLimits, ExportOutcome, ExportRecord};

use std::borrow::Cow;
use std::fmt;
use std::str::FromStr;
use std::time::{SystemTime, UNIX_EPOCH};

use futures::future::BoxFuture;
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::migrate::{Migration, MigrationSource, MigrationType, Migrator};
use sqlx::{AnyPool, Row as _};
use utoipa::ToSchema;

pub(crate) use touchline_client::{JobRow, JobState, UploadRow, UploadState};

use crate::error::{ApiError, Result};

/// The migrations, compiled in: the binary needs no files beside it.
#[derive(Debug)]
struct Embedded;

impl MigrationSource<'static> for Embedded {
    fn resolve(self) -> BoxFuture<'static, std::result::Result<Vec<Migration>, sqlx::error::BoxDynError>> {
        Box::pin(async {
            Ok(vec![
                Migration::new(
                    1,
                    Cow::Borrowed("service"),
                    MigrationType::Simple,
                    Cow::Borrowed(include_str!("../../migrations/0001_service.sql")),
                    false,
                ),
                Migration::new(
                    2,
                    Cow::Borrowed("exports"),
                    MigrationType::Simple,
                    Cow::Borrowed(include_str!("../../migrations/0002_exports.sql")),
                    false,
                ),
                Migration::new(
                    3,
                    Cow::Borrowed("upload operator"),
                    MigrationType::Simple,
                    Cow::Borrowed(include_str!("../../migrations/0003_upload_operator.sql")),
                    false,
                ),
            ])
        })
    }
}

/// An upload about to receive its bytes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct NewUpload<'a> {
    /// Its id.
    pub id: &'a str,
    /// The file name (made safe).
    pub filename: &'a str,
    /// The collection system the client named.
    pub system: Option<&'a str>,
    /// The total size the client announced.
    pub declared_size: Option<i64>,
    /// Where its bytes go.
    pub path: &'a str,
    /// The token that makes it.
    pub created_by: &'a str,
    /// The operator the client named.
    pub operator: Option<&'a str>,
}

/// What a token may do; each role may do what the ones before it may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads and training batches.
    Reader,
    /// A reader that may also upload recordings.
    Uploader,
    /// An uploader that may also manage tokens and delete.
    Admin,
}

impl Role {
    /// The role's name as stored and typed.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Reader => "reader",
            Role::Uploader => "uploader",
            Role::Admin => "admin",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "reader" => Ok(Role::Reader),
            "uploader" => Ok(Role::Uploader),
            "admin" => Ok(Role::Admin),
            other => Err(format!("role {other:?}: expected reader, uploader or admin")),
        }
    }
}

/// A token as `token list` shows it (never the token itself).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, ToSchema)]
pub struct TokenInfo {
    /// Its unique name.
    pub name: String,
    /// What it may do.
    pub role: Role,
    /// When it was made (ms since the Unix epoch).
    pub created_ms: i64,
    /// When it was revoked, if it was.
    pub revoked_ms: Option<i64>,
}

/// A new token: shown once, stored only as its hash.
#[derive(Debug, Clone, Serialize)]
pub struct NewToken {
    /// Its name.
    pub name: String,
    /// Its role.
    pub role: Role,
    /// The bearer token.
    pub token: String,
}

/// Who made a request: the name and role of its token.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// The token's name (the audit log's actor).
    pub name: String,
    /// Its role.
    pub role: Role,
}

fn upload_state(s: &str) -> Result<UploadState> {
    UploadState::from_name(s).ok_or_else(|| ApiError::corrupt_row("uploads.state", s))
}

fn job_state(s: &str) -> Result<JobState> {
    JobState::from_name(s).ok_or_else(|| ApiError::corrupt_row("jobs.state", s))
}

/// One entry of the audit log.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, ToSchema)]
pub struct AuditEntry {
    /// When (ms since the Unix epoch).
    pub at_ms: i64,
    /// The token's name (`cli` for the command line).
    pub actor: String,
    /// What was done (`upload`, `token.create`, ...).
    pub action: String,
    /// On what.
    pub target: String,
    /// How it ended (`ok` or the error).
    pub result: String,
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

/// The sha256 a token is stored as. Tokens are 256 random bits, so a fast hash suffices
/// (a slow password hash protects guessable secrets, which these are not).
pub(crate) fn token_hash(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

fn db_error(context: &'static str) -> impl FnOnce(sqlx::Error) -> ApiError {
    move |source| ApiError::Database { context, source }
}

fn upload_from(row: &AnyRow) -> Result<UploadRow> {
    let get = |e| ApiError::Database {
        context: "reading an upload row",
        source: e,
    };
    Ok(UploadRow {
        id: row.try_get("id").map_err(get)?,
        filename: row.try_get("filename").map_err(get)?,
        system: row.try_get("system").map_err(get)?,
        declared_size: row.try_get("declared_size").map_err(get)?,
        received: row.try_get("received").map_err(get)?,
        sha256: row.try_get("sha256").map_err(get)?,
        kind: row.try_get("kind").map_err(get)?,
        state: upload_state(&row.try_get::<String, _>("state").map_err(get)?)?,
        path: row.try_get("path").map_err(get)?,
        job_id: row.try_get("job_id").map_err(get)?,
        created_by: row.try_get("created_by").map_err(get)?,
        created_ms: row.try_get("created_ms").map_err(get)?,
        operator: row.try_get("operator").map_err(get)?,
    })
}

fn job_from(row: &AnyRow) -> Result<JobRow> {
    let get = |e| ApiError::Database {
        context: "reading a job row",
        source: e,
    };
    let report: Option<String> = row.try_get("report").map_err(get)?;
    Ok(JobRow {
        id: row.try_get("id").map_err(get)?,
        upload_id: row.try_get("upload_id").map_err(get)?,
        state: job_state(&row.try_get::<String, _>("state").map_err(get)?)?,
        stage: row.try_get("stage").map_err(get)?,
        done: row.try_get("done").map_err(get)?,
        total: row.try_get("total").map_err(get)?,
        error: row.try_get("error").map_err(get)?,
        report: report.and_then(|r| serde_json::from_str(&r).ok()),
        version: row.try_get("version").map_err(get)?,
        attempts: row.try_get("attempts").map_err(get)?,
        created_ms: row.try_get("created_ms").map_err(get)?,
        updated_ms: row.try_get("updated_ms").map_err(get)?,
    })
}

const UPLOAD_COLUMNS: &str = "id, filename, system, declared_size, received, sha256, kind, state, path, job_id, created_by, created_ms, operator";
const JOB_COLUMNS: &str =
    "id, upload_id, state, stage, done, total, error, report, version, attempts, created_ms, updated_ms";

/// A pool of connections to the service's database, migrated.
#[derive(Debug, Clone)]
pub struct Db {
    pool: AnyPool,
    url: String,
}

impl Db {
    /// Connects to `url` (`sqlite://path` (made if absent) or `postgres://...`) and brings
    /// its schema up to date.
    pub async fn connect(url: &str) -> Result<Self> {
        sqlx::any::install_default_drivers();
        let is_sqlite = url.starts_with("sqlite:");
        let connect_url = if is_sqlite && !url.contains('?') && !url.contains(":memory:") {
            format!("{url}?mode=rwc")
        } else {
            url.to_owned()
        };
        let options = AnyPoolOptions::new().max_connections(if is_sqlite { 4 } else { 16 });
        let pool = options
            .connect(&connect_url)
            .await
            .map_err(|source| ApiError::DatabaseConnect {
                url: redact(url),
                source,
            })?;
        if is_sqlite {
            // Readers and the job runner's writes at once: WAL, and wait for the lock
            // instead of failing with "database is locked".
            for pragma in ["PRAGMA journal_mode = WAL", "PRAGMA busy_timeout = 10000"] {
                sqlx::query(pragma)
                    .execute(&pool)
                    .await
                    .map_err(db_error("setting up SQLite"))?;
            }
        }
        let migrator = Migrator::new(Embedded)
            .await
            .map_err(|source| ApiError::Migrate { source })?;
        migrator
            .run(&pool)
            .await
            .map_err(|source| ApiError::Migrate { source })?;
        Ok(Db { pool, url: redact(url) })
    }

    /// Whether the database is PostgreSQL (else SQLite): the few statements that differ.
    pub(crate) fn is_postgres(&self) -> bool {
        self.url.starts_with("postgres")
    }

    /// The database's URL without its password.
    pub fn url(&self) -> &str {
        &self.url
    }

    // -- tokens ------------------------------------------------------------------------------

    /// Makes a token named `name` with `role`; the name must be new.
    pub async fn create_token(&self, name: &str, role: Role) -> Result<NewToken> {
        if name.is_empty() || name.len() > 128 || !name.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(ApiError::BadRequest(format!(
                "token name {name:?}: expected 1 to 128 printable ASCII characters without spaces"
            )));
        }
        let mut bytes = [0u8; 32];
        rand::Rng::fill(&mut rand::rng(), &mut bytes);
        let token = format!("tl_{}", hex::encode(bytes));
        let inserted = sqlx::query(
            "INSERT INTO tokens (name, role, hash, created_ms) VALUES ($1, $2, $3, $4) ON CONFLICT (name) DO NOTHING",
        )
        .bind(name)
        .bind(role.as_str())
        .bind(token_hash(&token))
        .bind(now_ms())
        .execute(&self.pool)
        .await
        .map_err(db_error("creating a token"))?;
        if inserted.rows_affected() == 0 {
            return Err(ApiError::Conflict(format!("a token named {name:?} exists already")));
        }
        Ok(NewToken {
            name: name.to_owned(),
            role,
            token,
        })
    }

    /// Every token, oldest first.
    pub async fn tokens(&self) -> Result<Vec<TokenInfo>> {
        let rows = sqlx::query("SELECT name, role, created_ms, revoked_ms FROM tokens ORDER BY created_ms, name")
            .fetch_all(&self.pool)
            .await
            .map_err(db_error("listing tokens"))?;
        rows.iter()
            .map(|row| {
                let get = db_error("reading a token row");
                let role: String = row.try_get("role").map_err(get)?;
                Ok(TokenInfo {
                    name: row.try_get("name").map_err(db_error("reading a token row"))?,
                    role: role.parse().map_err(|_| ApiError::corrupt_row("tokens.role", &role))?,
                    created_ms: row.try_get("created_ms").map_err(db_error("reading a token row"))?,
                    revoked_ms: row.try_get("revoked_ms").map_err(db_error("reading a token row"))?,
                })
            })
            .collect()
    }

    /// Revokes the token `name`; false when there is no such live token.
    pub async fn revoke_token(&self, name: &str) -> Result<bool> {
        let done = sqlx::query("UPDATE tokens SET revoked_ms = $1 WHERE name = $2 AND revoked_ms IS NULL")
            .bind(now_ms())
            .bind(name)
            .execute(&self.pool)
            .await
            .map_err(db_error("revoking a token"))?;
        Ok(done.rows_affected() == 1)
    }

    /// Who holds `token`, if it is a live token.
    pub async fn caller(&self, token: &str) -> Result<Option<Caller>> {
        let row = sqlx::query("SELECT name, role FROM tokens WHERE hash = $1 AND revoked_ms IS NULL")
            .bind(token_hash(token))
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("checking a token"))?;
        let Some(row) = row else { return Ok(None) };
        let role: String = row.try_get("role").map_err(db_error("reading a token row"))?;
        Ok(Some(Caller {
            name: row.try_get("name").map_err(db_error("reading a token row"))?,
            role: role.parse().map_err(|_| ApiError::corrupt_row("tokens.role", &role))?,
        }))
    }

    // -- audit -------------------------------------------------------------------------------

    /// Records a write: who, what, on what, and how it ended.
    pub async fn audit(&self, actor: &str, action: &str, target: &str, result: &str) -> Result<()> {
        sqlx::query("INSERT INTO audit (id, at_ms, actor, action, target, result) VALUES ($1, $2, $3, $4, $5, $6)")
            .bind(uuid::Uuid::new_v4().to_string())
            .bind(now_ms())
            .bind(actor)
            .bind(action)
            .bind(target)
            .bind(result)
            .execute(&self.pool)
            .await
            .map_err(db_error("writing the audit log"))?;
        Ok(())
    }

    /// The newest `limit` audit entries, newest first.
    pub async fn audit_log(&self, limit: i64) -> Result<Vec<AuditEntry>> {
        let rows =
            sqlx::query("SELECT at_ms, actor, action, target, result FROM audit ORDER BY at_ms DESC, id LIMIT $1")
                .bind(limit)
                .fetch_all(&self.pool)
                .await
                .map_err(db_error("reading the audit log"))?;
        rows.iter()
            .map(|row| {
                Ok(AuditEntry {
                    at_ms: row.try_get("at_ms").map_err(db_error("reading an audit row"))?,
                    actor: row.try_get("actor").map_err(db_error("reading an audit row"))?,
                    action: row.try_get("action").map_err(db_error("reading an audit row"))?,
                    target: row.try_get("target").map_err(db_error("reading an audit row"))?,
                    result: row.try_get("result").map_err(db_error("reading an audit row"))?,
                })
            })
            .collect()
    }

    // -- uploads -----------------------------------------------------------------------------

    /// Records a new upload receiving into its `path`.
    pub(crate) async fn create_upload(&self, new: &NewUpload<'_>) -> Result<UploadRow> {
        let now = now_ms();
        let id = new.id;
        sqlx::query(
            "INSERT INTO uploads (id, filename, system, declared_size, received, state, path, created_by, created_ms, updated_ms, operator) \
             VALUES ($1, $2, $3, $4, 0, 'receiving', $5, $6, $7, $7, $8)",
        )
        .bind(id)
        .bind(new.filename)
        .bind(new.system)
        .bind(new.declared_size)
        .bind(new.path)
        .bind(new.created_by)
        .bind(now)
        .bind(new.operator)
        .execute(&self.pool)
        .await
        .map_err(db_error("recording an upload"))?;
        self.upload(id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("upload {id}")))
    }

    /// Moves the upload's bytes to `path` (named for ingest).
    pub async fn set_path(&self, id: &str, path: &str) -> Result<()> {
        sqlx::query("UPDATE uploads SET path = $1, updated_ms = $2 WHERE id = $3")
            .bind(path)
            .bind(now_ms())
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(db_error("moving an upload"))?;
        Ok(())
    }

    /// The upload `id`.
    pub async fn upload(&self, id: &str) -> Result<Option<UploadRow>> {
        let row = sqlx::query(&format!("SELECT {UPLOAD_COLUMNS} FROM uploads WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("reading an upload"))?;
        row.as_ref().map(upload_from).transpose()
    }

    /// Records that the server now has `received` bytes of the upload.
    pub async fn set_received(&self, id: &str, received: i64) -> Result<()> {
        sqlx::query("UPDATE uploads SET received = $1, updated_ms = $2 WHERE id = $3")
            .bind(received)
            .bind(now_ms())
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(db_error("recording upload progress"))?;
        Ok(())
    }

    /// Marks the upload refused (its bytes are deleted by the caller).
    pub async fn refuse_upload(&self, id: &str) -> Result<()> {
        sqlx::query("UPDATE uploads SET state = 'refused', updated_ms = $1 WHERE id = $2")
            .bind(now_ms())
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(db_error("refusing an upload"))?;
        Ok(())
    }

    /// Completes the upload with its hash and kind and queues its job; where the same bytes
    /// were uploaded before, returns that upload's job instead (and `true`) and queues nothing.
    pub async fn complete_upload(&self, id: &str, sha256: &str, kind: &str) -> Result<(JobRow, bool)> {
        if let Some(job) = self.job_of_sha(sha256).await? {
            return Ok((job, true));
        }
        let job_id = uuid::Uuid::new_v4().to_string();
        let now = now_ms();
        let mut tx = self.pool.begin().await.map_err(db_error("completing an upload"))?;
        // The unique sha256 settles a race of two uploads of the same bytes: the second's
        // update fails and it takes the first's job.
        let claimed = sqlx::query(
            "UPDATE uploads SET sha256 = $1, kind = $2, state = 'complete', job_id = $3, updated_ms = $4 \
             WHERE id = $5 AND state = 'receiving'",
        )
        .bind(sha256)
        .bind(kind)
        .bind(&job_id)
        .bind(now)
        .bind(id)
        .execute(&mut *tx)
        .await;
        match claimed {
            Ok(done) if done.rows_affected() == 1 => {}
            Ok(_) => {
                return Err(ApiError::Conflict(format!("upload {id} is not receiving bytes")));
            }
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                drop(tx);
                return match self.job_of_sha(sha256).await? {
                    Some(job) => Ok((job, true)),
                    None => Err(ApiError::Conflict(format!(
                        "upload {id}: the same bytes are being uploaded"
                    ))),
                };
            }
            Err(e) => return Err(db_error("completing an upload")(e)),
        }
        sqlx::query(
            "INSERT INTO jobs (id, upload_id, state, stage, done, total, lease_until_ms, attempts, created_ms, updated_ms) \
             VALUES ($1, $2, 'queued', 'queued', 0, 0, 0, 0, $3, $3)",
        )
        .bind(&job_id)
        .bind(id)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(db_error("queueing a job"))?;
        tx.commit().await.map_err(db_error("completing an upload"))?;
        let job = self
            .job(&job_id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("job {job_id}")))?;
        Ok((job, false))
    }

    async fn job_of_sha(&self, sha256: &str) -> Result<Option<JobRow>> {
        let row = sqlx::query("SELECT job_id FROM uploads WHERE sha256 = $1 AND state = 'complete'")
            .bind(sha256)
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("looking up an upload by hash"))?;
        let Some(row) = row else { return Ok(None) };
        let job_id: Option<String> = row.try_get("job_id").map_err(db_error("reading an upload row"))?;
        match job_id {
            Some(id) => self.job(&id).await,
            None => Ok(None),
        }
    }

    // -- jobs --------------------------------------------------------------------------------

    /// The job `id`.
    pub async fn job(&self, id: &str) -> Result<Option<JobRow>> {
        let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("reading a job"))?;
        row.as_ref().map(job_from).transpose()
    }

    /// The sources (their sha256, as the ingest report names them) that jobs of `uploader`'s
    /// uploads ingested: what an uploader may edit.
    pub async fn uploaded_sources(&self, uploader: &str) -> Result<std::collections::BTreeSet<String>> {
        let rows = sqlx::query(
            "SELECT j.report FROM jobs j JOIN uploads u ON u.id = j.upload_id \
             WHERE u.created_by = $1 AND j.state = 'succeeded' AND j.report IS NOT NULL",
        )
        .bind(uploader)
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("reading an uploader's jobs"))?;
        let mut out = std::collections::BTreeSet::new();
        for row in &rows {
            let text: String = row.try_get(0).map_err(db_error("reading a job's report"))?;
            let report: serde_json::Value =
                serde_json::from_str(&text).map_err(|_| ApiError::corrupt_row("jobs.report", &text))?;
            if let Some(sha) = report.get("sha256").and_then(serde_json::Value::as_str) {
                out.insert(sha.to_owned());
            }
        }
        Ok(out)
    }

    /// The newest `limit` jobs, newest first, optionally in one state.
    pub async fn jobs(&self, state: Option<JobState>, limit: i64) -> Result<Vec<JobRow>> {
        let by_state = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE state = $1 ORDER BY created_ms DESC, id LIMIT $2");
        let all = format!("SELECT {JOB_COLUMNS} FROM jobs ORDER BY created_ms DESC, id LIMIT $1");
        let rows = match state {
            Some(state) => sqlx::query(&by_state).bind(state.as_str()).bind(limit),
            None => sqlx::query(&all).bind(limit),
        }
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("listing jobs"))?;
        rows.iter().map(job_from).collect()
    }

    /// How many jobs are in each state.
    pub async fn job_counts(&self) -> Result<Vec<(JobState, i64)>> {
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state")
            .fetch_all(&self.pool)
            .await
            .map_err(db_error("counting jobs"))?;
        let mut counts: Vec<(JobState, i64)> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        for row in &rows {
            let state = job_state(&row.try_get::<String, _>("state").map_err(db_error("counting jobs"))?)?;
            let n: i64 = row.try_get("n").map_err(db_error("counting jobs"))?;
            if let Some(slot) = counts.iter_mut().find(|(s, _)| *s == state) {
                slot.1 = n;
            }
        }
        Ok(counts)
    }

    /// Takes the oldest job that is queued or whose runner's lease lapsed, for `owner` until
    /// `lease_ms` from now. The state is checked again in the update, so two runners racing
    /// for one job (PostgreSQL replicas) cannot both get it.
    pub async fn claim_job(&self, owner: &str, lease_ms: i64) -> Result<Option<(JobRow, UploadRow)>> {
        let now = now_ms();
        let candidate = sqlx::query(
            "SELECT id FROM jobs WHERE state = 'queued' OR (state = 'running' AND lease_until_ms < $1) \
             ORDER BY created_ms, id LIMIT 1",
        )
        .bind(now)
        .fetch_optional(&self.pool)
        .await
        .map_err(db_error("looking for a job"))?;
        let Some(candidate) = candidate else { return Ok(None) };
        let id: String = candidate.try_get("id").map_err(db_error("reading a job row"))?;
        let claimed = sqlx::query(
            "UPDATE jobs SET state = 'running', owner = $1, lease_until_ms = $2, attempts = attempts + 1, updated_ms = $3 \
             WHERE id = $4 AND (state = 'queued' OR (state = 'running' AND lease_until_ms < $3))",
        )
        .bind(owner)
        .bind(now + lease_ms)
        .bind(now)
        .bind(&id)
        .execute(&self.pool)
        .await
        .map_err(db_error("claiming a job"))?;
        if claimed.rows_affected() != 1 {
            return Ok(None);
        }
        let job = self
            .job(&id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("job {id}")))?;
        let upload = self
            .upload(&job.upload_id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("upload {}", job.upload_id)))?;
        Ok(Some((job, upload)))
    }

    /// Records a running job's progress and extends its lease; false when `owner` no longer
    /// holds it (its lease lapsed and another runner took it).
    pub async fn job_progress(
        &self,
        id: &str,
        owner: &str,
        stage: &str,
        done: i64,
        total: i64,
        lease_ms: i64,
    ) -> Result<bool> {
        let now = now_ms();
        let updated = sqlx::query(
            "UPDATE jobs SET stage = $1, done = $2, total = $3, lease_until_ms = $4, updated_ms = $5 \
             WHERE id = $6 AND owner = $7 AND state = 'running'",
        )
        .bind(stage)
        .bind(done)
        .bind(total)
        .bind(now + lease_ms)
        .bind(now)
        .bind(id)
        .bind(owner)
        .execute(&self.pool)
        .await
        .map_err(db_error("recording job progress"))?;
        Ok(updated.rows_affected() == 1)
    }

    /// Ends a job held by `owner`: succeeded with its report and version, or failed with why.
    pub async fn finish_job(
        &self,
        id: &str,
        owner: &str,
        outcome: std::result::Result<(serde_json::Value, Option<i64>), String>,
    ) -> Result<()> {
        let now = now_ms();
        let query = match &outcome {
            Ok((report, version)) => sqlx::query(
                "UPDATE jobs SET state = 'succeeded', stage = 'done', report = $1, version = $2, error = NULL, updated_ms = $3 \
                 WHERE id = $4 AND owner = $5",
            )
            .bind(report.to_string())
            .bind(*version),
            Err(why) => sqlx::query(
                "UPDATE jobs SET state = 'failed', error = $1, version = $2, updated_ms = $3 WHERE id = $4 AND owner = $5",
            )
            .bind(why.clone())
            .bind(None::<i64>),
        };
        query
            .bind(now)
            .bind(id)
            .bind(owner)
            .execute(&self.pool)
            .await
            .map_err(db_error("finishing a job"))?;
        if outcome.is_err() {
            self.forget_hash(id).await?;
        }
        Ok(())
    }

    /// Fails a job whatever its owner (a job that ran out of attempts).
    pub async fn fail_job(&self, id: &str, why: &str) -> Result<()> {
        sqlx::query("UPDATE jobs SET state = 'failed', error = $1, updated_ms = $2 WHERE id = $3")
            .bind(why)
            .bind(now_ms())
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(db_error("failing a job"))?;
        self.forget_hash(id).await
    }

    /// A failed job's bytes may be uploaded again (after a fix to the recording or the
    /// configuration): its upload no longer claims their hash.
    async fn forget_hash(&self, job_id: &str) -> Result<()> {
        sqlx::query("UPDATE uploads SET sha256 = NULL WHERE job_id = $1")
            .bind(job_id)
            .execute(&self.pool)
            .await
            .map_err(db_error("releasing a failed upload's hash"))?;
        Ok(())
    }

    /// Hands `owner`'s running jobs back to the queue (graceful shutdown parks them).
    pub async fn release_jobs(&self, owner: &str) -> Result<u64> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'queued', stage = 'queued', owner = NULL, lease_until_ms = 0, updated_ms = $1 \
             WHERE owner = $2 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(owner)
        .execute(&self.pool)
        .await
        .map_err(db_error("parking jobs"))?;
        Ok(done.rows_affected())
    }
}

/// `url` with any password replaced, for messages and logs.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let userinfo = &url[scheme + 3..at];
            match userinfo.find(':') {
                Some(colon) => format!("{}{}:***{}", &url[..scheme + 3], &userinfo[..colon], &url[at..]),
                None => url.to_owned(),
            }
        }
        _ => url.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_not_shown() {
        assert_eq!(
            redact("postgres://lab:secret@db:5432/touchline"),
            "postgres://lab:***@db:5432/touchline"
        );
        assert_eq!(redact("sqlite:///tmp/a.db"), "sqlite:///tmp/a.db");
    }

    #[test]
    fn roles_are_ordered_and_parsed() {
        assert!(Role::Reader < Role::Uploader && Role::Uploader < Role::Admin);
        assert_eq!("uploader".parse::<Role>(), Ok(Role::Uploader));
        assert!(
            "root"
                .parse::<Role>()
                .unwrap_err()
                .contains("expected reader, uploader or admin")
        );
    }

    #[tokio::test]
    async fn tokens_round_trip_and_revoke_in_sqlite() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::connect(&format!("sqlite://{}", dir.path().join("t.db").display()))
            .await
            .unwrap();
        let token = db.create_token("ci", Role::Uploader).await.unwrap();
        assert!(token.token.starts_with("tl_") && token.token.len() == 67);
        assert_eq!(
            db.caller(&token.token).await.unwrap(),
            Some(Caller {
                name: "ci".into(),
                role: Role::Uploader
            })
        );
        assert!(matches!(
            db.create_token("ci", Role::Admin).await,
            Err(ApiError::Conflict(_))
        ));
        assert!(db.revoke_token("ci").await.unwrap());
        assert!(!db.revoke_token("ci").await.unwrap());
        assert_eq!(db.caller(&token.token).await.unwrap(), None);
        let listed = db.tokens().await.unwrap();
        assert_eq!(listed.len(), 1);
        assert!(listed[0].revoked_ms.is_some());
        // Reconnecting runs the migrations again as a no-op.
        let again = Db::connect(&format!("sqlite://{}", dir.path().join("t.db").display()))
            .await
            .unwrap();
        assert_eq!(again.tokens().await.unwrap().len(), 1);
    }
}
