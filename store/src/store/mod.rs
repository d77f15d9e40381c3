//! The store handle: versions, the latest version's hint, footers and the checked reads of
//! data files; snapshots (`snapshot`) and transactions (`transaction`) read and write through it.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow::array::RecordBatch;
use chrono::Utc;
use futures::TryStreamExt;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions, RowSelection, RowSelector};
use parquet::arrow::async_reader::ParquetObjectReader;
use parquet::arrow::{ParquetRecordBatchStreamBuilder, ProjectionMask};
use parquet::file::metadata::PageIndexPolicy;

use crate::error::{Result, StoreError};
use crate::ids::TableName;
use crate::manifest::{DataFile, Manifest, Operation, OperationKind, VERSIONS_DIR, manifest_path, parse_manifest_name};
use crate::schema::{FORMAT_VERSION, describe_schema, schema_for, schemas_agree};

mod builder;
mod remote;
mod snapshot;
mod transaction;

pub use builder::StoreBuilder;
pub(crate) use snapshot::rows_without;
pub use snapshot::{FrameSample, Snapshot};
pub use transaction::{CommitOutcome, Transaction};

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
    /// Whether projections are checked against their value checksums (whole rows always are
    /// against their row checksum). On unless turned off for the benchmark that measures what
    /// the checks cost (`cargo bench --workspace --bench pair_checks`): nothing else may turn
    /// it off, and neither the CLI nor the service configuration can.
    pub check_projections: bool,
}

impl Default for StoreOptions {
    fn default() -> Self {
        StoreOptions {
            read_batch_size: 8192,
            commit_retries: 64,
            footer_cache_entries: 1024,
            check_projections: true,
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

    /// Projections read without their value checksums: only for measuring what the checks
    /// cost beside a checked handle on the same files (a changed byte is then served).
    #[doc(hidden)]
    pub fn without_projection_checks_for_benchmarks(mut self) -> Self {
        self.check_projections = false;
        self
    }
}

/// Rows of a media file read as single-row batches, checked one by one (a take's).
const TAKE_ROWS_ONE_BY_ONE: usize = 64;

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
    pub(crate) fn build(
        objects: Arc<dyn ObjectStore>,
        location: String,
        local_root: Option<PathBuf>,
        options: StoreOptions,
    ) -> Self {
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
            episode_edits: BTreeMap::new(),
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
            Some(v) => {
                self.check_retained(v).await?;
                v
            }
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
            edits: Vec::new(),
            purged: std::collections::BTreeSet::new(),
            merges: Vec::new(),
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
                    && self.inner.options.check_projections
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
        // A take of a few images checks each image just decoded, while it is in the core's
        // cache (a batch of many 150 KiB images is out of it by the time its checks run:
        // docs/BENCHMARKS.md, "Value checksums").
        let few = selection
            .as_ref()
            .is_some_and(|s| s.row_count() <= TAKE_ROWS_ONE_BY_ONE);
        let batch_rows = if few && table.starts_with("media.") {
            1
        } else {
            self.inner.options.read_batch_size
        };
        let mut builder =
            ParquetRecordBatchStreamBuilder::new_with_metadata(self.reader(file), meta).with_batch_size(batch_rows);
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
        // Decoding the pages and checking their values is CPU work: on the CPU runtime (at
        // once when the caller is already there, as the pair sampler is).
        let (table_name, data_file) = (table.to_owned(), file.clone());
        let decoded = crate::cpu::spawn_cpu_future("decoding a data file's pages", async move {
            let mut stream = stream;
            let describe = |k: usize| describe_read_row(&table_name, &data_file, selected.as_deref(), k);
            let check = crate::checksum::ReadCheck {
                path: &data_file.path,
                table: &table_name,
                file_schema: &file_schema,
                describe: &describe,
            };
            let mut first = 0;
            let mut out = Vec::new();
            while let Some(batch) = stream.try_next().await? {
                let rows = batch.num_rows();
                match crate::checksum::verify_and_strip(&check, batch, first) {
                    Ok(batch) => out.push(batch),
                    Err(mismatch) => return Ok(Err(mismatch)),
                }
                first += rows;
            }
            Ok::<_, parquet::errors::ParquetError>(Ok(out))
        })
        .await?;
        match decoded {
            Ok(checked) => checked,
            Err(e) => Err(self.classify_read_error(file, e).await),
        }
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

#[cfg(test)]
mod tests {
    use super::snapshot::select_rows;
    use super::*;
    use crate::ids::{EpisodeId, FrameIndex, StreamName};
    use crate::records::{ArmState, FrameRecord, MediaRecord};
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
            let store = Store::builder(dir.path()).init_if_missing().open().await.unwrap();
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
                    recorded_state: None,
                    recorded_action: None,
                }
            })
            .collect()
    }

    #[test]
    fn a_changed_byte_of_a_force_field_fails_the_projection_that_reads_it() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::builder(dir.path()).init_if_missing().open().await.unwrap();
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

    fn video_rows(episode: &EpisodeId, samples: u32) -> Vec<crate::records::VideoSampleRecord> {
        let entry: std::sync::Arc<[u8]> = std::sync::Arc::from(&b"\0\0\0\x10av01 sample entry"[..]);
        (0..samples)
            .map(|k| crate::records::VideoSampleRecord {
                episode: episode.clone(),
                sample_index: k,
                // The first sample is the keyframe before the episode's first frame.
                frame_index: k.checked_sub(1).map(FrameIndex),
                dts: i64::from(k) * 512 - 512,
                pts: i64::from(k) * 512 - 512,
                duration: 512,
                keyframe: k % 2 == 0,
                timescale: 15360,
                sample_entry: entry.clone(),
                data: vec![k as u8; 10 + k as usize],
            })
            .collect()
    }

    #[test]
    fn video_samples_are_kept_as_written_and_numbered_without_gaps() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::builder(dir.path()).init_if_missing().open().await.unwrap();
            let stream = StreamName::new("wrist_cam").unwrap();
            let table = TableName::Video(stream.clone());
            let (a, b) = (EpisodeId::new("ep-a").unwrap(), EpisodeId::new("ep-b").unwrap());
            let rows = video_rows(&a, 5);
            let mut txn = store.begin().await.unwrap();
            let batch = crate::records::video_to_batch(&[rows.clone(), video_rows(&b, 3)].concat()).unwrap();
            txn.write_table(table.clone(), &[batch]).await.unwrap();
            txn.commit("video").await.unwrap();
            let snapshot = store.snapshot(None).await.unwrap();
            assert_eq!(snapshot.video_streams(), vec![stream.clone()]);
            let back = snapshot.video_samples(&stream, &a).await.unwrap();
            assert_eq!(back, rows);
            assert!(
                std::sync::Arc::ptr_eq(&back[0].sample_entry, &back[4].sample_entry),
                "one entry shared"
            );
            assert_eq!(snapshot.video_samples(&stream, &b).await.unwrap().len(), 3);
            let none = snapshot
                .video_samples(&StreamName::new("other").unwrap(), &a)
                .await
                .unwrap();
            assert!(none.is_empty());
            let report = store.verify(None).await.unwrap();
            assert!(report.ok(), "{report:?}");

            // A sample missing from the run is refused before anything is written.
            let mut gap = video_rows(&b, 4);
            gap.remove(2);
            let mut txn = store.begin().await.unwrap();
            let err = txn
                .write_table(table, &[crate::records::video_to_batch(&gap).unwrap()])
                .await
                .unwrap_err();
            assert!(err.to_string().contains("sample_index"), "{err}");
        });
    }

    /// Writes `batch` (a data file's columns, checksums included) as one data file of `table`
    /// holding `rows` rows of `episode`, and commits it: a file as an earlier build wrote it.
    async fn commit_handwritten_file(
        store: &Store,
        root: &std::path::Path,
        table: &TableName,
        episode: &EpisodeId,
        batch: &RecordBatch,
    ) -> std::path::PathBuf {
        let path = format!(
            "{}/{table}/old-{}.parquet",
            crate::manifest::DATA_DIR,
            batch.num_columns()
        );
        let local = root.join(&path);
        std::fs::create_dir_all(local.parent().unwrap()).unwrap();
        let mut writer = parquet::arrow::ArrowWriter::try_new(
            std::fs::File::create(&local).unwrap(),
            batch.schema(),
            Some(crate::writer::writer_properties(table)),
        )
        .unwrap();
        writer.write(batch).unwrap();
        writer.close().unwrap();
        let bytes = std::fs::read(&local).unwrap();
        let rows = batch.num_rows() as u64;
        let file = DataFile {
            path,
            size: bytes.len() as u64,
            sha256: hex::encode(<sha2::Sha256 as sha2::Digest>::digest(&bytes)),
            rows,
            added_in: 0,
            episodes: vec![EpisodeSpan {
                episode: episode.clone(),
                first_row: 0,
                rows,
            }],
        };
        let mut txn = store.begin().await.unwrap();
        txn.added.entry(table.clone()).or_default().push(file);
        txn.commit("a file of an earlier layout").await.unwrap();
        local
    }

    #[test]
    fn files_of_layouts_4_to_6_check_their_projections_against_the_list() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::builder(dir.path()).init_if_missing().open().await.unwrap();
            let stream = StreamName::new("cam").unwrap();
            let table = TableName::Media(stream.clone());
            let episode = EpisodeId::new("ep-6").unwrap();
            let rows = media_rows(&episode, 3, 16);
            // `_value_crc32` as the list of uint32 that layouts 4 to 6 wrote.
            let batch = crate::checksum::append_list_checksums("old", &media_to_batch(&rows).unwrap()).unwrap();
            let local = commit_handwritten_file(&store, dir.path(), &table, &episode, &batch).await;

            let snapshot = store.snapshot(None).await.unwrap();
            let at = [(episode.clone(), FrameIndex(1))];
            let taken = snapshot.take_columns(&table, &at, &["pixels"]).await.unwrap();
            assert_eq!(pixels_of(&taken[0]), rows[1].image.pixels());
            assert_eq!(snapshot.media(&stream, &episode).await.unwrap(), rows);
            assert!(store.verify(None).await.unwrap().ok());
            flip_inside(&local, rows[1].image.pixels());
            let err = snapshot.take_columns(&table, &at, &["pixels"]).await.unwrap_err();
            assert!(
                matches!(&err, StoreError::ValueChecksum { column, .. } if column == "pixels"),
                "{err}"
            );
        });
    }

    #[test]
    fn files_of_the_previous_layout_read_as_before() {
        let dir = tempfile::tempdir().unwrap();
        runtime().block_on(async {
            let store = Store::builder(dir.path()).init_if_missing().open().await.unwrap();
            let stream = StreamName::new("cam").unwrap();
            let table = TableName::Media(stream.clone());
            let episode = EpisodeId::new("ep-old").unwrap();
            let rows = media_rows(&episode, 3, 16);
            // A data file as format 3 wrote it: the table's columns and the row checksum.
            let batch = crate::checksum::append_row_checksum_only("old", &media_to_batch(&rows).unwrap()).unwrap();
            let local = commit_handwritten_file(&store, dir.path(), &table, &episode, &batch).await;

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
