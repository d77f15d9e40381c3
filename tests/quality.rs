//! On the simulator's data, `touchline quality` ranks the systems the way the paper's Fig.
//! "Trajectory visualization" and Table "User study" describe: TacUMI smoother and more
//! consistent than SLAM-UMI, with no tracking loss; teleop longer and hesitant.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::process::Command;

use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_sim::{SimulateOptions, Task, simulate};
use touchline_store::Store;

#[test]
fn quality_ranks_the_collection_systems_like_the_paper() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let options = SimulateOptions {
            demos_per_task: 3,
            tasks: vec![Task::VaseWiping, Task::ChipHandover],
            seed: 3,
            ..Default::default()
        };
        let written = simulate(&dir.path().join("rec"), &options).unwrap();
        let store = Store::create_local(&store_dir).unwrap();
        store.init().await.unwrap();
        for w in &written {
            ingest_path(&store, &w.path, None, &IngestConfig::default(), &NoProgress)
                .await
                .unwrap();
        }
    });
    let output = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(&store_dir)
        .args(["--json", "quality", "--by", "system"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let group = |system: &str| {
        report["groups"]
            .as_array()
            .unwrap()
            .iter()
            .find(|g| g["system"] == system)
            .unwrap()
            .clone()
    };
    let (tacumi, slam, teleop) = (group("tacumi"), group("slam-umi"), group("vr-teleop"));
    let f = |g: &serde_json::Value, k: &str| g[k].as_f64().unwrap();

    // TacUMI is smoother than SLAM-UMI: less jerk, fewer Hampel and jump outliers. Both are
    // measured on the same 30 Hz clock: the factor of 3 this test once asked for came from
    // SLAM-UMI's 59.94 fps (jerk grows with the cube of the rate), not from the trackers.
    assert!(f(&tacumi, "jerk_rms") * 1.5 < f(&slam, "jerk_rms"), "{tacumi}\n{slam}");
    assert!(f(&tacumi, "hampel_outliers_per_min") < f(&slam, "hampel_outliers_per_min"));
    // One-sample SLAM spikes between two 30 Hz samples are halved by the resampling and may
    // fall under the 2 m/s limit; never more jumps for TacUMI.
    assert!(f(&tacumi, "speed_outliers_per_min") <= f(&slam, "speed_outliers_per_min"));
    assert!(f(&tacumi, "sparc") > f(&slam, "sparc"), "SPARC closer to 0 is smoother");
    // More consistent across demos of the same task.
    assert!(
        f(&tacumi, "consistency") * 2.0 < f(&slam, "consistency"),
        "{tacumi}\n{slam}"
    );
    // Tracking: SLAM loses frames and has invalid demos; the Vive does not.
    assert_eq!(f(&tacumi, "lost_fraction"), 0.0);
    assert!(f(&slam, "lost_fraction") > 0.0);
    assert_eq!(f(&tacumi, "valid_rate"), 1.0);
    assert!(f(&slam, "valid_rate") < 1.0);
    // ArUco-measured gripper widths are noisier than the encoder's.
    assert!(f(&tacumi, "gripper_noise_mm") * 5.0 < f(&slam, "gripper_noise_mm"));
    // Teleoperation: longer episodes with hesitation.
    assert!(f(&teleop, "mean_duration_s") > 1.3 * f(&tacumi, "mean_duration_s"));
    assert!(
        f(&teleop, "idle_fraction") > f(&tacumi, "idle_fraction") + 0.1,
        "{teleop}\n{tacumi}"
    );
    // The metrics were written back as a new version; a second run reuses them.
    let version = report["version"].as_u64().unwrap();
    let again = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(&store_dir)
        .args(["--json", "quality"])
        .output()
        .unwrap();
    let again: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(again["version"].as_u64(), Some(version));
    // Metrics stored under older definitions are recomputed (one new version), not reused.
    rt.block_on(async {
        let store = Store::local(&store_dir).unwrap();
        let mut txn = store.begin().await.unwrap();
        txn.attach("quality", serde_json::json!({"metrics_version": 1}));
        txn.commit("metrics of an older touchline").await.unwrap();
    });
    let recomputed = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(&store_dir)
        .args(["--json", "quality", "--by", "system"])
        .output()
        .unwrap();
    let recomputed: serde_json::Value = serde_json::from_slice(&recomputed.stdout).unwrap();
    assert_eq!(recomputed["version"].as_u64(), Some(version + 2));
    assert_eq!(
        recomputed["groups"], report["groups"],
        "same data, same definitions, same numbers"
    );
    let verify = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(&store_dir)
        .args(["store", "verify"])
        .output()
        .unwrap();
    assert!(verify.status.success());
}
