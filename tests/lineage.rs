//! Lineage (docs/CURATION.md): checkpoints and exports record the store, version and episodes
//! they were made from and register with the store, `touchline lineage` follows both ways,
//! a delete of a used episode says who used it, and `store info` says where the bytes go.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use support::{json_of, touchline};

use std::path::Path;

/// A model and batches small enough for a few steps in a debug build (tests/cpm_cli.rs).
const TINY: &str = r#"
epochs = 1
steps_per_epoch = 2
validation_fraction = 0.0
checkpoint_every = 2

[spec]
batch_size = 8
group_size = 4
image_side = 16
min_dt = 2
max_dt = 6

[spec.chunk]
horizon = 8

[cpm]
d_model = 16
heads = 2
layers = 1
embed_dim = 8
cnn_channels = [4, 4, 8]
action_channels = 8
"#;

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[expect(
    clippy::too_many_lines,
    reason = "one story: train, export, follow, delete, follow again"
)]
async fn checkpoints_and_exports_know_their_episodes_and_the_store_knows_them() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    let snapshot = store.snapshot(None).await.unwrap();
    let version = snapshot.version();
    let mut ids: Vec<String> = snapshot
        .episodes()
        .await
        .unwrap()
        .iter()
        .map(|e| e.id.to_string())
        .collect();
    ids.sort();
    assert_eq!(ids.len(), 2);

    // A run from the store records its lineage in every checkpoint and registers itself.
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).unwrap();
    let run = dir.path().join("run");
    json_of(&touchline(
        &store_dir,
        &["train", "cpm", "--config", s(&config), "--out", s(&run)],
    ));
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoints/step-00000002/checkpoint.json")).unwrap()).unwrap();
    let lineage = &meta["lineage"];
    assert_eq!(lineage["version"], version, "{meta}");
    assert_eq!(lineage["store"], store.location());
    assert_eq!(lineage["episodes"], serde_json::json!(ids));
    assert_eq!(lineage["spec_sha256"].as_str().unwrap().len(), 64);
    // The checkpoint's lineage read back lists both episodes with their source.
    let listed = json_of(&touchline(&store_dir, &["--json", "lineage", s(&run)]));
    assert_eq!(listed["kind"], "checkpoint");
    let rows = listed["episodes"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{listed}");
    let source_sha = snapshot.manifest().sources[0].sha256.clone();
    assert!(
        rows.iter().all(|r| r["source_sha256"] == source_sha.as_str()),
        "{listed}"
    );

    // Exports record and register theirs; so does the PyTorch export of the checkpoint.
    let lerobot = dir.path().join("lerobot");
    let umi = dir.path().join("buffer.zarr.zip");
    let cpm = dir.path().join("cpm");
    let one = ids[0].as_str();
    json_of(&touchline(
        &store_dir,
        &["--json", "export", "lerobot", "--out", s(&lerobot)],
    ));
    json_of(&touchline(
        &store_dir,
        &["--json", "export", "umi", "--out", s(&umi), "--episodes", one],
    ));
    json_of(&touchline(
        &store_dir,
        &[
            "--json",
            "export",
            "cpm",
            "--checkpoint",
            s(&run.join("checkpoints/step-00000002")),
            "--out",
            s(&cpm),
        ],
    ));
    let written: serde_json::Value =
        serde_json::from_slice(&std::fs::read(lerobot.join(touchline_export::LINEAGE_FILE)).unwrap()).unwrap();
    assert_eq!(written["lineage"]["episodes"], serde_json::json!(ids));
    for (path, kind, count) in [
        (&lerobot, "lerobot_export", 2),
        (&umi, "umi_export", 1),
        (&cpm, "cpm_export", 2),
    ] {
        let listed = json_of(&touchline(&store_dir, &["--json", "lineage", s(path)]));
        assert_eq!(listed["kind"], kind, "{listed}");
        assert_eq!(listed["episodes"].as_array().unwrap().len(), count, "{kind}: {listed}");
    }
    let uses = store.uses().await.unwrap();
    let mut kinds: Vec<&str> = uses.iter().map(|u| u.kind.as_str()).collect();
    kinds.sort_unstable();
    assert_eq!(kinds, ["checkpoint", "cpm_export", "lerobot_export", "umi_export"]);
    // Registration moved no version: the store's data did not change.
    assert_eq!(store.latest_version().await.unwrap(), version);

    // From the episode's side: its source, and what used it.
    let other = ids[1].as_str();
    let episode = json_of(&touchline(&store_dir, &["--json", "lineage", "--episode", other]));
    assert_eq!(episode["source"]["sha256"], source_sha.as_str());
    let mut used: Vec<&str> = episode["used_by"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u["kind"].as_str().unwrap())
        .collect();
    used.sort_unstable();
    assert_eq!(
        used,
        ["checkpoint", "cpm_export", "lerobot_export"],
        "the UMI export took only {one}"
    );

    // Deleting it says which checkpoints and exports used it; its lineage stays.
    let deleted = touchline(
        &store_dir,
        &["episodes", "delete", "--episodes", other, "--reason", "slipped"],
    );
    json_of(&deleted);
    let said = String::from_utf8_lossy(&deleted.stderr);
    assert!(said.contains("checkpoint at") && said.contains(s(&run)), "{said}");
    assert!(said.contains("lerobot export at"), "{said}");
    let after = json_of(&touchline(&store_dir, &["--json", "lineage", "--episode", other]));
    assert_eq!(after["deleted"], true);
    let listed = json_of(&touchline(&store_dir, &["--json", "lineage", s(&run)]));
    let row = listed["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["episode"] == other)
        .unwrap()
        .clone();
    assert_eq!(row["deleted"], false, "the checkpoint's own version: not deleted there");

    // A path that is neither is one error naming it; no lineage is invented.
    let err = touchline(&store_dir, &["lineage", s(dir.path())]);
    assert!(!err.status.success());
    assert!(String::from_utf8_lossy(&err.stderr).contains("not a checkpoint"));
}

/// `store info`'s sizes add up: per system and per operator to the live episodes' bytes, and
/// with the deleted episodes' share to every table's files.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn store_info_says_where_the_bytes_go() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    support::ingest(&store, &support::fixtures().join("slam_umi/dataset.zarr.zip")).await;
    let info = json_of(&touchline(&store_dir, &["--json", "store", "info"]));
    let sizes = &info["sizes"];
    let sum = |v: &serde_json::Value| {
        v.as_object()
            .unwrap()
            .values()
            .map(|b| b.as_u64().unwrap())
            .sum::<u64>()
    };
    let tables: u64 = info["tables"]
        .as_object()
        .unwrap()
        .values()
        .map(|t| t["bytes"].as_u64().unwrap())
        .sum();
    assert_eq!(sizes["total_bytes"].as_u64().unwrap(), tables);
    let per_system = sum(&sizes["per_system"]);
    assert_eq!(per_system, sum(&sizes["per_operator"]));
    assert!(sizes["per_system"]["tacumi"].as_u64().unwrap() > 0, "{sizes}");
    assert!(sizes["per_system"]["slam-umi"].as_u64().unwrap() > 0, "{sizes}");
    // Apportioned by rows, rounded per episode: within a byte per episode of the tables.
    let episodes = info["episodes"].as_u64().unwrap();
    assert!(per_system.abs_diff(tables) <= episodes, "{per_system} vs {tables}");
    assert!(sizes["training_copy_bytes"].as_u64().unwrap() > 0);
    assert_eq!(sizes["sources_sized"], 2);
    assert!(sizes["source_bytes"].as_u64().unwrap() > 0);

    let snapshot = store.snapshot(None).await.unwrap();
    let victim = snapshot
        .episodes()
        .await
        .unwrap()
        .into_iter()
        .find(|e| e.system == touchline_store::CollectionSystem::SlamUmi)
        .unwrap();
    json_of(&touchline(
        &store_dir,
        &[
            "episodes",
            "delete",
            "--episodes",
            victim.id.as_str(),
            "--reason",
            "drift",
        ],
    ));
    let info = json_of(&touchline(&store_dir, &["--json", "store", "info"]));
    let sizes = &info["sizes"];
    let deleted = sizes["deleted_bytes"].as_u64().unwrap();
    assert!(deleted > 0, "{sizes}");
    let live = sum(&sizes["per_system"]);
    assert!(
        (live + deleted).abs_diff(tables) <= episodes + 1,
        "{live} + {deleted} vs {tables}"
    );
    assert_eq!(info["deleted_episodes"], 1);
}
