//! Statistics stored with the version and merged as episodes are added equal a single pass.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::path::{Path, PathBuf};
use std::process::Command;

use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_store::Store;

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("ingest/tests/fixtures")
        .join(rel)
}

fn stats(store: &Path) -> serde_json::Value {
    stats_with(store, &[])
}

fn stats_with(store: &Path, extra: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(store)
        .args(["--json", "stats"])
        .args(extra)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn close(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    match (a, b) {
        (serde_json::Value::Number(x), serde_json::Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-9 * (1.0 + y.abs()), "{at}: {x} vs {y}");
        }
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>(), "{at}");
            for (k, v) in x {
                close(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (serde_json::Value::Array(x), serde_json::Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (v, w)) in x.iter().zip(y).enumerate() {
                close(v, w, &format!("{at}[{i}]"));
            }
        }
        (x, y) => assert_eq!(x, y, "{at}"),
    }
}

#[test]
fn incremental_statistics_equal_a_single_pass() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let sources = [
        fixture("lerobot/v30"),
        fixture("vr_teleop/clean"),
        fixture("slam_umi/dataset.zarr.zip"),
    ];
    let make = |name: &str| {
        let path = dir.path().join(name);
        let store = rt.block_on(Store::builder(&path).init_if_missing().open()).unwrap();
        (path, store)
    };
    // Incremental: stats after each ingest.
    let (incremental, store) = make("incremental");
    let mut versions = Vec::new();
    for source in &sources {
        rt.block_on(ingest_path(&store, source, None, &IngestConfig::default(), &NoProgress))
            .unwrap();
        let s = stats(&incremental);
        versions.push(s["version"].as_u64().unwrap());
    }
    let last = stats(&incremental);
    assert_eq!(
        last["version"].as_u64(),
        versions.last().copied(),
        "nothing new: no new version"
    );
    // An older version is reported as it was, read-only: the first ingest's stats version
    // holds only the LeRobot fixture's two episodes.
    let first = versions[0].to_string();
    let old = stats_with(&incremental, &["--version", &first]);
    assert_eq!(old["episodes"], 2);
    assert_eq!(old["version"].as_u64(), Some(versions[0]));
    // An ingest version without a stats attachment is computed in memory, nothing committed.
    let before = (versions[0] - 1).to_string();
    let computed = stats_with(&incremental, &["--version", &before]);
    assert_eq!(computed["episodes"], 2);
    assert_eq!(stats(&incremental)["version"].as_u64(), versions.last().copied());

    // Single pass over the same data.
    let (single, store) = make("single");
    for source in &sources {
        rt.block_on(ingest_path(&store, source, None, &IngestConfig::default(), &NoProgress))
            .unwrap();
    }
    let once = stats(&single);
    assert_eq!(once["episodes"], 5);
    close(&last["stats"], &once["stats"], "stats");
    // Per-system groups and LeRobot's key set.
    let tacumi = &once["stats"]["tacumi"]["observation.state/1arm"];
    for key in ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"] {
        assert!(tacumi.get(key).is_some(), "{key}");
    }
    assert_eq!(tacumi["count"][0], 35);
    // Relative action chunks (16 steps, padded steps left out): step 0 of every frame is the
    // identity, so the first rot6d value reaches 1 and every frame contributes 1 to 16 steps.
    let relative = &once["stats"]["tacumi"]["action.relative/1arm"];
    let count = relative["count"][0].as_u64().unwrap();
    assert!((35 + 15..=35 * 16).contains(&count), "{count}");
    assert!((relative["max"][3].as_f64().unwrap() - 1.0).abs() < 1e-6);
    assert!(relative["min"][0].as_f64().unwrap() <= 0.0 && relative["max"][0].as_f64().unwrap() >= 0.0);
    assert_eq!(once["stats"]["slam-umi"]["observation.state/2arm"]["count"][0], 21);
    assert_eq!(once["stats"]["all"]["observation.state/1arm"]["count"][0], 35 + 61);
    assert_eq!(
        once["stats"]["vr-teleop"]["observation.joints"]["names"]
            .as_array()
            .unwrap()
            .len(),
        7
    );
}
