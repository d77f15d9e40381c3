//! Store behaviour across commits: round trips, snapshots, races, corrupt files, maintenance.

#![allow(
    clippy::too_many_lines,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests and benches may fail loudly

mod common;

use std::sync::Arc;
use std::time::Duration;

use rand::{Rng, SeedableRng};

use common::backend::{Backend, TestStore, backends};
use common::{SMALL, Shape, id, stage, synthetic};
use touchline_store::{
    CommitOutcome, EpisodeId, FrameIndex, Manifest, OperationKind, Store, StoreError, StreamName, TableName,
    episodes_to_batch, frames_to_batch, manifest_path,
};

async fn new_store(backend: Backend) -> (TestStore, Store) {
    TestStore::new(backend).await
}

async fn commit_episodes(store: &Store, names: &[&str], shape: &Shape) -> u64 {
    let episodes: Vec<_> = names
        .iter()
        .enumerate()
        .map(|(k, n)| synthetic(n, shape, k as u32))
        .collect();
    let mut txn = store.begin().await.expect("begin");
    stage(&mut txn, &episodes).await.expect("stage");
    match txn.commit(format!("add {names:?}")).await.expect("commit") {
        CommitOutcome::Committed { version } => version,
        other => panic!("expected a commit, got {other:?}"),
    }
}

#[test]
fn every_table_round_trips_through_parquet() {
    for backend in backends("every_table_round_trips_through_parquet") {
        touchline_testkit::runtime(2).block_on(async {
            let (_dir, store) = new_store(backend).await;
            let dual = Shape {
                frames: 40,
                arms: 2,
                force_sensors: 4,
                streams: &["wrist_cam", "right_tactile"],
                image_side: 16,
            };
            let a = synthetic("ep-a", &SMALL, 1);
            let b = synthetic("ep-b", &dual, 2);
            let mut txn = store.begin().await.unwrap();
            stage(&mut txn, &[a, b]).await.unwrap();
            assert_eq!(
                txn.commit("two").await.unwrap(),
                CommitOutcome::Committed { version: 1 }
            );

            let snapshot = store.snapshot(None).await.unwrap();
            let a = synthetic("ep-a", &SMALL, 1);
            let b = synthetic("ep-b", &dual, 2);
            let mut episodes = snapshot.episodes().await.unwrap();
            episodes.sort_by(|x, y| x.id.cmp(&y.id));
            assert_eq!(episodes, vec![a.episode.clone(), b.episode.clone()]);
            assert_eq!(snapshot.frames(&a.episode.id).await.unwrap(), a.frames);
            assert_eq!(snapshot.frames(&b.episode.id).await.unwrap(), b.frames);
            let wrist = StreamName::new("wrist_cam").unwrap();
            assert_eq!(snapshot.media(&wrist, &b.episode.id).await.unwrap(), b.media[0].1);
            assert_eq!(snapshot.episode(&b.episode.id).await.unwrap().arms, 2);

            // Random access: frames of both episodes with media, in request order.
            let requests = vec![
                (id("ep-b"), FrameIndex(33)),
                (id("ep-a"), FrameIndex(3)),
                (id("ep-b"), FrameIndex(0)),
            ];
            let taken = snapshot
                .take(&requests, &[wrist.clone(), StreamName::new("left_tactile").unwrap()])
                .await
                .unwrap();
            assert_eq!(taken[0].frame, b.frames[33]);
            assert_eq!(taken[1].frame, a.frames[3]);
            assert_eq!(taken[2].frame, b.frames[0]);
            assert_eq!(taken[0].media.len(), 1, "ep-b has no left_tactile stream");
            assert_eq!(taken[0].media[0].1, b.media[0].1[33]);
            assert_eq!(taken[1].media.len(), 2);
            assert_eq!(taken[1].media[1].1, a.media[1].1[3]);

            // Projected reads: only the named columns are decoded, rows in request order.
            let pixels = snapshot
                .take_columns(&TableName::Media(wrist.clone()), &requests, &["pixels"])
                .await
                .unwrap();
            let first = pixels[0].as_ref().unwrap();
            assert_eq!(first.num_columns(), 1);
            let bytes = first
                .column(0)
                .as_any()
                .downcast_ref::<arrow::array::BinaryArray>()
                .unwrap();
            assert_eq!(bytes.value(0), b.media[0].1[33].image.pixels());
            let left = snapshot
                .take_columns(
                    &TableName::Media(StreamName::new("left_tactile").unwrap()),
                    &requests,
                    &["pixels"],
                )
                .await
                .unwrap();
            assert!(left[0].is_none() && left[1].is_some(), "ep-b has no left_tactile rows");
            let bad_column = snapshot.take_columns(&TableName::Frames, &requests, &["nope"]).await;
            assert!(
                matches!(bad_column, Err(StoreError::UnknownColumn { .. })),
                "{bad_column:?}"
            );
            let tracks = snapshot.arm_tracks(&b.episode.id).await.unwrap();
            assert_eq!(tracks, b.frames.iter().map(|f| f.arms.clone()).collect::<Vec<_>>());
            for e in [&a, &b] {
                let joints = snapshot.joint_tracks(&e.episode.id).await.unwrap();
                assert_eq!(
                    joints,
                    e.frames.iter().map(|f| f.joint_positions.clone()).collect::<Vec<_>>()
                );
            }
            assert!(snapshot.joint_tracks(&b.episode.id).await.unwrap()[0].is_some());

            let out_of_range = snapshot.take(&[(id("ep-a"), FrameIndex(12))], &[]).await;
            assert!(
                matches!(
                    out_of_range,
                    Err(StoreError::FrameOutOfRange {
                        frame: 12,
                        frames: 12,
                        ..
                    })
                ),
                "{out_of_range:?}"
            );
            let unknown = snapshot.frames(&id("nope")).await;
            assert!(
                matches!(unknown, Err(StoreError::EpisodeNotFound { .. })),
                "{unknown:?}"
            );

            let info = store.info(None).await.unwrap();
            assert_eq!((info.episodes, info.frames), (2, 52));
            assert_eq!(info.media.get("wrist_cam"), Some(&52));
            assert_eq!(info.media.get("left_tactile"), Some(&12));
            assert_eq!(info.systems.values().sum::<u64>(), 2);
            assert!(store.verify(None).await.unwrap().ok());
        });
    }
}

#[test]
fn files_are_plain_parquet_with_page_index_and_statistics() {
    for backend in backends("files_are_plain_parquet_with_page_index_and_statistics") {
        touchline_testkit::runtime(2).block_on(async {
            let (dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            let manifest = store.manifest(1).await.unwrap();
            let frames = &manifest.tables[&TableName::Frames].files[0];
            let file = bytes::Bytes::from(dir.read(&frames.path).await);
            let options = parquet::arrow::arrow_reader::ArrowReaderOptions::new()
                .with_page_index_policy(parquet::file::metadata::PageIndexPolicy::Required);
            let reader =
                parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new_with_options(file, options)
                    .unwrap();
            let meta = reader.metadata();
            assert!(meta.offset_index().is_some(), "offset index written");
            assert!(meta.column_index().is_some(), "column index written");
            let column = meta.row_group(0).column(1);
            assert!(matches!(column.compression(), parquet::basic::Compression::ZSTD(_)));
            assert!(column.statistics().is_some());
            let rows: usize = reader.build().unwrap().map(|b| b.unwrap().num_rows()).sum();
            assert_eq!(rows, 12);
        });
    }
}

#[test]
fn snapshots_are_isolated_from_later_commits() {
    for backend in backends("snapshots_are_isolated_from_later_commits") {
        touchline_testkit::runtime(2).block_on(async {
            let (_dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            let v1 = store.snapshot(None).await.unwrap();

            // v2 appends; v3 rewrites the episodes table (marks ep-a invalid).
            commit_episodes(&store, &["ep-b"], &SMALL).await;
            let mut txn = store.begin().await.unwrap();
            let mut episodes = store.snapshot(None).await.unwrap().episodes().await.unwrap();
            for e in &mut episodes {
                e.valid = e.id.as_str() != "ep-a";
            }
            txn.replace_table(&TableName::Episodes);
            txn.write_table(TableName::Episodes, &[episodes_to_batch(&episodes).unwrap()])
                .await
                .unwrap();
            assert_eq!(
                txn.commit("mark ep-a invalid").await.unwrap(),
                CommitOutcome::Committed { version: 3 }
            );

            assert_eq!(v1.version(), 1);
            let old = v1.episodes().await.unwrap();
            assert_eq!(old.len(), 1);
            assert!(old[0].valid);
            let reopened = store.snapshot(Some(1)).await.unwrap().episodes().await.unwrap();
            assert_eq!(reopened, old);
            let latest = store.snapshot(None).await.unwrap().episodes().await.unwrap();
            assert_eq!(latest.len(), 2);
            assert_eq!(latest.iter().filter(|e| !e.valid).count(), 1);
            assert_eq!(store.manifest(3).await.unwrap().operation.kind, OperationKind::Rewrite);
            assert!(matches!(
                store.snapshot(Some(9)).await,
                Err(StoreError::VersionNotFound { version: 9, latest: 3 })
            ));

            let log = store.log().await.unwrap();
            assert_eq!(log.len(), 4);
            assert_eq!(log[2].added["frames"], (1, 12));
            assert_eq!(log[3].removed_files, 2, "the two old episodes files");
            assert_eq!(log[3].added.get("episodes"), Some(&(1, 2)));
        });
    }
}

#[test]
fn concurrent_appends_all_land_and_rewrites_conflict() {
    for backend in backends("concurrent_appends_all_land_and_rewrites_conflict") {
        touchline_testkit::runtime(2).block_on(async {
            let (dir, store) = new_store(backend).await;
            // Eight writers on separate handles (as separate processes would be) from the same base.
            let mut txns = Vec::new();
            for k in 0..8u32 {
                let handle = dir.reopen().await;
                let mut txn = handle.begin().await.unwrap();
                assert_eq!(txn.base_version(), 0);
                stage(&mut txn, &[synthetic(&format!("ep-{k}"), &SMALL, k)])
                    .await
                    .unwrap();
                txns.push(txn);
            }
            let results = futures::future::join_all(txns.into_iter().map(|t| t.commit("race"))).await;
            let mut versions: Vec<u64> = results
                .into_iter()
                .map(|r| match r.unwrap() {
                    CommitOutcome::Committed { version } => version,
                    other => panic!("{other:?}"),
                })
                .collect();
            versions.sort_unstable();
            assert_eq!(versions, (1..=8).collect::<Vec<_>>());
            let snapshot = store.snapshot(None).await.unwrap();
            assert_eq!(snapshot.episodes().await.unwrap().len(), 8);
            for k in 0..8 {
                assert_eq!(snapshot.frames(&id(&format!("ep-{k}"))).await.unwrap().len(), 12);
            }

            // Two rewrites of the same table from the same base: exactly one wins.
            let episodes = snapshot.episodes().await.unwrap();
            let mut rewrites = Vec::new();
            for _ in 0..2 {
                let mut txn = store.begin().await.unwrap();
                txn.replace_table(&TableName::Episodes);
                txn.write_table(TableName::Episodes, &[episodes_to_batch(&episodes).unwrap()])
                    .await
                    .unwrap();
                rewrites.push(txn);
            }
            let results = futures::future::join_all(rewrites.into_iter().map(|t| t.commit("rewrite"))).await;
            let wins = results
                .iter()
                .filter(|r| matches!(r, Ok(CommitOutcome::Committed { version: 9 })))
                .count();
            let conflicts: Vec<_> = results.iter().filter_map(|r| r.as_ref().err()).collect();
            assert_eq!(wins, 1, "{results:?}");
            assert_eq!(conflicts.len(), 1);
            assert!(
                matches!(conflicts[0], StoreError::CommitConflict { version: 10, .. }),
                "{conflicts:?}"
            );
            assert!(conflicts[0].to_string().contains("already replaced by version 9"));
            assert_eq!(store.latest_version().await.unwrap(), 9);
            assert_eq!(store.snapshot(None).await.unwrap().episodes().await.unwrap().len(), 8);

            // The same source committed twice at once: one commit, one no-op naming the version.
            let mut same = Vec::new();
            for _ in 0..2 {
                let mut txn = store.begin().await.unwrap();
                stage(&mut txn, &[synthetic("ep-dup", &SMALL, 1)]).await.unwrap();
                same.push(txn);
            }
            let results = futures::future::join_all(same.into_iter().map(|t| t.commit("dup"))).await;
            let outcomes: Vec<_> = results.into_iter().map(|r| r.unwrap()).collect();
            assert!(
                outcomes.contains(&CommitOutcome::Committed { version: 10 }),
                "{outcomes:?}"
            );
            assert!(
                outcomes
                    .iter()
                    .any(|o| matches!(o, CommitOutcome::AlreadyPresent { version: 10, .. })),
                "{outcomes:?}"
            );
            assert!(store.verify(None).await.unwrap().ok());
        });
    }
}

#[test]
fn duplicate_episode_and_bad_batches_leave_the_store_unchanged() {
    for backend in backends("duplicate_episode_and_bad_batches_leave_the_store_unchanged") {
        touchline_testkit::runtime(2).block_on(async {
            let (_dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            let before = store.manifest(1).await.unwrap();

            let mut again = synthetic("ep-a", &SMALL, 9);
            again.episode.source_sha256 = common::sha_of("another source");
            let mut txn = store.begin().await.unwrap();
            stage(&mut txn, &[again]).await.unwrap();
            let err = txn.commit("dup episode").await.unwrap_err();
            assert!(matches!(err, StoreError::CommitConflict { .. }), "{err}");
            assert!(
                touchline_store::error_line(&err).contains("episode ep-a already has rows"),
                "{err}"
            );

            // Wrong schema for the table.
            let txn = store.begin().await.unwrap();
            let mut writer = txn.table_writer(TableName::Frames).unwrap();
            let batch = episodes_to_batch(&[synthetic("ep-x", &SMALL, 0).episode]).unwrap();
            let err = writer.write(&batch).unwrap_err();
            assert!(
                matches!(err, StoreError::SchemaMismatch { ref table, .. } if table == "frames"),
                "{err}"
            );

            // Frames of one episode out of order.
            let mut frames = synthetic("ep-y", &SMALL, 0).frames;
            frames.swap(2, 3);
            let err = writer.write(&frames_to_batch(&frames).unwrap()).unwrap_err();
            assert!(touchline_store::error_line(&err).contains("frame_index"), "{err}");

            assert_eq!(store.latest_version().await.unwrap(), 1);
            assert_eq!(store.manifest(1).await.unwrap(), before);
        });
    }
}

/// Finds the one data file of `table` in the latest manifest.
async fn file_of(store: &Store, table: &str) -> touchline_store::DataFile {
    let manifest = store.manifest(store.latest_version().await.unwrap()).await.unwrap();
    manifest.tables[&TableName::parse(table).unwrap()].files[0].clone()
}

#[test]
fn truncated_and_corrupt_files_give_typed_errors_naming_the_file() {
    for backend in backends("truncated_and_corrupt_files_give_typed_errors_naming_the_file") {
        touchline_testkit::runtime(2).block_on(async {
            let (dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            let frames = file_of(&store, "frames").await;
            let path = frames.path.clone();
            let bytes = dir.read(&path).await;

            // Truncated.
            dir.write(&path, bytes[..bytes.len() / 2].to_vec()).await;
            let fresh = dir.reopen().await;
            let err = fresh
                .snapshot(None)
                .await
                .unwrap()
                .frames(&id("ep-a"))
                .await
                .unwrap_err();
            match &err {
                StoreError::IntegrityMismatch { path, what: "size", .. } => assert_eq!(path, &frames.path),
                other => panic!("expected a size mismatch, got {other:?}"),
            }
            let report = fresh.verify(None).await.unwrap();
            assert!(!report.ok());
            assert!(report.problems[0].contains(&frames.path), "{:?}", report.problems);

            // Same size, garbage footer.
            let mut corrupt = bytes.clone();
            let n = corrupt.len();
            for b in &mut corrupt[n - 60..n - 8] {
                *b = 0xA5;
            }
            dir.write(&path, corrupt).await;
            let fresh = dir.reopen().await;
            let err = fresh
                .snapshot(None)
                .await
                .unwrap()
                .frames(&id("ep-a"))
                .await
                .unwrap_err();
            assert!(
                matches!(&err, StoreError::CorruptDataFile { path, .. } if path == &frames.path),
                "{err:?}"
            );
            assert!(
                err.to_string()
                    .starts_with(&format!("{}: corrupt Parquet file", frames.path)),
                "{err}"
            );
            let report = fresh.verify(Some(1)).await.unwrap();
            assert!(
                report.problems.iter().any(|p| p.contains("sha256 mismatch")),
                "{:?}",
                report.problems
            );

            // Missing.
            dir.remove(&path).await;
            let fresh = dir.reopen().await;
            let err = fresh
                .snapshot(None)
                .await
                .unwrap()
                .frames(&id("ep-a"))
                .await
                .unwrap_err();
            assert!(
                matches!(&err, StoreError::MissingDataFile { path, version: 1 } if path == &frames.path),
                "{err:?}"
            );

            // Restored: everything reads again.
            dir.write(&path, bytes.clone()).await;
            let fresh = dir.reopen().await;
            assert_eq!(
                fresh
                    .snapshot(None)
                    .await
                    .unwrap()
                    .frames(&id("ep-a"))
                    .await
                    .unwrap()
                    .len(),
                12
            );
            assert!(fresh.verify(None).await.unwrap().ok());
        });
    }
}

#[test]
fn a_file_of_the_wrong_table_is_a_schema_mismatch() {
    for backend in backends("a_file_of_the_wrong_table_is_a_schema_mismatch") {
        touchline_testkit::runtime(2).block_on(async {
            let (dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            let media = file_of(&store, "media.wrist_cam").await;
            // Hand-edit the manifest so that `frames` points at a media file.
            let manifest_file = manifest_path(1);
            let mut manifest: Manifest = serde_json::from_slice(&dir.read(&manifest_file).await).unwrap();
            let frames = manifest.tables.get_mut(&TableName::Frames).unwrap();
            frames.files[0].path = media.path.clone();
            frames.files[0].size = media.size;
            dir.write(&manifest_file, serde_json::to_vec(&manifest).unwrap()).await;

            let fresh = dir.reopen().await;
            let err = fresh
                .snapshot(None)
                .await
                .unwrap()
                .frames(&id("ep-a"))
                .await
                .unwrap_err();
            match &err {
                StoreError::SchemaMismatch {
                    path,
                    table,
                    expected,
                    found,
                } => {
                    assert_eq!(path, &media.path);
                    assert_eq!(table, "frames");
                    assert!(expected.contains("force_fields"));
                    assert!(found.contains("pixels"));
                }
                other => panic!("expected SchemaMismatch, got {other:?}"),
            }
        });
    }
}

#[test]
fn a_manifest_that_does_not_parse_is_named() {
    for backend in backends("a_manifest_that_does_not_parse_is_named") {
        touchline_testkit::runtime(2).block_on(async {
            let (dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            dir.write(&manifest_path(1), b"{\"format_version\": 1, \"vers".to_vec())
                .await;
            let err = store.snapshot(None).await.unwrap_err();
            match &err {
                StoreError::ManifestParse { path, .. } => assert_eq!(path, &manifest_path(1)),
                other => panic!("expected ManifestParse, got {other:?}"),
            }
            // The older version still reads; a new commit cannot build on the broken one.
            assert_eq!(store.snapshot(Some(0)).await.unwrap().version(), 0);
            let err = store.begin().await.unwrap_err();
            assert!(matches!(err, StoreError::ManifestParse { .. }));
            // gc refuses to guess which files the broken version references.
            assert!(matches!(
                store.gc(Duration::ZERO, false).await,
                Err(StoreError::ManifestParse { .. })
            ));
        });
    }
}

#[test]
fn gc_removes_only_unreferenced_files_past_the_grace_period() {
    for backend in backends("gc_removes_only_unreferenced_files_past_the_grace_period") {
        touchline_testkit::runtime(2).block_on(async {
            let (dir, store) = new_store(backend).await;
            commit_episodes(&store, &["ep-a"], &SMALL).await;
            // An abandoned transaction leaves orphan data files.
            let mut txn = store.begin().await.unwrap();
            stage(&mut txn, &[synthetic("ep-orphan", &SMALL, 3)]).await.unwrap();
            drop(txn);
            // A rewrite leaves the old episodes file referenced by version 1 only: it must stay.
            let mut txn = store.begin().await.unwrap();
            let episodes = store.snapshot(None).await.unwrap().episodes().await.unwrap();
            txn.replace_table(&TableName::Episodes);
            txn.write_table(TableName::Episodes, &[episodes_to_batch(&episodes).unwrap()])
                .await
                .unwrap();
            txn.commit("rewrite").await.unwrap();

            let recent = store.gc(Duration::from_secs(3600), false).await.unwrap();
            assert!(recent.removed.is_empty());
            assert_eq!(recent.kept_recent, 4, "orphans are younger than the grace period");

            let dry = store.gc(Duration::ZERO, true).await.unwrap();
            assert_eq!(dry.removed.len(), 4);
            let done = store.gc(Duration::ZERO, false).await.unwrap();
            assert_eq!(done.removed, dry.removed);
            for removed in &done.removed {
                assert!(!dir.exists(removed).await, "{removed} removed");
            }
            // Every version still verifies and reads, including the one before the rewrite.
            assert!(store.verify(None).await.unwrap().ok());
            assert_eq!(
                store.snapshot(Some(1)).await.unwrap().episodes().await.unwrap().len(),
                1
            );
            assert_eq!(store.gc(Duration::ZERO, false).await.unwrap().removed.len(), 0);
        });
    }
}

#[test]
fn a_store_on_another_object_store_backend_works_the_same() {
    touchline_testkit::runtime(2).block_on(async {
        let memory = Arc::new(object_store::memory::InMemory::new());
        let store = Store::builder(std::path::Path::new("memory"))
            .with_backend(memory)
            .open()
            .await
            .unwrap();
        assert!(matches!(
            store.latest_version().await,
            Err(StoreError::NotAStore { .. })
        ));
        store.init().await.unwrap();
        assert!(matches!(
            store.init().await,
            Err(StoreError::AlreadyInitialized { version: 0, .. })
        ));
        commit_episodes(&store, &["ep-a", "ep-b"], &SMALL).await;
        let snapshot = store.snapshot(None).await.unwrap();
        let taken = snapshot
            .take(&[(EpisodeId::new("ep-b").unwrap(), FrameIndex(11))], &[])
            .await
            .unwrap();
        assert_eq!(taken[0].frame.index, FrameIndex(11));
        assert!(store.verify(None).await.unwrap().ok());
    });
}

/// A local store that counts LIST requests, to show what finding the latest version costs.
#[derive(Debug)]
struct CountingStore {
    inner: object_store::local::LocalFileSystem,
    lists: std::sync::atomic::AtomicUsize,
    /// Acts as an S3 server that ignores `If-None-Match: *`: every create overwrites.
    ignores_create: bool,
}

impl std::fmt::Display for CountingStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "counting({})", self.inner)
    }
}

#[async_trait::async_trait]
impl object_store::ObjectStore for CountingStore {
    async fn put_opts(
        &self,
        location: &object_store::path::Path,
        payload: object_store::PutPayload,
        mut opts: object_store::PutOptions,
    ) -> object_store::Result<object_store::PutResult> {
        if self.ignores_create {
            opts.mode = object_store::PutMode::Overwrite;
        }
        self.inner.put_opts(location, payload, opts).await
    }
    async fn put_multipart_opts(
        &self,
        location: &object_store::path::Path,
        opts: object_store::PutMultipartOptions,
    ) -> object_store::Result<Box<dyn object_store::MultipartUpload>> {
        self.inner.put_multipart_opts(location, opts).await
    }
    async fn get_opts(
        &self,
        location: &object_store::path::Path,
        options: object_store::GetOptions,
    ) -> object_store::Result<object_store::GetResult> {
        self.inner.get_opts(location, options).await
    }
    fn delete_stream(
        &self,
        locations: futures::stream::BoxStream<'static, object_store::Result<object_store::path::Path>>,
    ) -> futures::stream::BoxStream<'static, object_store::Result<object_store::path::Path>> {
        self.inner.delete_stream(locations)
    }
    fn list(
        &self,
        prefix: Option<&object_store::path::Path>,
    ) -> futures::stream::BoxStream<'static, object_store::Result<object_store::ObjectMeta>> {
        self.lists.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.inner.list(prefix)
    }
    async fn list_with_delimiter(
        &self,
        prefix: Option<&object_store::path::Path>,
    ) -> object_store::Result<object_store::ListResult> {
        self.lists.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.inner.list_with_delimiter(prefix).await
    }
    async fn copy_opts(
        &self,
        from: &object_store::path::Path,
        to: &object_store::path::Path,
        options: object_store::CopyOptions,
    ) -> object_store::Result<()> {
        self.inner.copy_opts(from, to, options).await
    }
}

#[test]
fn the_latest_of_10000_versions_is_found_without_listing() {
    let dir = tempfile::tempdir().unwrap();
    let counting = Arc::new(CountingStore {
        inner: object_store::local::LocalFileSystem::new_with_prefix(dir.path()).unwrap(),
        lists: std::sync::atomic::AtomicUsize::new(0),
        ignores_create: false,
    });
    let lists = || counting.lists.load(std::sync::atomic::Ordering::SeqCst);
    touchline_testkit::runtime(2).block_on(async {
        let store = Store::builder(dir.path())
            .with_backend(counting.clone())
            .open()
            .await
            .unwrap();
        store.init().await.unwrap();
        // 10,000 versions as an older touchline left them: manifests, no `_latest` hint.
        let zero: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(manifest_path(0))).unwrap()).unwrap();
        for v in 1..=10_000u64 {
            let mut manifest = zero.clone();
            manifest["version"] = v.into();
            manifest["parent"] = (v - 1).into();
            std::fs::write(dir.path().join(manifest_path(v)), manifest.to_string()).unwrap();
        }
        std::fs::remove_file(dir.path().join("_versions/_latest")).unwrap();
        assert_eq!(store.latest_version().await.unwrap(), 10_000, "no hint: listed");
        // A commit notes the version it made; from then on no listing.
        let mut txn = store.begin().await.unwrap();
        txn.attach("note", serde_json::json!({"k": 1}));
        assert_eq!(
            txn.commit("one more").await.unwrap(),
            CommitOutcome::Committed { version: 10_001 }
        );
        let before = lists();
        assert_eq!(store.latest_version().await.unwrap(), 10_001);
        assert_eq!(store.snapshot(None).await.unwrap().version(), 10_001);
        assert_eq!(lists(), before, "the hint is used: no LIST of _versions/");
        // A commit whose hint update was lost is found by probing past the hint.
        let mut next = zero.clone();
        next["version"] = 10_002u64.into();
        next["parent"] = 10_001u64.into();
        std::fs::write(dir.path().join(manifest_path(10_002)), next.to_string()).unwrap();
        assert_eq!(store.latest_version().await.unwrap(), 10_002);
        assert_eq!(lists(), before);
        // A hint naming a version that does not exist, or garbage, is not trusted.
        for bad in ["20000", "not a number", "9000"] {
            std::fs::write(dir.path().join("_versions/_latest"), bad).unwrap();
            assert_eq!(store.latest_version().await.unwrap(), 10_002, "hint {bad:?}");
        }
        assert!(lists() > before, "an untrusted hint falls back to listing");
        // Listing still shows every version.
        assert_eq!(store.versions().await.unwrap().len(), 10_003);
    });
}

#[test]
fn the_footer_cache_is_bounded() {
    for backend in backends("the_footer_cache_is_bounded") {
        touchline_testkit::runtime(2).block_on(async {
            let (test, _) = new_store(backend).await;
            let store = test
                .reopen_with(touchline_store::StoreOptions::default().with_footer_cache_entries(2))
                .await;
            for k in 0..4 {
                let name = format!("ep-{k}");
                commit_episodes(&store, &[name.as_str()], &SMALL).await;
            }
            let snapshot = store.snapshot(None).await.unwrap();
            // Every table file of four commits is read: more footers than the cache may hold.
            for k in 0..4 {
                let id = EpisodeId::new(format!("ep-{k}")).unwrap();
                assert!(!snapshot.frames(&id).await.unwrap().is_empty());
                assert!(store.cached_footers() <= 2, "{}", store.cached_footers());
            }
            assert_eq!(store.cached_footers(), 2);
        });
    }
}

#[test]
fn a_server_that_ignores_conditional_puts_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let racy = Arc::new(CountingStore {
        inner: object_store::local::LocalFileSystem::new_with_prefix(dir.path()).unwrap(),
        lists: std::sync::atomic::AtomicUsize::new(0),
        ignores_create: true,
    });
    let location = touchline_store::StoreLocation::parse("s3://racy/store").unwrap();
    let err = touchline_testkit::runtime(2)
        .block_on(async {
            Store::builder(location)
                .with_backend(racy)
                .open()
                .await?
                .check_conditional_put()
                .await
        })
        .unwrap_err();
    assert!(matches!(err, StoreError::NoConditionalPut { .. }), "{err:?}");
    let line = touchline_store::error_line(&err);
    assert!(
        line.starts_with("s3://racy/store: the S3 server does not honour conditional puts"),
        "{line}"
    );
    assert!(
        line.contains("a second create-if-absent of the same key succeeded"),
        "{line}"
    );
    // The probe leaves nothing behind.
    assert_eq!(
        std::fs::read_dir(dir.path().join("_probe")).map_or(0, Iterator::count),
        0
    );
    // Every backend the suite runs on passes the same probe (moto's S3 server included).
    for backend in backends("a_server_that_ignores_conditional_puts_is_refused") {
        touchline_testkit::runtime(2).block_on(async {
            let (_test, store) = new_store(backend).await;
            store.check_conditional_put().await.unwrap();
        });
    }
}

/// A file of random floats (incompressible) bigger than two upload parts of 8 MiB: on S3 a
/// multipart upload of three parts (the server refuses parts under 5 MiB but the last), then
/// read back whole and one episode by its row range.
#[test]
fn large_files_upload_in_parts_and_read_back_by_range() {
    use touchline_store::arrow::array::{ArrayRef, Float32Builder, ListBuilder, StringArray, UInt32Array};
    use touchline_store::arrow::record_batch::RecordBatch;
    let table = TableName::Embeddings {
        stream: StreamName::new("wrist_cam").unwrap(),
        encoder: StreamName::new("noise").unwrap(),
    };
    let (episodes, frames, width) = (3usize, 1000u32, 2048usize);
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut batches = Vec::new();
    for e in 0..episodes {
        let mut embedding = ListBuilder::new(Float32Builder::new());
        for _ in 0..frames {
            for _ in 0..width {
                embedding.values().append_value(rng.random::<f32>());
            }
            embedding.append(true);
        }
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![format!("ep-{e}"); frames as usize])),
            Arc::new(UInt32Array::from_iter_values(0..frames)),
            Arc::new(embedding.finish()),
        ];
        batches.push(RecordBatch::try_new(touchline_store::embeddings_schema(), columns).unwrap());
    }
    for backend in backends("large_files_upload_in_parts_and_read_back_by_range") {
        touchline_testkit::runtime(2).block_on(async {
            let (_test, store) = new_store(backend).await;
            let mut txn = store.begin().await.unwrap();
            txn.write_table(table.clone(), &batches).await.unwrap();
            txn.commit("big").await.unwrap();
            let manifest = store.manifest(1).await.unwrap();
            let file = &manifest.tables[&table].files[0];
            assert!(file.size > 2 * 8 * 1024 * 1024, "{backend:?}: {} bytes", file.size);
            let snapshot = store.snapshot(None).await.unwrap();
            let whole: usize = snapshot
                .scan_table(&table)
                .await
                .unwrap()
                .iter()
                .map(RecordBatch::num_rows)
                .sum();
            assert_eq!(whole, episodes * frames as usize);
            let one = snapshot.scan_episode(&table, &id("ep-1")).await.unwrap();
            let embedding = one[0].column_by_name("embedding").unwrap();
            let expected = batches[1].column_by_name("embedding").unwrap();
            assert_eq!(one.iter().map(RecordBatch::num_rows).sum::<usize>(), frames as usize);
            assert_eq!(
                embedding.to_data().slice(0, one[0].num_rows()),
                expected.to_data().slice(0, one[0].num_rows())
            );
            assert!(store.verify(None).await.unwrap().ok(), "{backend:?}");
        });
    }
}
