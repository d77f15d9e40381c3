//! Opening a store, one way for every case: a directory or a bucket, opened as it is, created,
//! or initialised where there is none; another `object_store` backend (memory, an instrumented
//! store in tests and benchmarks); other options.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use object_store::ObjectStore;
use object_store::local::LocalFileSystem;

use super::remote::open_bucket;
use super::{Store, StoreOptions};
use crate::error::{Result, StoreError};
use crate::location::{S3Settings, StoreLocation};

/// What opening does where there is no store yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Missing {
    /// Refuse: a directory must exist (a bucket always must: touchline never creates one).
    Refuse,
    /// Create the directory; the store is empty until [`Store::init`].
    CreateDirectory,
    /// Create the directory and version 0 where the location holds no version yet.
    Initialise,
}

/// How to open a [`Store`]: `Store::builder(location)`, the `with_*` and `*_if_missing`
/// settings, then [`StoreBuilder::open`].
///
/// ```
/// # fn main() -> Result<(), Box<dyn std::error::Error>> {
/// # let dir = tempfile::tempdir()?;
/// use touchline_store::{Store, StoreOptions};
/// let runtime = tokio::runtime::Runtime::new()?;
/// let store = runtime.block_on(
///     Store::builder(dir.path().join("store"))
///         .with_options(StoreOptions::default().with_read_batch_size(1024))
///         .init_if_missing()
///         .open(),
/// )?;
/// assert_eq!(runtime.block_on(store.latest_version())?, 0);
/// assert_eq!(store.options().read_batch_size, 1024);
/// # Ok(())
/// # }
/// ```
#[must_use = "a builder opens nothing until `open` is awaited"]
pub struct StoreBuilder {
    location: StoreLocation,
    s3: S3Settings,
    options: StoreOptions,
    backend: Option<Arc<dyn ObjectStore>>,
    missing: Missing,
}

impl std::fmt::Debug for StoreBuilder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreBuilder")
            .field("location", &self.location)
            .field("s3", &self.s3)
            .field("options", &self.options)
            .field("backend", &self.backend.as_ref().map(|b| b.to_string()))
            .field("missing", &self.missing)
            .finish()
    }
}

impl Store {
    /// Starts opening the store at `location` (a directory, or `s3://bucket/prefix` parsed
    /// with [`StoreLocation::parse`]).
    pub fn builder(location: impl Into<StoreLocation>) -> StoreBuilder {
        StoreBuilder {
            location: location.into(),
            s3: S3Settings::default(),
            options: StoreOptions::default(),
            backend: None,
            missing: Missing::Refuse,
        }
    }
}

impl StoreBuilder {
    /// How to reach S3 (endpoint, region, credentials) for an `s3://` location.
    pub fn with_s3(mut self, s3: S3Settings) -> Self {
        self.s3 = s3;
        self
    }

    /// Read batch size, commit retries, footer cache.
    pub fn with_options(mut self, options: StoreOptions) -> Self {
        self.options = options;
        self
    }

    /// Reads and writes through `objects` instead of what the location names; the location
    /// is then only the store's name in messages, and the store counts as remote (no local
    /// fast paths). For in-memory stores and instrumented backends.
    pub fn with_backend(mut self, objects: Arc<dyn ObjectStore>) -> Self {
        self.backend = Some(objects);
        self
    }

    /// Creates a local directory that does not exist yet (the store in it is empty until
    /// [`Store::init`]). A bucket must exist: touchline never creates buckets.
    pub fn create_if_missing(mut self) -> Self {
        self.missing = Missing::CreateDirectory;
        self
    }

    /// As [`StoreBuilder::create_if_missing`], and creates version 0 where the location holds
    /// no version yet. An existing store is opened as it is, never re-initialised.
    pub fn init_if_missing(mut self) -> Self {
        self.missing = Missing::Initialise;
        self
    }

    /// Opens the store. An S3 location is first checked for conditional puts (once per bucket
    /// and endpoint in a process), which the commit protocol is built on.
    pub async fn open(self) -> Result<Store> {
        let store = match (self.backend, &self.location) {
            (Some(objects), location) => Store::build(objects, location.display(), None, self.options),
            (None, StoreLocation::Local(dir)) => {
                if self.missing != Missing::Refuse {
                    std::fs::create_dir_all(dir).map_err(|source| StoreError::Io {
                        path: dir.clone(),
                        source,
                    })?;
                }
                let (objects, root) = local_directory(dir)?;
                Store::build(objects, root.display().to_string(), Some(root), self.options)
            }
            (None, location @ StoreLocation::S3 { bucket, prefix }) => {
                let objects = open_bucket(bucket, prefix, &location.display(), &self.s3).await?;
                Store::build(objects, location.display(), None, self.options)
            }
        };
        if self.missing == Missing::Initialise {
            match store.latest_version().await {
                Ok(_) => {}
                Err(StoreError::NotAStore { .. }) => {
                    store.init().await?;
                }
                Err(error) => return Err(error),
            }
        }
        Ok(store)
    }
}

/// The backend of an existing local directory, and the directory made absolute.
fn local_directory(dir: &Path) -> Result<(Arc<dyn ObjectStore>, PathBuf)> {
    if !dir.is_dir() {
        return Err(StoreError::NotAStore {
            location: dir.display().to_string(),
        });
    }
    let root = dir.canonicalize().map_err(|source| StoreError::Io {
        path: dir.to_owned(),
        source,
    })?;
    let objects =
        LocalFileSystem::new_with_prefix(&root).map_err(|e| StoreError::object_store(root.display().to_string(), e))?;
    Ok((Arc::new(objects), root))
}
