//! `verify`, `gc`, `log` and `info`: the store's maintenance and reporting.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use arrow::array::AsArray;
use chrono::{DateTime, Utc};
use futures::TryStreamExt;
use object_store::ObjectStoreExt;
use object_store::path::Path as ObjectPath;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::error::{Result, StoreError};
use crate::ids::{CollectionSystem, TableName};
use crate::manifest::{DATA_DIR, DataFile, OperationKind};
use crate::schema::{fingerprint_is_compatible, schema_fingerprint, schema_for};
use crate::store::Store;

/// Removes a leftover local file older than `cutoff` (counts it either way).
fn remove_if_old(
    root: &std::path::Path,
    path: &std::path::Path,
    meta: &std::fs::Metadata,
    cutoff: DateTime<Utc>,
    dry_run: bool,
    report: &mut GcReport,
) -> Result<()> {
    let modified: DateTime<Utc> = meta.modified().map(DateTime::from).unwrap_or_else(|_| Utc::now());
    if modified > cutoff {
        report.kept_recent += 1;
        return Ok(());
    }
    if !dry_run {
        std::fs::remove_file(path).map_err(|source| StoreError::Io {
            path: path.to_owned(),
            source,
        })?;
    }
    report.removed_bytes += meta.len();
    report
        .removed
        .push(path.strip_prefix(root).unwrap_or(path).display().to_string());
    Ok(())
}

/// What `verify` found.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyReport {
    /// The versions checked.
    pub versions: Vec<u64>,
    /// Data files read and hashed.
    pub files_checked: usize,
    /// Bytes read.
    pub bytes_checked: u64,
    /// One sentence per problem, naming the file.
    pub problems: Vec<String>,
}

impl VerifyReport {
    /// Whether no problem was found.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// What `gc` removed (or would remove, in a dry run).
#[derive(Debug, Clone, Serialize)]
pub struct GcReport {
    /// Whether files were only listed, not removed.
    pub dry_run: bool,
    /// Data files some version references (kept).
    pub referenced_files: usize,
    /// Object paths removed (or that would be).
    pub removed: Vec<String>,
    /// Their size in bytes.
    pub removed_bytes: u64,
    /// Unreferenced files younger than the grace period, kept because a commit may still be on its way.
    pub kept_recent: usize,
    /// Versions before this one are expired (none: every version is retained): their files
    /// that no retained version references are free.
    pub expired_before: Option<u64>,
}

/// One line of `log`.
#[derive(Debug, Clone, Serialize)]
pub struct LogEntry {
    /// The version.
    pub version: u64,
    /// When it was committed.
    pub committed_at: DateTime<Utc>,
    /// Init, append or rewrite.
    pub kind: OperationKind,
    /// The commit message.
    pub message: String,
    /// Per table: (files added, rows added).
    pub added: BTreeMap<String, (usize, u64)>,
    /// Data files the previous version had and this one does not.
    pub removed_files: usize,
    /// Episodes whose edits this version changed.
    pub edited_episodes: usize,
    /// Expired: older than the store's retention, its data may have been removed by gc
    /// (`snapshot` refuses it).
    pub expired: bool,
}

/// `store info`.
#[derive(Debug, Clone, Serialize)]
pub struct StoreInfo {
    /// Where the store is.
    pub location: String,
    /// The version described.
    pub version: u64,
    /// Versions in the store.
    pub versions: usize,
    /// Per table: files, rows, bytes.
    pub tables: BTreeMap<String, TableInfo>,
    /// Episodes in this version.
    pub episodes: u64,
    /// Frames in this version.
    pub frames: u64,
    /// Rows per media stream.
    pub media: BTreeMap<String, u64>,
    /// Episodes per collection system.
    pub systems: BTreeMap<String, u64>,
    /// Frames per collection system (the sum of its episodes' frame counts).
    pub system_frames: BTreeMap<String, u64>,
    /// Recordings ingested.
    pub sources: usize,
    /// Episodes deleted by edits (tombstones; their rows stay in the files and in
    /// `frames`/media counts until compaction).
    pub deleted_episodes: usize,
    /// Where the bytes go: per system and operator, the deleted episodes' share, the
    /// training copies against the recordings.
    pub sizes: SizeInfo,
}

/// The store's bytes by what they hold. An episode's share of a file is apportioned by its
/// rows (a file holds the rows of many episodes, compressed together), so the figures per
/// system and operator are estimates that add up to the tables' bytes.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SizeInfo {
    /// Bytes of every table's files in this version.
    pub total_bytes: u64,
    /// Bytes of the live episodes' rows, per collection system.
    pub per_system: BTreeMap<String, u64>,
    /// Bytes of the live episodes' rows, per operator (`(none)` where none is recorded).
    pub per_operator: BTreeMap<String, u64>,
    /// Bytes of deleted episodes' rows (what compaction would free).
    pub deleted_bytes: u64,
    /// Bytes of the training copies of images (the `media/*` tables: decoded, resized).
    pub training_copy_bytes: u64,
    /// Bytes of the recorded video streams kept as encoded (the `video/*` tables).
    pub recorded_video_bytes: u64,
    /// Bytes of the recordings as ingested, where their size was recorded (sources of
    /// earlier builds have none), and how many sources that covers.
    pub source_bytes: u64,
    /// Sources whose size is known.
    pub sources_sized: usize,
}

/// Size of one table in one version.
#[derive(Debug, Clone, Serialize)]
pub struct TableInfo {
    /// Data files.
    pub files: usize,
    /// Rows over all files.
    pub rows: u64,
    /// Bytes over all files.
    pub bytes: u64,
}

/// [`SizeInfo`] of `snapshot`, whose live episodes are `live`.
fn sizes(snapshot: &crate::store::Snapshot, live: &[crate::records::EpisodeRecord]) -> SizeInfo {
    let manifest = snapshot.manifest();
    // Each episode's bytes over every table, its share of each file by rows.
    let mut per_episode: std::collections::HashMap<&crate::ids::EpisodeId, f64> = std::collections::HashMap::new();
    let mut info = SizeInfo::default();
    for (name, state) in &manifest.tables {
        for file in &state.files {
            info.total_bytes += file.size;
            match name {
                TableName::Media(_) => info.training_copy_bytes += file.size,
                TableName::Video(_) => info.recorded_video_bytes += file.size,
                _ => {}
            }
            if file.rows == 0 {
                continue;
            }
            let per_row = file.size as f64 / file.rows as f64;
            for span in &file.episodes {
                *per_episode.entry(&span.episode).or_default() += per_row * span.rows as f64;
            }
        }
    }
    for episode in live {
        let bytes = per_episode.get(&episode.id).copied().unwrap_or(0.0).round() as u64;
        *info.per_system.entry(episode.system.as_str().to_owned()).or_default() += bytes;
        let operator = episode.operator.clone().unwrap_or_else(|| "(none)".to_owned());
        *info.per_operator.entry(operator).or_default() += bytes;
    }
    info.deleted_bytes = snapshot
        .deleted_episodes()
        .map(|(id, _)| per_episode.get(id).copied().unwrap_or(0.0).round() as u64)
        .sum();
    for source in &manifest.sources {
        if let Some(bytes) = source.bytes {
            info.source_bytes += bytes;
            info.sources_sized += 1;
        }
    }
    info
}

impl Store {
    /// Checks every data file referenced by `version` (or by every version when `None`):
    /// present, of the recorded size and sha256, a readable Parquet file of the table's
    /// schema and row count.
    pub async fn verify(&self, version: Option<u64>) -> Result<VerifyReport> {
        let expired_before = self.expiry().await?.map_or(0, |e| e.before);
        let versions = match version {
            Some(v) => {
                self.check_retained(v).await?;
                vec![v]
            }
            // The versions gc let go are not checked: their files may be gone by design.
            None => self
                .versions()
                .await?
                .into_iter()
                .filter(|v| *v >= expired_before)
                .collect(),
        };
        if versions.is_empty() {
            return Err(StoreError::NotAStore {
                location: self.location().to_owned(),
            });
        }
        let mut report = VerifyReport {
            versions: versions.clone(),
            files_checked: 0,
            bytes_checked: 0,
            problems: Vec::new(),
        };
        if version.is_none() {
            // The chain has no holes: every retained version has its manifest.
            let newest = versions.last().copied().unwrap_or(0);
            let present: BTreeSet<u64> = versions.iter().copied().collect();
            for missing in (expired_before..=newest).filter(|v| !present.contains(v)) {
                report.problems.push(format!(
                    "version {missing}: its manifest {} is missing (versions 0 to {newest} must all be present)",
                    crate::manifest::manifest_path(missing)
                ));
            }
        }
        let mut checked: BTreeSet<String> = BTreeSet::new();
        for v in versions {
            let manifest = match self.manifest(v).await {
                Ok(m) => m,
                Err(e) => {
                    report.problems.push(e.to_string());
                    continue;
                }
            };
            for (table, state) in &manifest.tables {
                let schema = schema_for(table);
                if !fingerprint_is_compatible(&schema, &state.schema_fingerprint) {
                    let expected = schema_fingerprint(&schema);
                    report.problems.push(format!(
                        "version {v}: table {table} has schema fingerprint {}, this build expects {expected} or an earlier layout of it",
                        state.schema_fingerprint
                    ));
                }
                for file in &state.files {
                    if !checked.insert(file.path.clone()) {
                        continue;
                    }
                    report.files_checked += 1;
                    report.bytes_checked += file.size;
                    if let Err(e) = self.verify_file(&table.to_string(), file).await {
                        report.problems.push(format!("version {v}: {e}"));
                    } else if let Err(e) = self.verify_spans(&table.to_string(), file).await {
                        report.problems.push(format!("version {v}: {e}"));
                    }
                }
            }
            // Every edit names an episode the version holds.
            let stored: BTreeSet<&crate::ids::EpisodeId> = manifest
                .tables
                .get(&TableName::Episodes)
                .map(|t| {
                    t.files
                        .iter()
                        .flat_map(|f| f.episodes.iter().map(|s| &s.episode))
                        .collect()
                })
                .unwrap_or_default();
            for (episode, curation) in &manifest.episode_edits {
                // A purged episode's rows are gone by design (store compact); it stays deleted.
                if curation.purged_in.is_some() {
                    if !curation.deleted {
                        report.problems.push(format!(
                            "version {v}: episode {episode} is purged (its rows compacted away) but not deleted"
                        ));
                    }
                } else if !stored.contains(episode) {
                    report.problems.push(format!(
                        "version {v}: episode_edits names episode {episode}, which the version does not hold"
                    ));
                }
            }
        }
        Ok(report)
    }

    async fn verify_file(&self, table: &str, file: &DataFile) -> Result<()> {
        let location = ObjectPath::from(file.path.as_str());
        let bytes = match self.objects().get(&location).await {
            Ok(result) => result
                .bytes()
                .await
                .map_err(|e| StoreError::object_store(&file.path, e))?,
            Err(object_store::Error::NotFound { .. }) => {
                return Err(StoreError::MissingDataFile {
                    path: file.path.clone(),
                    version: file.added_in,
                });
            }
            Err(e) => return Err(StoreError::object_store(&file.path, e)),
        };
        if bytes.len() as u64 != file.size {
            return Err(StoreError::IntegrityMismatch {
                path: file.path.clone(),
                what: "size",
                expected: file.size.to_string(),
                got: bytes.len().to_string(),
            });
        }
        let sha = hex::encode(Sha256::digest(&bytes));
        if sha != file.sha256 {
            return Err(StoreError::IntegrityMismatch {
                path: file.path.clone(),
                what: "sha256",
                expected: file.sha256.clone(),
                got: sha,
            });
        }
        let footer = self.footer(table, file).await?;
        let rows = footer.metadata().file_metadata().num_rows();
        if rows < 0 || rows as u64 != file.rows {
            return Err(StoreError::IntegrityMismatch {
                path: file.path.clone(),
                what: "row count",
                expected: file.rows.to_string(),
                got: rows.to_string(),
            });
        }
        Ok(())
    }

    /// The manifest's episode spans of `file` tile its rows in order and name the episode
    /// each row holds.
    async fn verify_spans(&self, table: &str, file: &DataFile) -> Result<()> {
        let mismatch = |expected: String, got: String| StoreError::IntegrityMismatch {
            path: file.path.clone(),
            what: "episode spans",
            expected,
            got,
        };
        let mut next = 0u64;
        for span in &file.episodes {
            if span.first_row != next {
                return Err(mismatch(
                    format!("episode {} to start at row {next}", span.episode),
                    format!("row {}", span.first_row),
                ));
            }
            next = span.first_row.saturating_add(span.rows);
        }
        if next != file.rows {
            return Err(mismatch(
                format!("spans covering the file's {} rows", file.rows),
                format!("{next} rows"),
            ));
        }
        let batches = self.read_file_columns(table, file, None, Some(&["episode_id"])).await?;
        let mut runs: Vec<(String, u64)> = Vec::new();
        for batch in &batches {
            let ids = batch.column(0).as_string_opt::<i32>().ok_or_else(|| {
                mismatch(
                    "a utf8 episode_id column".into(),
                    batch.column(0).data_type().to_string(),
                )
            })?;
            for id in ids.iter().flatten() {
                match runs.last_mut() {
                    Some((last, rows)) if last == id => *rows += 1,
                    _ => runs.push((id.to_owned(), 1)),
                }
            }
        }
        let spans: Vec<(String, u64)> = file.episodes.iter().map(|s| (s.episode.to_string(), s.rows)).collect();
        if let Some((k, (span, run))) = spans.iter().zip(&runs).enumerate().find(|(_, (a, b))| a != b) {
            return Err(mismatch(
                format!(
                    "span {k}: episode {} with {} rows, as the file's episode_id column holds",
                    run.0, run.1
                ),
                format!("episode {} with {} rows", span.0, span.1),
            ));
        }
        if spans.len() != runs.len() {
            return Err(mismatch(
                format!("{} spans, one per episode in the file", runs.len()),
                format!("{}", spans.len()),
            ));
        }
        Ok(())
    }

    /// Removes data files that no version references and that are older than `grace`
    /// (so that a commit in flight keeps its files). Never removes a referenced file.
    pub async fn gc(&self, grace: Duration, dry_run: bool) -> Result<GcReport> {
        self.gc_retaining(grace, None, dry_run).await
    }

    /// [`Store::gc`], letting go of the versions replaced longer than `retention` ago (none:
    /// keep every version): they are marked expired first, then the files only they
    /// reference are removed like any unreferenced file.
    pub async fn gc_retaining(&self, grace: Duration, retention: Option<Duration>, dry_run: bool) -> Result<GcReport> {
        let mut manifests = Vec::new();
        for v in self.versions().await? {
            // A manifest that does not parse stops gc: its files cannot be known to be free.
            manifests.push(self.manifest(v).await?);
        }
        let previous = self.expiry().await?;
        let mut before = previous.map_or(0, |e| e.before);
        if let Some(retention) = retention {
            let times: Vec<(u64, DateTime<Utc>)> = manifests.iter().map(|m| (m.version, m.committed_at)).collect();
            let first = crate::retention::first_retained(&times, retention, Utc::now());
            if first > before {
                before = first;
                if !dry_run {
                    // Noted before any file goes: a gc killed after this refuses reads that
                    // could otherwise find files missing.
                    self.set_expiry(&crate::retention::Expiry {
                        before,
                        at: Utc::now(),
                        retention_s: retention.as_secs(),
                    })
                    .await?;
                }
            }
        }
        let mut referenced = BTreeSet::new();
        for manifest in manifests.iter().filter(|m| m.version >= before) {
            referenced.extend(manifest.all_files().map(|(_, f)| f.path.clone()));
        }
        let cutoff = Utc::now() - chrono::Duration::from_std(grace).unwrap_or(chrono::Duration::MAX);
        let prefix = ObjectPath::from(DATA_DIR);
        let listed: Vec<_> = self
            .objects()
            .list(Some(&prefix))
            .try_collect()
            .await
            .map_err(|e| StoreError::object_store(DATA_DIR, e))?;
        let mut report = GcReport {
            dry_run,
            referenced_files: referenced.len(),
            removed: Vec::new(),
            removed_bytes: 0,
            kept_recent: 0,
            expired_before: (before > 0).then_some(before),
        };
        for meta in listed {
            let path = meta.location.to_string();
            if referenced.contains(&path) {
                continue;
            }
            if meta.last_modified > cutoff {
                report.kept_recent += 1;
                continue;
            }
            if !dry_run {
                self.objects()
                    .delete(&meta.location)
                    .await
                    .map_err(|e| StoreError::object_store(&path, e))?;
            }
            report.removed_bytes += meta.size;
            report.removed.push(path);
        }
        self.gc_local_staging(cutoff, dry_run, &mut report)?;
        Ok(report)
    }

    /// Uploads killed half-way leave `name#N` staging files that object_store's listing
    /// hides, and writers killed before their upload leave spool files in `_staging/`.
    fn gc_local_staging(&self, cutoff: DateTime<Utc>, dry_run: bool, report: &mut GcReport) -> Result<()> {
        let Some(root) = self.local_root() else {
            return Ok(());
        };
        let mut pending = vec![root.join(DATA_DIR), root.join(crate::manifest::VERSIONS_DIR)];
        // Every file of `_staging/` is a spool; elsewhere only `name#N` files are staging.
        let spools = root.join(crate::manifest::STAGING_DIR);
        if let Ok(entries) = std::fs::read_dir(&spools) {
            for entry in entries.flatten() {
                if let Some(meta) = entry.metadata().ok().filter(std::fs::Metadata::is_file) {
                    remove_if_old(root, &entry.path(), &meta, cutoff, dry_run, report)?;
                }
            }
        }
        while let Some(dir) = pending.pop() {
            let Ok(entries) = std::fs::read_dir(&dir) else {
                continue;
            };
            for entry in entries.flatten() {
                let path = entry.path();
                let Ok(meta) = entry.metadata() else { continue };
                if meta.is_dir() {
                    pending.push(path);
                    continue;
                }
                let name = entry.file_name().to_string_lossy().into_owned();
                let staging = name
                    .rsplit_once('#')
                    .is_some_and(|(_, n)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
                if staging {
                    remove_if_old(root, &path, &meta, cutoff, dry_run, report)?;
                }
            }
        }
        Ok(())
    }

    /// Every version with what its commit added and removed.
    pub async fn log(&self) -> Result<Vec<LogEntry>> {
        let expired_before = self.expiry().await?.map_or(0, |e| e.before);
        let mut out = Vec::new();
        let mut previous: BTreeSet<String> = BTreeSet::new();
        for v in self.versions().await? {
            let manifest = self.manifest(v).await?;
            let current: BTreeSet<String> = manifest.all_files().map(|(_, f)| f.path.clone()).collect();
            let mut added: BTreeMap<String, (usize, u64)> = BTreeMap::new();
            for (table, file) in manifest.all_files() {
                if !previous.contains(&file.path) {
                    let entry = added.entry(table.to_string()).or_default();
                    entry.0 += 1;
                    entry.1 += file.rows;
                }
            }
            out.push(LogEntry {
                version: v,
                committed_at: manifest.committed_at,
                kind: manifest.operation.kind.clone(),
                message: manifest.operation.message.clone(),
                added,
                removed_files: previous.difference(&current).count(),
                edited_episodes: manifest
                    .episode_edits
                    .values()
                    .filter(|c| c.history.last().is_some_and(|e| e.version == v))
                    .count(),
                expired: v < expired_before,
            });
            previous = current;
        }
        Ok(out)
    }

    /// Counts of `version` (the latest when `None`).
    pub async fn info(&self, version: Option<u64>) -> Result<StoreInfo> {
        let versions = self.versions().await?;
        let snapshot = self.snapshot(version).await?;
        let manifest = snapshot.manifest();
        let tables = manifest
            .tables
            .iter()
            .map(|(name, state)| {
                (
                    name.to_string(),
                    TableInfo {
                        files: state.files.len(),
                        rows: state.files.iter().map(|f| f.rows).sum(),
                        bytes: state.files.iter().map(|f| f.size).sum(),
                    },
                )
            })
            .collect();
        let media = snapshot
            .media_streams()
            .into_iter()
            .map(|s| {
                let rows = manifest.table_rows(&TableName::Media(s.clone()));
                (s.to_string(), rows)
            })
            .collect();
        // The demo's three systems are always listed (0 where absent); any other where present.
        let mut systems: BTreeMap<String, u64> = [
            CollectionSystem::TacUmi,
            CollectionSystem::SlamUmi,
            CollectionSystem::VrTeleop,
        ]
        .iter()
        .map(|s| (s.as_str().to_owned(), 0))
        .collect();
        let mut system_frames = systems.clone();
        let deleted = snapshot.deleted_episodes().count();
        let live = snapshot.episodes().await?;
        for episode in &live {
            *systems.entry(episode.system.as_str().to_owned()).or_default() += 1;
            *system_frames.entry(episode.system.as_str().to_owned()).or_default() += u64::from(episode.frame_count);
        }
        let sizes = sizes(&snapshot, &live);
        Ok(StoreInfo {
            location: self.location().to_owned(),
            version: manifest.version,
            versions: versions.len(),
            tables,
            episodes: manifest.table_rows(&TableName::Episodes).saturating_sub(deleted as u64),
            frames: manifest.table_rows(&TableName::Frames),
            media,
            systems,
            system_frames,
            sources: manifest.sources.len(),
            deleted_episodes: deleted,
            sizes,
        })
    }

    /// The data files of `version` (the latest when `None`), of one table or all: exactly
    /// what a snapshot reads, as URLs other engines open (an absolute path or `s3://...`).
    /// Reading a table's directory instead would take every version's files at once.
    pub async fn files(&self, version: Option<u64>, table: Option<&TableName>) -> Result<Vec<SnapshotFile>> {
        let snapshot = self.snapshot(version).await?;
        let manifest = snapshot.manifest();
        if let Some(table) = table
            && !manifest.tables.contains_key(table)
        {
            return Err(StoreError::invalid(
                "table",
                format!(
                    "a table of version {}: {}",
                    manifest.version,
                    manifest
                        .tables
                        .keys()
                        .map(ToString::to_string)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
                table.to_string(),
            ));
        }
        Ok(manifest
            .tables
            .iter()
            .filter(|(name, _)| table.is_none_or(|t| t == *name))
            .flat_map(|(name, state)| {
                state.files.iter().map(move |file| SnapshotFile {
                    table: name.to_string(),
                    url: self.url_of(&file.path),
                    path: file.path.clone(),
                    rows: file.rows,
                    bytes: file.size,
                    sha256: file.sha256.clone(),
                })
            })
            .collect())
    }

    /// The URL of one of the store's objects.
    pub fn url_of(&self, path: &str) -> String {
        match self.local_root() {
            Some(root) => root.join(path).display().to_string(),
            None => format!("{}/{path}", self.location().trim_end_matches('/')),
        }
    }
}

/// One data file of a snapshot.
#[derive(Debug, Clone, Serialize)]
pub struct SnapshotFile {
    /// Its table (`episodes`, `frames`, `media.<stream>`, ...).
    pub table: String,
    /// Where other engines open it (absolute path or `s3://bucket/prefix/data/...`).
    pub url: String,
    /// Its path inside the store.
    pub path: String,
    /// Rows.
    pub rows: u64,
    /// Size in bytes.
    pub bytes: u64,
    /// sha256 of its bytes.
    pub sha256: String,
}

/// The SQL dialects [`sql_views`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SqlDialect {
    /// `CREATE VIEW t AS SELECT * FROM read_parquet([...])`.
    DuckDb,
    /// Spark SQL: a temporary view selecting from each file (parquet.`url`), joined by `UNION ALL`.
    Spark,
}

/// One view per table over exactly `files` (a snapshot's), named as the table with `.`
/// as `_` (`media.wrist_cam` -> `media_wrist_cam`), without the rows of the `deleted`
/// episodes (the snapshot's tombstones; the other edits, relabelled tasks say, are the
/// snapshot's to apply: the views show the columns as ingested).
pub fn sql_views(files: &[SnapshotFile], deleted: &[String], dialect: SqlDialect) -> String {
    let mut tables: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for file in files {
        tables.entry(file.table.as_str()).or_default().push(file.url.as_str());
    }
    let quote = |url: &str| format!("'{}'", url.replace('\'', "''"));
    let mut out = String::new();
    for (table, urls) in tables {
        let view = table.replace('.', "_");
        let body = match dialect {
            SqlDialect::DuckDb => format!(
                "SELECT * FROM read_parquet([{}])",
                urls.iter().map(|u| quote(u)).collect::<Vec<_>>().join(", ")
            ),
            SqlDialect::Spark => urls
                .iter()
                .map(|u| format!("SELECT * FROM parquet.`{}`", u.replace('`', "``")))
                .collect::<Vec<_>>()
                .join(" UNION ALL "),
        };
        let body = if deleted.is_empty() {
            body
        } else {
            format!(
                "SELECT * FROM ({body}) AS files WHERE episode_id NOT IN ({})",
                deleted.iter().map(|d| quote(d)).collect::<Vec<_>>().join(", ")
            )
        };
        let create = match dialect {
            SqlDialect::DuckDb => "CREATE OR REPLACE VIEW",
            SqlDialect::Spark => "CREATE OR REPLACE TEMPORARY VIEW",
        };
        out.push_str(&format!("{create} {view} AS {body};\n"));
    }
    out
}
