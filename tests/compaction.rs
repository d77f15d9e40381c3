//! Bounding a store (docs/CURATION.md, "Compaction and retention"): `store compact` rewrites
//! the files mostly holding deleted episodes as a commit, earlier versions read on until the
//! retention lets them go, `gc` then frees their files, `store log` marks them, and `verify`
//! passes at every step (store/tests/crash.rs kills compactions at random points).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use support::{json_of, touchline};

use std::path::Path;

use touchline_store::{EditRequest, EpisodeEdit, EpisodeSelection, Store, StoreError};

async fn delete(store: &Store, episodes: Vec<String>) {
    let request = EditRequest {
        selection: EpisodeSelection {
            episodes,
            ..EpisodeSelection::default()
        },
        edit: EpisodeEdit::Delete,
        reason: Some("drift".into()),
        author: Some("ana".into()),
        all: false,
        dry_run: false,
    };
    touchline_store::edit_episodes(store, &request).await.unwrap();
}

fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        let meta = entry.metadata().unwrap();
        total += if meta.is_dir() {
            dir_bytes(&entry.path())
        } else {
            meta.len()
        };
    }
    total
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[expect(clippy::too_many_lines, reason = "one store through compaction, gc and retention")]
async fn compaction_rewrites_mostly_deleted_files_and_gc_frees_them_past_the_retention() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    support::ingest(&store, &support::fixtures().join("slam_umi/dataset.zarr.zip")).await;
    let snapshot = store.snapshot(None).await.unwrap();
    let episodes = snapshot.episodes().await.unwrap();
    let tacumi: Vec<_> = episodes
        .iter()
        .filter(|e| e.system == touchline_store::CollectionSystem::TacUmi)
        .collect();
    let (gone, kept) = (tacumi[0].id.clone(), tacumi[1].id.clone());
    let kept_frames = snapshot.frames(&kept).await.unwrap();
    let gone_frames = snapshot.frames(&gone).await.unwrap();
    delete(&store, vec![gone.to_string()]).await;
    let deleted_in = store.latest_version().await.unwrap();

    // A delete younger than --older-than stays restorable: nothing is rewritten.
    let young = json_of(&touchline(
        &store_dir,
        &["--json", "store", "compact", "--older-than", "1h"],
    ));
    assert!(
        young["committed"].is_null() && young["files"].as_array().unwrap().is_empty(),
        "{young}"
    );
    assert_eq!(young["too_recent"], 1);
    let dry = json_of(&touchline(
        &store_dir,
        &["--json", "store", "compact", "--older-than", "0s", "--dry-run"],
    ));
    assert!(dry["committed"].is_null());
    assert_eq!(store.latest_version().await.unwrap(), deleted_in);
    // Half the rows of the TacUMI dataset's files are the deleted episode's: rewritten.
    let report = json_of(&touchline(
        &store_dir,
        &["--json", "store", "compact", "--older-than", "0s"],
    ));
    let compacted = deleted_in + 1;
    assert_eq!(report["committed"], compacted, "{report}");
    let files = report["files"].as_array().unwrap();
    assert_eq!(
        files,
        dry["files"].as_array().unwrap(),
        "the dry run said what it would do"
    );
    let tables: Vec<&str> = files.iter().map(|f| f["table"].as_str().unwrap()).collect();
    for table in ["episodes", "frames"] {
        assert!(tables.contains(&table), "{tables:?}");
    }
    assert!(
        files
            .iter()
            .all(|f| f["dropped_rows"].as_u64().unwrap() * 2 >= f["rows"].as_u64().unwrap())
    );
    assert_eq!(report["purged"], serde_json::json!([gone.to_string()]));

    // The latest version reads as before the compaction; the earlier one as it was.
    let latest = store.snapshot(None).await.unwrap();
    assert_eq!(latest.episodes().await.unwrap().len(), episodes.len() - 1);
    assert_eq!(latest.frames(&kept).await.unwrap(), kept_frames);
    assert!(matches!(
        latest.episode(&gone).await,
        Err(StoreError::EpisodeDeleted { .. } | StoreError::EpisodeNotFound { .. })
    ));
    let before = store.snapshot(Some(deleted_in - 1)).await.unwrap();
    assert_eq!(before.frames(&gone).await.unwrap(), gone_frames);
    // A purged episode cannot come back; the refusal says why.
    let restore = touchline(&store_dir, &["episodes", "restore", "--episodes", gone.as_str()]);
    assert!(!restore.status.success());
    assert!(
        String::from_utf8_lossy(&restore.stderr).contains("compact"),
        "{restore:?}"
    );
    let verify = store.verify(None).await.unwrap();
    assert!(verify.ok(), "{:?}", verify.problems);

    // Every version is retained: gc frees nothing the earlier versions read.
    let kept_all = json_of(&touchline(
        &store_dir,
        &["--json", "store", "gc", "--grace", "0", "--retention", "forever"],
    ));
    assert!(kept_all["removed"].as_array().unwrap().is_empty(), "{kept_all}");
    let bytes_before = dir_bytes(&store_dir.join("data"));
    // A retention of zero lets every version but the latest go, and gc frees their files.
    let freed = json_of(&touchline(
        &store_dir,
        &["--json", "store", "gc", "--grace", "0", "--retention", "0s"],
    ));
    assert_eq!(freed["expired_before"], compacted, "{freed}");
    let removed = freed["removed"].as_array().unwrap();
    assert_eq!(removed.len(), files.len(), "the replaced files: {freed}");
    assert!(dir_bytes(&store_dir.join("data")) < bytes_before);
    let log = json_of(&touchline(&store_dir, &["--json", "store", "log"]));
    for entry in log.as_array().unwrap() {
        let version = entry["version"].as_u64().unwrap();
        assert_eq!(entry["expired"], version < compacted, "{entry}");
    }
    match store.snapshot(Some(deleted_in)).await {
        Err(StoreError::VersionExpired { version, before, .. }) => {
            assert_eq!((version, before), (deleted_in, compacted));
        }
        other => panic!("an expired version read: {other:?}"),
    }
    let verify = store.verify(None).await.unwrap();
    assert!(verify.ok(), "{:?}", verify.problems);
    assert_eq!(verify.versions, vec![compacted]);
    assert_eq!(
        store.snapshot(None).await.unwrap().frames(&kept).await.unwrap(),
        kept_frames
    );
}
