//! What every handler shares: the store, the database, the settings, the metrics, the
//! sampler cache, and the token extractors that enforce roles.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use serde::Deserialize;
use tokio::sync::{Mutex, Notify, OnceCell};
use touchline_ingest::IngestConfig;
use touchline_store::Store;
use touchline_transforms::{PairSampler, PairSpec};

use crate::db::{Caller, Db, Role};
use crate::error::{ApiError, Result};
use crate::metrics::Metrics;

/// The service's settings (`[service]` of touchline.toml).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Database URL: `sqlite://path` or `postgres://user:password@host/db`
    /// (default: `sqlite://` in the service directory).
    pub database: Option<String>,
    /// Where uploads and unpacked archives live (default: `<store>.service` beside the store).
    pub dir: Option<PathBuf>,
    /// Largest upload accepted, in bytes.
    pub max_upload_bytes: u64,
    /// Largest JSON request body, in bytes.
    pub max_json_bytes: usize,
    /// Time limit of a request that is not a stream (uploads, batches and events are).
    pub request_timeout_s: u64,
    /// Time a connection has to send a request's head (request line and headers), from when
    /// it opens or its previous answer ends: also the idle keep-alive timeout.
    pub header_timeout_s: u64,
    /// Connections open at once; more wait in the listener's backlog until one closes.
    pub max_connections: usize,
    /// How long a job runner holds a job without reporting before another may take it.
    pub job_lease_s: u64,
    /// Jobs run at once by this server (each ingest uses every core already); 0: none, the
    /// jobs are left to `touchline worker` processes.
    pub job_runners: usize,
    /// Pass uploads to the job runners through the store's `_uploads/` objects, so that a
    /// worker on another host can run the job. Always on for a store that is not a local
    /// directory; set it for workers on other hosts that share a local store's directory.
    pub share_uploads: bool,
    /// Times a job is started before it is failed (a server stopped during each).
    pub max_job_attempts: i64,
    /// Batches one stream assembles ahead of the client (bounds its memory).
    pub batches_in_flight: usize,
    /// Batch streams served at once; more wait for a slot.
    pub max_streams: usize,
    /// Samplers (fitted normalisers and plans) kept for specs asked again.
    pub sampler_cache: usize,
    /// On shutdown, how long running jobs may take to finish before they are parked.
    pub shutdown_grace_s: u64,
    /// Whether `/dashboard` and its pages need a reader token (sent as a bearer token, or by a
    /// browser as the password of HTTP Basic authentication, which it prompts for). Off by
    /// default: the dashboard shows aggregates, paths and scores, never images, like
    /// `/metrics`; a lab whose service is reachable beyond its own network turns it on.
    pub dashboard_needs_token: bool,
    /// How often a viewed dashboard checks for a new store version and computes its page
    /// ahead of the next viewer, in seconds (0: only when a viewer asks).
    pub dashboard_refresh_s: u64,
    /// Exports written at once by this server (each uses every core); 0: none, left to
    /// `touchline worker` processes.
    pub export_runners: usize,
    /// How long a written export is kept for download, in seconds; then its files are removed.
    pub export_keep_s: u64,
    /// Episodes one export may select (`POST /v1/exports` answers 422 past it).
    pub export_max_episodes: usize,
    /// Exports waiting or being written at once (429 past it).
    pub export_max_pending: usize,
    /// Bytes the kept exports' files may take, on the service's disk or in the store's
    /// bucket (429 for a new export while they take more).
    pub export_max_bytes: u64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            database: None,
            dir: None,
            max_upload_bytes: 64 << 30,
            max_json_bytes: 1 << 20,
            request_timeout_s: 60,
            header_timeout_s: 10,
            max_connections: 4096,
            job_lease_s: 30,
            job_runners: 1,
            share_uploads: false,
            max_job_attempts: 3,
            batches_in_flight: 2,
            max_streams: 64,
            sampler_cache: 8,
            shutdown_grace_s: 30,
            dashboard_needs_token: false,
            dashboard_refresh_s: 5,
            export_runners: 1,
            export_keep_s: 24 * 3600,
            export_max_episodes: 10_000,
            export_max_pending: 4,
            export_max_bytes: 100 << 30,
        }
    }
}

impl ServiceConfig {
    /// The service directory for a store at `store_path`.
    pub fn dir_for(&self, store_path: &std::path::Path) -> PathBuf {
        self.dir.clone().unwrap_or_else(|| {
            let mut name = store_path
                .file_name()
                .map(|n| n.to_os_string())
                .unwrap_or_else(|| "touchline-store".into());
            name.push(".service");
            store_path.with_file_name(name)
        })
    }

    /// The database URL for a store at `store_path`.
    pub fn database_for(&self, store_path: &std::path::Path) -> String {
        self.database
            .clone()
            .unwrap_or_else(|| format!("sqlite://{}", self.dir_for(store_path).join("touchline.db").display()))
    }
}

type SamplerKey = (u64, String);
/// A sampler fitted once however many requests ask for it at the same time.
type SamplerCell = Arc<OnceCell<Arc<PairSampler>>>;

/// The shared state of one server.
#[derive(Debug, Clone)]
pub struct Service(pub(crate) Arc<Inner>);

#[derive(Debug)]
pub(crate) struct Inner {
    pub(crate) store: Store,
    pub(crate) db: Db,
    pub(crate) config: ServiceConfig,
    pub(crate) ingest: IngestConfig,
    pub(crate) dir: PathBuf,
    pub(crate) metrics: Metrics,
    /// This process's name as a job owner.
    pub(crate) owner: String,
    /// Wakes the job runners when a job is queued here.
    pub(crate) jobs_queued: Notify,
    /// Wakes the export runners when an export is asked for here.
    pub(crate) exports_queued: Notify,
    samplers: Mutex<Vec<(SamplerKey, SamplerCell)>>,
    pub(crate) streams: Arc<tokio::sync::Semaphore>,
    /// Per upload, a lock so that two requests never append to one file at once, and the
    /// hash state of the bytes so far (recomputed from the file after a restart).
    pub(crate) upload_locks: Mutex<HashMap<String, Arc<Mutex<Option<Partial>>>>>,
    /// The dashboard of the latest version computed.
    #[cfg(feature = "dashboard")]
    pub(crate) dashboard: crate::dashboard_cache::DashboardCache,
}

impl Service {
    /// A service over `store`, with its files in `dir` and its state in the database at
    /// `database_url` (migrated on connect).
    pub async fn open(
        store: Store,
        dir: PathBuf,
        database_url: &str,
        config: ServiceConfig,
        ingest: IngestConfig,
    ) -> Result<Self> {
        std::fs::create_dir_all(&dir).map_err(ApiError::io(&dir))?;
        let db = Db::connect(database_url).await?;
        Self::new(store, db, dir, config, ingest)
    }

    /// A service over `store` with its state in `db`, its files in `dir`.
    pub fn new(store: Store, db: Db, dir: PathBuf, config: ServiceConfig, ingest: IngestConfig) -> Result<Self> {
        for sub in ["uploads", "jobs", "exports"] {
            let path = dir.join(sub);
            std::fs::create_dir_all(&path).map_err(ApiError::io(path))?;
        }
        Ok(Service(Arc::new(Inner {
            streams: Arc::new(tokio::sync::Semaphore::new(config.max_streams.max(1))),
            store,
            db,
            ingest,
            dir,
            metrics: Metrics::new(),
            owner: format!("{}-{}", std::process::id(), uuid::Uuid::new_v4()),
            jobs_queued: Notify::new(),
            exports_queued: Notify::new(),
            samplers: Mutex::new(Vec::new()),
            upload_locks: Mutex::new(HashMap::new()),
            #[cfg(feature = "dashboard")]
            dashboard: crate::dashboard_cache::DashboardCache::default(),
            config,
        })))
    }

    /// The store served.
    pub fn store(&self) -> &Store {
        &self.0.store
    }

    /// The database.
    pub fn db(&self) -> &Db {
        &self.0.db
    }

    /// Whether uploads reach the job runners through the store (see `share_uploads`).
    pub(crate) fn shares_uploads(&self) -> bool {
        self.0.config.share_uploads || !self.0.store.is_local()
    }

    /// The sampler of `spec` over `version`, fitted once and kept for the next stream that
    /// asks for the same spec (the normaliser fit reads every chunk).
    pub(crate) async fn sampler(&self, version: u64, spec: PairSpec) -> Result<Arc<PairSampler>> {
        let key = (
            version,
            serde_json::to_string(&spec).map_err(|e| ApiError::BadRequest(format!("pair spec: {e}")))?,
        );
        let cell = {
            let mut cache = self.0.samplers.lock().await;
            match cache.iter().position(|(k, _)| *k == key) {
                Some(i) => {
                    // Most recently used last.
                    let entry = cache.remove(i);
                    let cell = Arc::clone(&entry.1);
                    cache.push(entry);
                    cell
                }
                None => {
                    let cell = Arc::new(OnceCell::new());
                    cache.push((key, Arc::clone(&cell)));
                    let keep = self.0.config.sampler_cache.max(1);
                    if cache.len() > keep {
                        let excess = cache.len() - keep;
                        cache.drain(..excess);
                    }
                    cell
                }
            }
        };
        let store = self.0.store.clone();
        let sampler = cell
            .get_or_try_init(|| async move {
                let snapshot = store.snapshot(Some(version)).await?;
                Ok::<_, ApiError>(Arc::new(PairSampler::new(snapshot, spec).await?))
            })
            .await?;
        Ok(Arc::clone(sampler))
    }
}

/// The caller's token: `Authorization: Bearer <token>`, or, where `basic` allows it (the
/// dashboard's pages only: a browser resends Basic credentials with cross-site requests, so
/// the `/v1` routes never take them), HTTP Basic authentication with the token as the
/// password (any user name), which is what a browser sends when it prompts.
fn token(parts: &Parts, basic: bool) -> Result<String> {
    let header = parts
        .headers
        .get(axum::http::header::AUTHORIZATION)
        .ok_or_else(|| ApiError::Unauthorized("no bearer token: send `Authorization: Bearer <token>`".into()))?;
    let value = header
        .to_str()
        .map_err(|_| ApiError::Unauthorized("the Authorization header is not text".into()))?;
    let refused = || {
        ApiError::Unauthorized(
            "the Authorization header is not `Bearer <token>` (the dashboard also takes Basic with the token as the password)".into(),
        )
    };
    // Schemes are case-insensitive (RFC 7235).
    let (scheme, rest) = value.split_once(' ').ok_or_else(refused)?;
    if scheme.eq_ignore_ascii_case("bearer") {
        let token = rest.trim();
        return if token.is_empty() {
            Err(refused())
        } else {
            Ok(token.to_owned())
        };
    }
    if !(basic && scheme.eq_ignore_ascii_case("basic")) {
        return Err(refused());
    }
    let encoded = rest;
    use base64::Engine as _;
    let decoded = base64::engine::general_purpose::STANDARD
        .decode(encoded.trim())
        .ok()
        .and_then(|bytes| String::from_utf8(bytes).ok())
        .ok_or_else(refused)?;
    match decoded.split_once(':') {
        Some((_, password)) if !password.is_empty() => Ok(password.to_owned()),
        _ => Err(refused()),
    }
}

async fn caller_with(parts: &Parts, service: &Service, needed: Role) -> Result<Caller> {
    caller_from(parts, service, needed, false).await
}

async fn caller_from(parts: &Parts, service: &Service, needed: Role, basic: bool) -> Result<Caller> {
    let token = token(parts, basic)?;
    let caller = service
        .0
        .db
        .caller(&token)
        .await?
        .ok_or_else(|| ApiError::Unauthorized("unknown or revoked token".into()))?;
    if caller.role < needed {
        return Err(ApiError::Forbidden(format!(
            "token {:?} has role {}; this needs {needed}",
            caller.name, caller.role
        )));
    }
    Ok(caller)
}

macro_rules! role_extractor {
    ($name:ident, $role:expr, $doc:literal) => {
        #[doc = $doc]
        #[derive(Debug, Clone)]
        pub(crate) struct $name(pub(crate) Caller);

        impl FromRequestParts<Service> for $name {
            type Rejection = ApiError;
            async fn from_request_parts(parts: &mut Parts, service: &Service) -> Result<Self> {
                Ok($name(caller_with(parts, service, $role).await?))
            }
        }
    };
}

role_extractor!(Reader, Role::Reader, "A caller whose token may read.");
role_extractor!(Uploader, Role::Uploader, "A caller whose token may upload.");
role_extractor!(Admin, Role::Admin, "A caller whose token is an admin's.");

/// A viewer of the dashboard: anyone, or a reader where `dashboard_needs_token` is set.
#[cfg(feature = "dashboard")]
#[derive(Debug, Clone)]
pub(crate) struct Viewer;

#[cfg(feature = "dashboard")]
impl FromRequestParts<Service> for Viewer {
    type Rejection = axum::response::Response;
    async fn from_request_parts(parts: &mut Parts, service: &Service) -> std::result::Result<Self, Self::Rejection> {
        use axum::response::IntoResponse as _;
        if service.0.config.dashboard_needs_token
            && let Err(error) = caller_from(parts, service, Role::Reader, true).await
        {
            let mut response = error.into_response();
            if response.status() == axum::http::StatusCode::UNAUTHORIZED {
                // A second challenge on its own header line: a browser then prompts, and
                // the password it sends is the token.
                response.headers_mut().append(
                    axum::http::header::WWW_AUTHENTICATE,
                    axum::http::HeaderValue::from_static("Basic realm=\"touchline dashboard\""),
                );
            }
            return Err(response);
        }
        Ok(Viewer)
    }
}

/// The bytes of an unfinished upload hashed so far (kept per upload id while the service
/// runs, so that an appended piece continues the hash instead of rereading the file).
#[derive(Debug, Clone)]
pub(crate) struct Partial {
    pub(crate) hasher: sha2::Sha256,
    pub(crate) offset: u64,
}
