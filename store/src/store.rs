//! The store handle: versions, snapshots, transactions and commits.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow::array::RecordBatch;
use chrono::Utc;
use futures::TryStreamExt;
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions, RowSelection, RowSelector};
use parquet::arrow::async_reader::ParquetObjectReader;
use parquet::arrow::{ParquetRecordBatchStreamBuilder, ProjectionMask};
use parquet::file::metadata::PageIndexPolicy;

use crate::error::{Result, StoreError};
use crate::ids::{EpisodeId, FrameIndex, StreamName, TableName};
use crate::manifest::{
    DataFile, Manifest, Operation, OperationKind, SourceRecord, TableState, VERSIONS_DIR, manifest_path,
    parse_manifest_name,
};
use crate::records::{
    ARM_COLUMNS, ArmState, EpisodeRecord, FrameRecord, MediaRecord, arms_from_batch, episodes_from_batch,
    episodes_to_batch, frames_from_batch, joints_from_batch, media_from_batch,
};
use crate::schema::{FORMAT_VERSION, describe_schema, schema_fingerprint, schema_for, schemas_agree};
use crate::writer::TableWriter;

/// Where the latest version is noted (a hint, checked before it is used).
const LATEST_HINT: &str = "_versions/_latest";
/// Versions probed past the hint before listing instead.
const LATEST_PROBES: usize = 16;

/// The knobs of a [`Store`] handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoreOptions {
    /// Rows per record batch when reading a table.
    pub read_batch_size: usize,
    /// How many times a commit that lost a race re-applies itself on the newer version.
    pub commit_retries: usize,
    /// Parquet footers (with page indexes) kept in memory, oldest evicted first: a server over
    /// a large store must not grow without limit.
    pub footer_cache_entries: usize,
}

impl Default for StoreOptions {
    fn default() -> Self {
        StoreOptions {
            read_batch_size: 8192,
            commit_retries: 64,
            footer_cache_entries: 1024,
        }
    }
}

impl StoreOptions {
    /// Rows per batch when reading data files.
    pub fn with_read_batch_size(mut self, rows: usize) -> Self {
        self.read_batch_size = rows.max(1);
        self
    }

    /// How often a commit re-applies itself after losing a race.
    pub fn with_commit_retries(mut self, retries: usize) -> Self {
        self.commit_retries = retries.max(1);
        self
    }

    /// Parquet footers kept in memory (FIFO-evicted beyond).
    pub fn with_footer_cache_entries(mut self, entries: usize) -> Self {
        self.footer_cache_entries = entries;
        self
    }
}

/// Footers by data-file path, at most `capacity`, evicting in insertion order.
struct FooterCache {
    capacity: usize,
    entries: HashMap<String, ArrowReaderMetadata>,
    order: VecDeque<String>,
}

impl FooterCache {
    fn new(capacity: usize) -> Self {
        FooterCache {
            capacity,
            entries: HashMap::new(),
            order: VecDeque::new(),
        }
    }

    fn get(&self, path: &str) -> Option<ArrowReaderMetadata> {
        self.entries.get(path).cloned()
    }

    fn insert(&mut self, path: String, meta: ArrowReaderMetadata) {
        if self.capacity == 0 || self.entries.contains_key(&path) {
            return;
        }
        while self.entries.len() >= self.capacity {
            match self.order.pop_front() {
                Some(oldest) => {
                    self.entries.remove(&oldest);
                }
                None => break,
            }
        }
        self.order.push_back(path.clone());
        self.entries.insert(path, meta);
    }
}

/// A handle on one store. Cheap to clone; all clones share one cache of Parquet footers.
#[derive(Clone)]
pub struct Store {
    inner: Arc<Inner>,
}

struct Inner {
    objects: Arc<dyn ObjectStore>,
    location: String,
    local_root: Option<PathBuf>,
    options: StoreOptions,
    footers: Mutex<FooterCache>,
    /// Commits of this handle that lost the race for their version and re-applied.
    lost_races: std::sync::atomic::AtomicU64,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("location", &self.inner.location).finish()
    }
}

impl Store {
    /// A store in an existing local directory.
    pub fn local(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(StoreError::NotAStore {
                location: dir.display().to_string(),
            });
        }
        let root = dir.canonicalize().map_err(|source| StoreError::Io {
            path: dir.to_owned(),
            source,
        })?;
        let objects = LocalFileSystem::new_with_prefix(&root)
            .map_err(|e| StoreError::object_store(root.display().to_string(), e))?;
        Ok(Self::build(Arc::new(objects), root.display().to_string(), Some(root)))
    }

    /// A store on any `object_store` backend (S3-compatible buckets, memory for tests, ...).
    pub fn from_object_store(objects: Arc<dyn ObjectStore>, location: impl Into<String>) -> Self {
        Self::build(objects, location.into(), None)
    }

    fn build(objects: Arc<dyn ObjectStore>, location: String, local_root: Option<PathBuf>) -> Self {
        let options = StoreOptions::default();
        Store {
            inner: Arc::new(Inner {
                objects,
                location,
                local_root,
                options,
                footers: Mutex::new(FooterCache::new(options.footer_cache_entries)),
                lost_races: std::sync::atomic::AtomicU64::new(0),
            }),
        }
    }

    /// The same store with other options (a new handle: its footer cache starts empty).
    pub fn with_options(&self, options: StoreOptions) -> Self {
        Store {
            inner: Arc::new(Inner {
                objects: self.inner.objects.clone(),
                location: self.inner.location.clone(),
                local_root: self.inner.local_root.clone(),
                options,
                footers: Mutex::new(FooterCache::new(options.footer_cache_entries)),
                lost_races: std::sync::atomic::AtomicU64::new(0),
            }),
        }
    }

    /// The options of this handle.
    pub fn options(&self) -> &StoreOptions {
        &self.inner.options
    }

    /// Commits through this handle that lost the race for their version to another writer
    /// and were re-applied on the winner's (each costs a manifest read and another put).
    pub fn commit_retries(&self) -> u64 {
        self.inner.lost_races.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Footers held in the cache now (at most `footer_cache_entries`).
    pub fn cached_footers(&self) -> usize {
        self.inner.footers.lock().map_or(0, |cache| cache.entries.len())
    }

    /// A store in a local directory, creating the directory if needed (then [`Store::init`] it).
    pub fn create_local(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|source| StoreError::Io {
            path: dir.to_owned(),
            source,
        })?;
        Self::local(dir)
    }

    /// The store in a local directory, created (directory and version 0) where there is none
    /// yet. An existing store is opened as it is, never re-initialised.
    pub async fn open_or_init_local(dir: impl AsRef<Path>) -> Result<Self> {
        let location = crate::StoreLocation::Local(dir.as_ref().to_owned());
        Self::open_or_init(&location, &crate::S3Settings::default()).await
    }

    /// Where the store is (a path or URL).
    pub fn location(&self) -> &str {
        &self.inner.location
    }

    pub(crate) fn objects(&self) -> &Arc<dyn ObjectStore> {
        &self.inner.objects
    }

    /// Whether the store is a directory on this machine (not a bucket).
    pub fn is_local(&self) -> bool {
        self.inner.local_root.is_some()
    }

    pub(crate) fn local_root(&self) -> Option<&Path> {
        self.inner.local_root.as_deref()
    }

    /// Creates version 0, an empty store. Fails if any version exists.
    pub async fn init(&self) -> Result<u64> {
        if let Some(version) = self.versions().await?.last() {
            return Err(StoreError::AlreadyInitialized {
                location: self.location().to_owned(),
                version: *version,
            });
        }
        let manifest = Manifest {
            format_version: FORMAT_VERSION,
            version: 0,
            parent: None,
            committed_at: Utc::now(),
            operation: Operation {
                kind: OperationKind::Init,
                message: "init".into(),
            },
            tables: BTreeMap::new(),
            sources: Vec::new(),
            attachments: BTreeMap::new(),
        };
        match self.put_manifest(&manifest).await? {
            true => Ok(0),
            false => Err(StoreError::AlreadyInitialized {
                location: self.location().to_owned(),
                version: 0,
            }),
        }
    }

    /// Every committed version, ascending.
    pub async fn versions(&self) -> Result<Vec<u64>> {
        let prefix = ObjectPath::from(VERSIONS_DIR);
        let listed: Vec<_> = self
            .objects()
            .list(Some(&prefix))
            .try_collect()
            .await
            .map_err(|e| StoreError::object_store(VERSIONS_DIR, e))?;
        let mut versions: Vec<u64> = listed
            .iter()
            .filter_map(|meta| meta.location.filename().and_then(parse_manifest_name))
            .collect();
        versions.sort_unstable();
        Ok(versions)
    }

    /// The newest committed version, without listing `_versions/` when the `_latest` hint
    /// can be used: the hint is trusted only once the manifest it names exists, and the
    /// versions after it (commits whose hint update was lost) are found by probing forward.
    /// A missing, unreadable or far-behind hint falls back to listing.
    pub async fn latest_version(&self) -> Result<u64> {
        if let Some(hint) = self.latest_hint().await
            && self.manifest_exists(hint).await?
        {
            for version in hint..hint + LATEST_PROBES as u64 {
                if !self.manifest_exists(version + 1).await? {
                    return Ok(version);
                }
            }
        }
        self.versions()
            .await?
            .last()
            .copied()
            .ok_or_else(|| StoreError::NotAStore {
                location: self.location().to_owned(),
            })
    }

    /// The version `_versions/_latest` names, if it holds one.
    async fn latest_hint(&self) -> Option<u64> {
        let bytes = self
            .objects()
            .get(&ObjectPath::from(LATEST_HINT))
            .await
            .ok()?
            .bytes()
            .await
            .ok()?;
        std::str::from_utf8(&bytes).ok()?.trim().parse().ok()
    }

    async fn manifest_exists(&self, version: u64) -> Result<bool> {
        let path = manifest_path(version);
        match self.objects().head(&ObjectPath::from(path.as_str())).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(StoreError::object_store(path, e)),
        }
    }

    /// Points the hint at `version`. Best effort: the commit is the manifest; a lost (or, after
    /// a race, older) hint only costs a few probes or a listing later.
    async fn update_latest_hint(&self, version: u64) {
        let payload = PutPayload::from(version.to_string().into_bytes());
        if let Err(e) = self.objects().put(&ObjectPath::from(LATEST_HINT), payload).await {
            tracing::warn!(version, error = %e, "could not update {LATEST_HINT}");
        }
    }

    /// Reads and parses the manifest of `version`.
    pub async fn manifest(&self, version: u64) -> Result<Manifest> {
        let path = manifest_path(version);
        let bytes = match self.objects().get(&ObjectPath::from(path.as_str())).await {
            Ok(result) => result.bytes().await.map_err(|e| StoreError::object_store(&path, e))?,
            Err(object_store::Error::NotFound { .. }) => {
                let latest = self.latest_version().await?;
                return Err(StoreError::VersionNotFound { version, latest });
            }
            Err(e) => return Err(StoreError::object_store(&path, e)),
        };
        Manifest::parse(&path, &bytes, version)
    }

    /// A consistent read view of `version` (the latest when `None`).
    pub async fn snapshot(&self, version: Option<u64>) -> Result<Snapshot> {
        let version = match version {
            Some(v) => v,
            None => self.latest_version().await?,
        };
        Ok(Snapshot::new(self.clone(), Arc::new(self.manifest(version).await?)))
    }

    /// Starts a transaction on the latest version.
    pub async fn begin(&self) -> Result<Transaction> {
        let base = self.snapshot(None).await?;
        Ok(Transaction {
            store: self.clone(),
            base: base.manifest,
            added: BTreeMap::new(),
            removed: BTreeMap::new(),
            sources: Vec::new(),
            attachments: BTreeMap::new(),
        })
    }

    /// Atomically creates the manifest file; `false` when that version already exists.
    async fn put_manifest(&self, manifest: &Manifest) -> Result<bool> {
        let path = manifest_path(manifest.version);
        let options = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        let payload = PutPayload::from(manifest.to_json()?);
        match self
            .objects()
            .put_opts(&ObjectPath::from(path.as_str()), payload, options)
            .await
        {
            Ok(_) => {
                self.update_latest_hint(manifest.version).await;
                Ok(true)
            }
            Err(object_store::Error::AlreadyExists { .. }) => Ok(false),
            Err(e) => Err(StoreError::object_store(path, e)),
        }
    }

    /// Parquet footer and page index of a data file, read once per store handle.
    pub(crate) async fn footer(&self, table: &str, file: &DataFile) -> Result<ArrowReaderMetadata> {
        if let Some(meta) = self.inner.footers.lock().ok().and_then(|cache| cache.get(&file.path)) {
            return Ok(meta);
        }
        let mut reader = self.reader(file);
        let options = ArrowReaderOptions::new().with_page_index_policy(PageIndexPolicy::Required);
        let meta = match ArrowReaderMetadata::load_async(&mut reader, options).await {
            Ok(meta) => meta,
            Err(e) => return Err(self.classify_read_error(file, e).await),
        };
        let table_name = TableName::parse(table)?;
        let expected = schema_for(&table_name);
        // Files carry the checksum columns after the table's own (older ones fewer or none).
        let agree = schemas_agree(&expected, &crate::checksum::without_checksums(meta.schema()));
        if !agree {
            return Err(StoreError::SchemaMismatch {
                path: file.path.clone(),
                table: table.to_owned(),
                expected: describe_schema(&expected),
                found: describe_schema(meta.schema()),
            });
        }
        if let Ok(mut cache) = self.inner.footers.lock() {
            cache.insert(file.path.clone(), meta.clone());
        }
        Ok(meta)
    }

    fn reader(&self, file: &DataFile) -> ParquetObjectReader {
        ParquetObjectReader::new(self.objects().clone(), ObjectPath::from(file.path.as_str())).with_file_size(file.size)
    }

    /// Turns a Parquet read failure into "missing" or "corrupt", naming the file.
    async fn classify_read_error(&self, file: &DataFile, error: parquet::errors::ParquetError) -> StoreError {
        match self.objects().head(&ObjectPath::from(file.path.as_str())).await {
            Err(object_store::Error::NotFound { .. }) => StoreError::MissingDataFile {
                path: file.path.clone(),
                version: file.added_in,
            },
            Ok(meta) if meta.size != file.size => StoreError::IntegrityMismatch {
                path: file.path.clone(),
                what: "size",
                expected: file.size.to_string(),
                got: meta.size.to_string(),
            },
            _ => StoreError::CorruptDataFile {
                path: file.path.clone(),
                reason: error.to_string(),
            },
        }
    }

    /// Reads rows of one data file, all of them or a selection.
    pub(crate) async fn read_file(
        &self,
        table: &str,
        file: &DataFile,
        selection: Option<RowSelection>,
    ) -> Result<Vec<RecordBatch>> {
        self.read_file_columns(table, file, selection, None).await
    }

    /// Like `read_file`, decoding only the named top-level columns (in schema order). Every
    /// value returned is checked against the checksums stored with it (whole rows against
    /// their row checksum, the values of a projection against their value checksums), where
    /// the file has them.
    pub(crate) async fn read_file_columns(
        &self,
        table: &str,
        file: &DataFile,
        selection: Option<RowSelection>,
        columns: Option<&[&str]>,
    ) -> Result<Vec<RecordBatch>> {
        let meta = self.footer(table, file).await?;
        let file_schema = Arc::clone(meta.schema());
        let projection = match columns {
            Some(names) => {
                let mut roots = names
                    .iter()
                    .map(|name| {
                        file_schema
                            .index_of(name)
                            .ok()
                            // The checksum columns are the store's, not the table's.
                            .filter(|_| !crate::checksum::is_checksum_column(name))
                            .ok_or_else(|| StoreError::UnknownColumn {
                                table: table.to_string(),
                                column: (*name).to_string(),
                            })
                    })
                    .collect::<Result<Vec<_>>>()?;
                // The value checksums are read with any column, so that a projection checks
                // what it serves; files written before them have none and read unchecked.
                if !roots.is_empty()
                    && let Some(sums) = crate::checksum::value_checksums_at(&file_schema)
                {
                    roots.push(sums);
                }
                Some(ProjectionMask::roots(meta.parquet_schema(), roots))
            }
            None => None,
        };
        // Where each row read is in the file, to name one whose checksum fails.
        let selected: Option<Vec<RowSelector>> = selection.as_ref().map(|s| s.iter().copied().collect());
        let mut builder = ParquetRecordBatchStreamBuilder::new_with_metadata(self.reader(file), meta)
            .with_batch_size(self.inner.options.read_batch_size);
        if let Some(projection) = projection {
            builder = builder.with_projection(projection);
        }
        if let Some(selection) = selection {
            builder = builder.with_row_selection(selection);
        }
        let stream = match builder.build() {
            Ok(stream) => stream,
            Err(e) => return Err(self.classify_read_error(file, e).await),
        };
        let batches: Vec<RecordBatch> = match stream.try_collect().await {
            Ok(batches) => batches,
            Err(e) => return Err(self.classify_read_error(file, e).await),
        };
        let describe = |k: usize| describe_read_row(table, file, selected.as_deref(), k);
        let check = crate::checksum::ReadCheck {
            path: &file.path,
            table,
            file_schema: &file_schema,
            describe: &describe,
        };
        let mut first = 0;
        let mut out = Vec::with_capacity(batches.len());
        for batch in batches {
            let rows = batch.num_rows();
            out.push(crate::checksum::verify_and_strip(&check, batch, first)?);
            first += rows;
        }
        Ok(out)
    }
}

/// Row `k` of the rows a read of `file` returned (`selection` is the read's row selection,
/// `None` for all rows), in words: "episode E frame F (row R of the file)".
fn describe_read_row(table: &str, file: &DataFile, selection: Option<&[RowSelector]>, k: usize) -> String {
    let row = match selection {
        None => Some(k as u64),
        Some(selectors) => selected_row(selectors, k),
    };
    let Some(row) = row else {
        return format!("row {k} of the rows read");
    };
    let span = file
        .episodes
        .iter()
        .find(|s| s.first_row <= row && row < s.first_row.saturating_add(s.rows));
    match span {
        Some(span) if table == "episodes" => format!("the row of episode {} (row {row} of the file)", span.episode),
        // Rows of an episode are its frames from 0 in every other table (`TableWriter`).
        Some(span) => format!(
            "episode {} frame {} (row {row} of the file)",
            span.episode,
            row - span.first_row
        ),
        None => format!("row {row} of the file"),
    }
}

/// The file row of the `k`-th row (from 0) that `selectors` select.
fn selected_row(selectors: &[RowSelector], k: usize) -> Option<u64> {
    let (mut row, mut left) = (0u64, k);
    for selector in selectors {
        if !selector.skip {
            if left < selector.row_count {
                return Some(row + left as u64);
            }
            left -= selector.row_count;
        }
        row += selector.row_count as u64;
    }
    None
}

/// A decoding error of rows read from `file`, named with the file: values that do not
/// parse (a norm-inf quaternion) mean the file is not what was written.
fn in_file<T>(file: &DataFile, decoded: Result<T>) -> Result<T> {
    decoded.map_err(|e| match e {
        StoreError::InvalidValue { .. } | StoreError::BadColumn { .. } => StoreError::CorruptDataFile {
            path: file.path.clone(),
            reason: e.to_string(),
        },
        other => other,
    })
}

/// Selects the given (sorted, unique) rows of a file.
fn select_rows(rows: &[u64], total: u64) -> RowSelection {
    let mut selectors = Vec::with_capacity(rows.len() * 2 + 1);
    let mut cursor = 0u64;
    for &row in rows {
        if row > cursor {
            selectors.push(RowSelector::skip((row - cursor) as usize));
        }
        selectors.push(RowSelector::select(1));
        cursor = row + 1;
    }
    if total > cursor {
        selectors.push(RowSelector::skip((total - cursor) as usize));
    }
    RowSelection::from(selectors)
}

/// Selects one episode's contiguous rows of a file.
fn episode_rows(file: &DataFile, at: &Located) -> RowSelection {
    let mut selectors = Vec::with_capacity(3);
    if at.first_row > 0 {
        selectors.push(RowSelector::skip(at.first_row as usize));
    }
    selectors.push(RowSelector::select(at.rows as usize));
    let rest = file.rows.saturating_sub(at.first_row + at.rows);
    if rest > 0 {
        selectors.push(RowSelector::skip(rest as usize));
    }
    RowSelection::from(selectors)
}

/// Where an episode's rows are in one table.
#[derive(Debug, Clone)]
struct Located {
    file: usize,
    first_row: u64,
    rows: u64,
}

/// One frame with the media of every requested stream.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSample {
    /// The frame's row.
    pub frame: FrameRecord,
    /// Its media rows, per requested stream that has one.
    pub media: Vec<(StreamName, MediaRecord)>,
}

/// A read-only view of one version. Everything read through it belongs to that version,
/// whatever is committed meanwhile.
#[derive(Clone)]
pub struct Snapshot {
    store: Store,
    manifest: Arc<Manifest>,
    index: Arc<BTreeMap<TableName, HashMap<EpisodeId, Located>>>,
}

impl std::fmt::Debug for Snapshot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Snapshot")
            .field("version", &self.manifest.version)
            .finish()
    }
}

impl Snapshot {
    fn new(store: Store, manifest: Arc<Manifest>) -> Self {
        let index = manifest
            .tables
            .iter()
            .map(|(table, state)| {
                let spans = state
                    .files
                    .iter()
                    .enumerate()
                    .flat_map(|(file, data)| {
                        data.episodes.iter().map(move |span| {
                            (
                                span.episode.clone(),
                                Located {
                                    file,
                                    first_row: span.first_row,
                                    rows: span.rows,
                                },
                            )
                        })
                    })
                    .collect();
                (table.clone(), spans)
            })
            .collect();
        Snapshot {
            store,
            manifest,
            index: Arc::new(index),
        }
    }

    /// The version this snapshot reads.
    pub fn version(&self) -> u64 {
        self.manifest.version
    }

    /// Its manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The store it reads.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Names of the media streams that have a table in this version.
    pub fn media_streams(&self) -> Vec<StreamName> {
        self.manifest
            .tables
            .keys()
            .filter_map(|t| match t {
                TableName::Media(stream) => Some(stream.clone()),
                _ => None,
            })
            .collect()
    }

    fn table(&self, table: &TableName) -> Result<(&TableState, &HashMap<EpisodeId, Located>)> {
        match (self.manifest.tables.get(table), self.index.get(table)) {
            (Some(state), Some(index)) => Ok((state, index)),
            _ => Err(StoreError::UnknownTable {
                table: table.to_string(),
                version: self.version(),
            }),
        }
    }

    /// Every batch of a table, file by file.
    pub async fn scan_table(&self, table: &TableName) -> Result<Vec<RecordBatch>> {
        let Some(state) = self.manifest.tables.get(table) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for file in &state.files {
            out.extend(self.store.read_file(&table.to_string(), file, None).await?);
        }
        Ok(out)
    }

    /// All episodes of this version.
    pub async fn episodes(&self) -> Result<Vec<EpisodeRecord>> {
        let Some(state) = self.manifest.tables.get(&TableName::Episodes) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for file in &state.files {
            for batch in self.store.read_file("episodes", file, None).await? {
                out.extend(in_file(file, episodes_from_batch(&batch))?);
            }
        }
        Ok(out)
    }

    /// The episode row of `episode`.
    pub async fn episode(&self, episode: &EpisodeId) -> Result<EpisodeRecord> {
        let batches = self.scan_episode(&TableName::Episodes, episode).await?;
        batches
            .iter()
            .map(episodes_from_batch)
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .flatten()
            .next()
            .ok_or_else(|| self.not_found(episode))
    }

    fn not_found(&self, episode: &EpisodeId) -> StoreError {
        StoreError::EpisodeNotFound {
            episode: episode.to_string(),
            version: self.version(),
        }
    }

    fn locate(&self, table: &TableName, episode: &EpisodeId) -> Result<(&DataFile, Located)> {
        let (state, index) = self.table(table)?;
        let located = index.get(episode).ok_or_else(|| self.not_found(episode))?;
        let file = state.files.get(located.file).ok_or_else(|| self.not_found(episode))?;
        Ok((file, located.clone()))
    }

    /// Whether `table` exists in this snapshot and holds rows of `episode`.
    pub fn has_rows(&self, table: &TableName, episode: &EpisodeId) -> bool {
        self.locate(table, episode).is_ok()
    }

    /// The rows of one episode in one table, reading only the pages that hold them.
    pub async fn scan_episode(&self, table: &TableName, episode: &EpisodeId) -> Result<Vec<RecordBatch>> {
        let (file, at) = self.locate(table, episode)?;
        self.store
            .read_file(&table.to_string(), file, Some(episode_rows(file, &at)))
            .await
    }

    /// All frames of one episode as typed rows.
    pub async fn frames(&self, episode: &EpisodeId) -> Result<Vec<FrameRecord>> {
        let (file, _) = self.locate(&TableName::Frames, episode)?;
        let mut out = Vec::new();
        for batch in self.scan_episode(&TableName::Frames, episode).await? {
            out.extend(in_file(file, frames_from_batch(&batch))?);
        }
        Ok(out)
    }

    /// All media rows of one episode's stream.
    pub async fn media(&self, stream: &StreamName, episode: &EpisodeId) -> Result<Vec<MediaRecord>> {
        let mut out = Vec::new();
        for batch in self.scan_episode(&TableName::Media(stream.clone()), episode).await? {
            out.extend(media_from_batch(&batch)?);
        }
        Ok(out)
    }

    /// Takes arbitrary frames with the media of `streams`, reading only the pages that hold them.
    /// Results come back in request order; a frame without a row in a stream gets no entry
    /// for that stream.
    pub async fn take(&self, requests: &[(EpisodeId, FrameIndex)], streams: &[StreamName]) -> Result<Vec<FrameSample>> {
        // Every table's pages are fetched at once: each read waits on its own I/O.
        let frames_table = TableName::Frames;
        let media_tables: Vec<TableName> = streams.iter().map(|s| TableName::Media(s.clone())).collect();
        let (frames, media_rows) = futures::future::try_join(
            self.take_rows(&frames_table, requests, true, None),
            futures::future::try_join_all(
                media_tables
                    .iter()
                    .map(|table| self.take_rows(table, requests, false, None)),
            ),
        )
        .await?;
        // Frames are required: every request has its row (or take_rows failed).
        let frames: Vec<FrameRecord> = frames
            .into_iter()
            .zip(requests)
            .map(|(batch, (episode, frame))| {
                let batch = batch.ok_or_else(|| self.not_found(episode))?;
                frames_from_batch(&batch)?
                    .into_iter()
                    .next()
                    .ok_or_else(|| StoreError::FrameOutOfRange {
                        episode: episode.to_string(),
                        frame: frame.0,
                        frames: 0,
                    })
            })
            .collect::<Result<_>>()?;
        let mut media_per_stream: Vec<(StreamName, Vec<Option<RecordBatch>>)> =
            streams.iter().cloned().zip(media_rows).collect();
        let mut out = Vec::with_capacity(frames.len());
        for (k, frame) in frames.into_iter().enumerate() {
            let mut media = Vec::new();
            for (stream, rows) in &mut media_per_stream {
                if let Some(Some(batch)) = rows.get(k)
                    && let Some(record) = media_from_batch(batch)?.into_iter().next()
                {
                    media.push((stream.clone(), record));
                }
            }
            out.push(FrameSample { frame, media });
        }
        Ok(out)
    }

    /// Takes arbitrary rows of `table`, decoding only `columns`: one single-row batch per
    /// request, in request order, `None` where the episode has no row there (a stream it
    /// lacks). The frames table must hold every requested frame.
    pub async fn take_columns(
        &self,
        table: &TableName,
        requests: &[(EpisodeId, FrameIndex)],
        columns: &[&str],
    ) -> Result<Vec<Option<RecordBatch>>> {
        let required = *table == TableName::Frames;
        self.take_rows(table, requests, required, Some(columns)).await
    }

    /// The rows of one episode in one table, decoding only `columns`.
    pub async fn episode_columns(
        &self,
        table: &TableName,
        episode: &EpisodeId,
        columns: &[&str],
    ) -> Result<Vec<RecordBatch>> {
        let (file, at) = self.locate(table, episode)?;
        self.store
            .read_file_columns(&table.to_string(), file, Some(episode_rows(file, &at)), Some(columns))
            .await
    }

    /// Every frame's arm states of one episode, decoding only the pose columns (no force
    /// fields, joints or wrenches): what action chunks and trajectory metrics need.
    pub async fn arm_tracks(&self, episode: &EpisodeId) -> Result<Vec<Vec<ArmState>>> {
        let (file, _) = self.locate(&TableName::Frames, episode)?;
        let batches = self.episode_columns(&TableName::Frames, episode, &ARM_COLUMNS).await?;
        let mut out = Vec::with_capacity(batches.iter().map(RecordBatch::num_rows).sum());
        for batch in &batches {
            out.extend(in_file(file, arms_from_batch(batch))?);
        }
        Ok(out)
    }

    /// Every frame's joint positions of one episode (`None` where a frame has none),
    /// decoding only that column.
    pub async fn joint_tracks(&self, episode: &EpisodeId) -> Result<Vec<Option<Vec<f32>>>> {
        let batches = self
            .episode_columns(&TableName::Frames, episode, &["joint_positions"])
            .await?;
        let mut out = Vec::with_capacity(batches.iter().map(RecordBatch::num_rows).sum());
        for batch in &batches {
            out.extend(joints_from_batch(batch)?);
        }
        Ok(out)
    }

    /// One single-row batch per request, in request order. Missing rows are errors when
    /// `required` (a data file returning fewer rows than selected is corrupt), otherwise
    /// `None`.
    async fn take_rows(
        &self,
        table: &TableName,
        requests: &[(EpisodeId, FrameIndex)],
        required: bool,
        columns: Option<&[&str]>,
    ) -> Result<Vec<Option<RecordBatch>>> {
        let mut out: Vec<Option<RecordBatch>> = vec![None; requests.len()];
        let (state, _) = match self.table(table) {
            Ok(found) => found,
            Err(e) if required => return Err(e),
            Err(_) => return Ok(out),
        };
        // file -> (row in file, request positions)
        let mut per_file: BTreeMap<usize, BTreeMap<u64, Vec<usize>>> = BTreeMap::new();
        for (position, (episode, frame)) in requests.iter().enumerate() {
            let located = match self.locate(table, episode) {
                Ok((_, located)) => located,
                Err(e) if required => return Err(e),
                Err(_) => continue,
            };
            if u64::from(frame.0) >= located.rows {
                if required {
                    return Err(StoreError::FrameOutOfRange {
                        episode: episode.to_string(),
                        frame: frame.0,
                        frames: located.rows,
                    });
                }
                continue;
            }
            per_file
                .entry(located.file)
                .or_default()
                .entry(located.first_row + u64::from(frame.0))
                .or_default()
                .push(position);
        }
        for (file_index, rows) in per_file {
            let Some(file) = state.files.get(file_index) else {
                continue;
            };
            let wanted: Vec<u64> = rows.keys().copied().collect();
            let batches = self
                .store
                .read_file_columns(&table.to_string(), file, Some(select_rows(&wanted, file.rows)), columns)
                .await?;
            let mut taken = Vec::with_capacity(wanted.len());
            for batch in batches {
                for row in 0..batch.num_rows() {
                    taken.push(batch.slice(row, 1));
                }
            }
            if taken.len() != wanted.len() {
                return Err(StoreError::CorruptDataFile {
                    path: file.path.clone(),
                    reason: format!("{} of {} selected rows came back", taken.len(), wanted.len()),
                });
            }
            for (batch, positions) in taken.into_iter().zip(rows.values()) {
                for &position in positions {
                    if let Some(slot) = out.get_mut(position) {
                        *slot = Some(batch.clone());
                    }
                }
            }
        }
        Ok(out)
    }
}

/// The result of a commit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CommitOutcome {
    /// The new version.
    Committed {
        /// The version created.
        version: u64,
    },
    /// The source was already ingested (by this or a concurrent writer) at `version`;
    /// nothing was committed.
    AlreadyPresent {
        /// The version it landed in.
        version: u64,
        /// Its sha256.
        sha256: String,
    },
}

/// Changes staged on a base version. Data files are written as they are added; nothing is
/// visible until [`Transaction::commit`] creates the next manifest.
pub struct Transaction {
    store: Store,
    base: Arc<Manifest>,
    added: BTreeMap<TableName, Vec<DataFile>>,
    removed: BTreeMap<TableName, BTreeSet<String>>,
    sources: Vec<SourceRecord>,
    attachments: BTreeMap<String, serde_json::Value>,
}

impl std::fmt::Debug for Transaction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Transaction")
            .field("base", &self.base.version)
            .field("added", &self.added.values().map(Vec::len).sum::<usize>())
            .finish()
    }
}

impl Transaction {
    /// The version these changes are staged on.
    pub fn base_version(&self) -> u64 {
        self.base.version
    }

    /// Its manifest.
    pub fn base(&self) -> &Manifest {
        &self.base
    }

    /// A streaming writer for a new data file of `table`; hand it back to [`Self::finish_file`].
    pub fn table_writer(&self, table: TableName) -> Result<TableWriter> {
        TableWriter::new(table, self.store.local_root())
    }

    /// Uploads a finished writer's file and stages it.
    pub async fn finish_file(&mut self, writer: TableWriter) -> Result<()> {
        let table = writer.table().clone();
        let file = writer.finish(self.store.objects()).await?;
        if file.rows > 0 {
            self.added.entry(table).or_default().push(file);
        }
        Ok(())
    }

    /// Writes `batches` as one new data file of `table`.
    pub async fn write_table(&mut self, table: TableName, batches: &[RecordBatch]) -> Result<()> {
        let mut writer = self.table_writer(table)?;
        for batch in batches {
            writer.write(batch)?;
        }
        self.finish_file(writer).await
    }

    /// Writes episode rows.
    pub async fn write_episodes(&mut self, episodes: &[EpisodeRecord]) -> Result<()> {
        self.write_table(TableName::Episodes, &[episodes_to_batch(episodes)?])
            .await
    }

    /// Drops every file the base version has for `table` (to be replaced by files written in
    /// this transaction). If a concurrent commit removed one of them, the commit conflicts.
    pub fn replace_table(&mut self, table: &TableName) {
        let files = self
            .base
            .tables
            .get(table)
            .map(|t| t.files.iter().map(|f| f.path.clone()).collect())
            .unwrap_or_default();
        self.removed.insert(table.clone(), files);
    }

    /// Records the source these changes came from; a commit of a source already in the
    /// store does nothing and says so.
    pub fn record_source(&mut self, source: SourceRecord) {
        self.sources.push(source);
    }

    /// Attaches a named JSON document to the new version (replacing one of the same name).
    pub fn attach(&mut self, name: impl Into<String>, value: serde_json::Value) {
        self.attachments.insert(name.into(), value);
    }

    /// Commits: creates manifest `base + 1` if absent. On a lost race, an append re-applies
    /// itself on the winner's version; a rewrite whose replaced files are gone fails with
    /// [`StoreError::CommitConflict`]. Data files of a failed commit are left for `gc`.
    pub async fn commit(self, message: impl Into<String>) -> Result<CommitOutcome> {
        let message = message.into();
        let mut base = self.base.clone();
        let attempts = self.store.inner.options.commit_retries;
        for _ in 0..attempts {
            for source in &self.sources {
                if let Some(existing) = base.source(&source.sha256) {
                    return Ok(CommitOutcome::AlreadyPresent {
                        version: existing.added_in,
                        sha256: source.sha256.clone(),
                    });
                }
            }
            let next = self.apply(&base, &message)?;
            if self.store.put_manifest(&next).await? {
                tracing::info!(version = next.version, %message, "committed");
                return Ok(CommitOutcome::Committed { version: next.version });
            }
            let latest = self.store.latest_version().await?;
            self.store
                .inner
                .lost_races
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            tracing::debug!(lost_to = latest, "commit lost a race; re-applying");
            base = Arc::new(self.store.manifest(latest).await?);
        }
        Err(StoreError::CommitConflict {
            version: base.version + 1,
            reason: format!("gave up after {attempts} attempts against concurrent writers"),
        })
    }

    fn apply(&self, base: &Manifest, message: &str) -> Result<Manifest> {
        let version = base.version + 1;
        let mut tables = base.tables.clone();
        for (table, paths) in &self.removed {
            let Some(state) = tables.get_mut(table) else {
                if paths.is_empty() {
                    continue;
                }
                return Err(StoreError::CommitConflict {
                    version,
                    reason: format!("table {table} was removed by version {}", base.version),
                });
            };
            for path in paths {
                if !state.files.iter().any(|f| &f.path == path) {
                    return Err(StoreError::CommitConflict {
                        version,
                        reason: format!(
                            "{path} of table {table}, which this commit replaces, was already replaced by version {}",
                            base.version
                        ),
                    });
                }
            }
            state.files.retain(|f| !paths.contains(&f.path));
        }
        for (table, files) in &self.added {
            let state = tables.entry(table.clone()).or_insert_with(|| TableState {
                schema_fingerprint: schema_fingerprint(&schema_for(table)),
                files: Vec::new(),
            });
            // The files added are of this build's layout; earlier files beside them read on.
            state.schema_fingerprint = schema_fingerprint(&schema_for(table));
            let existing: BTreeSet<&EpisodeId> = state
                .files
                .iter()
                .flat_map(|f| f.episodes.iter().map(|s| &s.episode))
                .collect();
            for file in files {
                if let Some(span) = file.episodes.iter().find(|s| existing.contains(&s.episode)) {
                    return Err(StoreError::CommitConflict {
                        version,
                        reason: format!("episode {} already has rows in table {table}", span.episode),
                    });
                }
            }
            state.files.extend(files.iter().cloned().map(|mut f| {
                f.added_in = version;
                f
            }));
        }
        let kind = if self.removed.is_empty() {
            OperationKind::Append
        } else {
            OperationKind::Rewrite
        };
        let mut sources = base.sources.clone();
        sources.extend(self.sources.iter().cloned().map(|mut s| {
            s.added_in = version;
            s
        }));
        let mut attachments = base.attachments.clone();
        attachments.extend(self.attachments.clone());
        Ok(Manifest {
            format_version: FORMAT_VERSION,
            version,
            parent: Some(base.version),
            committed_at: Utc::now(),
            operation: Operation {
                kind,
                message: message.to_owned(),
            },
            tables,
            sources,
            attachments,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::AsArray;

    use crate::ids::TrackingState;
    use crate::manifest::EpisodeSpan;
    use crate::records::{FORCE_FIELD_LEN, ForceField, RgbImage, frames_to_batch, media_to_batch};

    #[test]
    fn row_selection_covers_the_whole_file() {
        let selection = select_rows(&[0, 5, 6, 9], 12);
        let selectors: Vec<RowSelector> = selection.into();
        let total: usize = selectors.iter().map(|s| s.row_count).sum();
        assert_eq!(total, 12);
        let selected: usize = selectors.iter().filter(|s| !s.skip).map(|s| s.row_count).sum();
        assert_eq!(selected, 4);
    }

    #[test]
    fn rows_read_are_named_by_their_episode_frame_and_place_in_the_file() {
        let selectors: Vec<RowSelector> = select_rows(&[5, 6, 9], 12).into();
        assert_eq!(selected_row(&selectors, 0), Some(5));
        assert_eq!(selected_row(&selectors, 2), Some(9));
        assert_eq!(selected_row(&selectors, 3), None);
        let span = |episode: &str, first_row, rows| EpisodeSpan {
            episode: EpisodeId::new(episode).unwrap(),
            first_row,
            rows,
        };
        let file = DataFile {
            path: "data/media.cam/x.parquet".into(),
            size: 0,
            sha256: String::new(),
            rows: 12,
            added_in: 1,
            episodes: vec![span("ep-a", 0, 8), span("ep-b", 8, 4)],
        };
        assert_eq!(
            describe_read_row("media.cam", &file, Some(selectors.as_slice()), 2),
            "episode ep-b frame 1 (row 9 of the file)"
        );
        assert_eq!(
            describe_read_row("episodes", &file, None, 3),
            "the row of episode ep-a (row 3 of the file)"
        );
        assert_eq!(
            describe_read_row("frames", &file, Some(selectors.as_slice()), 3),
            "row 3 of the rows read"
        );
    }

    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    /// Pseudo-random bytes (xorshift64): zstd finds nothing to compress in them and stores
    /// them as they are, so that a test finds a value's bytes in the file.
    fn noise(seed: u64, len: usize) -> Vec<u8> {
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 32) as u8
            })
            .collect()
    }

    /// Media rows of `episode` with noise for pixels (`side` x `side`) and for originals.
    fn media_rows(episode: &EpisodeId, frames: u32, side: u32) -> Vec<MediaRecord> {
        (0..frames)
            .map(|k| MediaRecord {
                episode: episode.clone(),
                index: FrameIndex(k),
                timestamp_s: f64::from(k) / 30.0,
                encoding: Some("png".into()),
                original: Some(noise(u64::from(k) + 100, 2000)),
                source_height: 480,
                source_width: 640,
                image: RgbImage::new(side, side, noise(u64::from(k) + 1, (side * side * 3) as usize)).unwrap(),
            })
            .collect()
    }

    /// Flips one bit inside `value`'s bytes in the file at `local` (where the file holds
    /// them as they are: pages of noise are stored uncompressed).
    fn flip_inside(local: &Path, value: &[u8]) {
        let mut bytes = std::fs::read(local).unwrap();
        let needle = &value[value.len() / 2..value.len() / 2 + 32];
        assert_eq!(
            bytes.windows(needle.len()).filter(|w| *w == needle).count(),
            1,
            "the value's bytes once in {}",
            local.display()
        );
        let at = bytes.windows(needle.len()).position(|w| w == needle).unwrap();
        bytes[at + 5] ^= 0x10;
        std::fs::write(local, bytes).unwrap();
    }

    fn pixels_of(batch: &Option<RecordBatch>) -> Vec<u8> {
        let batch = batch.as_ref().unwrap();
        batch
            .column_by_name("pixels")
            .unwrap()
            .as_binary::<i32>()
            .value(0)
            .to_vec()
    }

    #[test]
    fn a_changed_byte_of_a_media_value_fails_the_projections_that_read_it() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::create_local(dir.path()).unwrap();
            store.init().await.unwrap();
            let stream = StreamName::new("wrist_cam").unwrap();
            let table = TableName::Media(stream.clone());
            let episode = EpisodeId::new("ep-a").unwrap();
            let rows = media_rows(&episode, 4, 32);
            let mut txn = store.begin().await.unwrap();
            txn.write_table(table.clone(), &[media_to_batch(&rows).unwrap()])
                .await
                .unwrap();
            txn.commit("media").await.unwrap();
            let snapshot = store.snapshot(None).await.unwrap();
            let file = snapshot.manifest().tables[&table].files[0].clone();
            let at = |k: u32| vec![(episode.clone(), FrameIndex(k))];
            let columns = ["height", "width", "pixels"];

            // Unchanged, a projection holds the columns asked for (no checksums), as written.
            let taken = snapshot.take_columns(&table, &at(2), &columns).await.unwrap();
            let schema = taken[0].as_ref().unwrap().schema();
            let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
            assert_eq!(names, columns);
            assert_eq!(pixels_of(&taken[0]), rows[2].image.pixels());
            assert_eq!(snapshot.media(&stream, &episode).await.unwrap(), rows);
            let own = snapshot
                .take_columns(&table, &at(2), &[crate::checksum::VALUE_CHECKSUMS])
                .await;
            assert!(matches!(own, Err(StoreError::UnknownColumn { .. })), "{own:?}");

            flip_inside(&dir.path().join(&file.path), rows[2].image.pixels());
            let err = snapshot.take_columns(&table, &at(2), &columns).await.unwrap_err();
            match &err {
                StoreError::ValueChecksum {
                    path,
                    table: name,
                    column,
                    row,
                    expected,
                    got,
                } => {
                    assert_eq!(
                        (path, name.as_str(), column.as_str()),
                        (&file.path, "media.wrist_cam", "pixels")
                    );
                    assert_eq!(row, "episode ep-a frame 2 (row 2 of the file)");
                    assert_ne!(expected, got);
                }
                other => panic!("expected a value checksum error, got {other:?}"),
            }
            // The other frames and the changed row's other columns read as before; whole
            // rows fail on their row checksum.
            let other = snapshot.take_columns(&table, &at(1), &columns).await.unwrap();
            assert_eq!(pixels_of(&other[0]), rows[1].image.pixels());
            assert!(
                snapshot
                    .take_columns(&table, &at(2), &["height", "width"])
                    .await
                    .is_ok()
            );
            let whole = snapshot.media(&stream, &episode).await.unwrap_err();
            assert!(matches!(whole, StoreError::RowChecksum { .. }), "{whole}");

            // The encoded original, a nullable column, likewise.
            flip_inside(&dir.path().join(&file.path), rows[1].original.as_deref().unwrap());
            let err = snapshot.take_columns(&table, &at(1), &["original"]).await.unwrap_err();
            assert!(
                matches!(&err, StoreError::ValueChecksum { column, row, .. }
                    if column == "original" && row.starts_with("episode ep-a frame 1 ")),
                "{err}"
            );
            assert_eq!(
                pixels_of(&snapshot.take_columns(&table, &at(1), &columns).await.unwrap()[0]),
                rows[1].image.pixels()
            );
        });
    }

    /// Frames of one arm and one force field of noise (finite floats of random bits).
    fn noisy_frames(episode: &EpisodeId, frames: u32) -> Vec<FrameRecord> {
        (0..frames)
            .map(|k| {
                let bits = noise(u64::from(k) + 7, FORCE_FIELD_LEN * 4);
                let values: Vec<f32> = bits
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .map(|v| if v.is_finite() { v } else { 1.0 })
                    .collect();
                let arm = ArmState::from_parts([0.4, 0.0, 0.2], [0.0, 0.0, 0.0, 1.0], 0.08, TrackingState::Ok).unwrap();
                FrameRecord {
                    episode: episode.clone(),
                    index: FrameIndex(k),
                    timestamp_s: f64::from(k) / 30.0,
                    arms: vec![arm],
                    joint_positions: None,
                    force_fields: vec![ForceField::new(values).unwrap()],
                    wrench: vec![],
                }
            })
            .collect()
    }

    #[test]
    fn a_changed_byte_of_a_force_field_fails_the_projection_that_reads_it() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::create_local(dir.path()).unwrap();
            store.init().await.unwrap();
            let episode = EpisodeId::new("ep-f").unwrap();
            let frames = noisy_frames(&episode, 3);
            let mut txn = store.begin().await.unwrap();
            txn.write_table(TableName::Frames, &[frames_to_batch(&frames).unwrap()])
                .await
                .unwrap();
            txn.commit("frames").await.unwrap();
            let snapshot = store.snapshot(None).await.unwrap();
            let file = snapshot.manifest().tables[&TableName::Frames].files[0].clone();
            let request = [(episode.clone(), FrameIndex(1))];
            assert!(
                snapshot
                    .take_columns(&TableName::Frames, &request, &["force_fields"])
                    .await
                    .is_ok()
            );

            let field: Vec<u8> = frames[1].force_fields[0]
                .values()
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            flip_inside(&dir.path().join(&file.path), &field);
            let err = snapshot
                .take_columns(&TableName::Frames, &request, &["force_fields"])
                .await
                .unwrap_err();
            let named = "episode ep-f frame 1 (row 1 of the file)";
            assert!(
                matches!(&err, StoreError::ValueChecksum { table, column, row, .. }
                    if table == "frames" && column == "force_fields" && row == named),
                "{err}"
            );
            // The poses of the episode read as before; its whole frames do not.
            let tracks = snapshot.arm_tracks(&episode).await.unwrap();
            assert_eq!(tracks, frames.iter().map(|f| f.arms.clone()).collect::<Vec<_>>());
            let whole = snapshot.frames(&episode).await.unwrap_err();
            assert!(matches!(whole, StoreError::RowChecksum { .. }), "{whole}");
        });
    }

    #[test]
    fn files_of_the_previous_layout_read_as_before() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::create_local(dir.path()).unwrap();
            store.init().await.unwrap();
            let stream = StreamName::new("cam").unwrap();
            let table = TableName::Media(stream.clone());
            let episode = EpisodeId::new("ep-old").unwrap();
            let rows = media_rows(&episode, 3, 16);
            // A data file as format 3 wrote it: the table's columns and the row checksum.
            let batch = crate::checksum::append_row_checksum_only("old", &media_to_batch(&rows).unwrap()).unwrap();
            let path = format!("{}/{table}/old.parquet", crate::manifest::DATA_DIR);
            let local = dir.path().join(&path);
            std::fs::create_dir_all(local.parent().unwrap()).unwrap();
            let mut writer = parquet::arrow::ArrowWriter::try_new(
                std::fs::File::create(&local).unwrap(),
                batch.schema(),
                Some(crate::writer::writer_properties(&table)),
            )
            .unwrap();
            writer.write(&batch).unwrap();
            writer.close().unwrap();
            let bytes = std::fs::read(&local).unwrap();
            let file = DataFile {
                path,
                size: bytes.len() as u64,
                sha256: hex::encode(<sha2::Sha256 as sha2::Digest>::digest(&bytes)),
                rows: 3,
                added_in: 0,
                episodes: vec![EpisodeSpan {
                    episode: episode.clone(),
                    first_row: 0,
                    rows: 3,
                }],
            };
            let mut txn = store.begin().await.unwrap();
            txn.added.entry(table.clone()).or_default().push(file);
            txn.commit("a file of format 3").await.unwrap();

            let snapshot = store.snapshot(None).await.unwrap();
            let at = [(episode.clone(), FrameIndex(1))];
            let taken = snapshot.take_columns(&table, &at, &["pixels"]).await.unwrap();
            assert_eq!(pixels_of(&taken[0]), rows[1].image.pixels());
            assert_eq!(snapshot.media(&stream, &episode).await.unwrap(), rows);
            assert!(store.verify(None).await.unwrap().ok());
            // Its projections have nothing to check against (read unchecked, as that build
            // did); its whole rows are checked as before.
            flip_inside(&local, rows[1].image.pixels());
            let taken = snapshot.take_columns(&table, &at, &["pixels"]).await.unwrap();
            assert_ne!(pixels_of(&taken[0]), rows[1].image.pixels());
            let whole = snapshot.media(&stream, &episode).await.unwrap_err();
            assert!(matches!(whole, StoreError::RowChecksum { .. }), "{whole}");
        });
    }
}
