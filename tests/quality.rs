//! On the simulator's data, `touchline quality` ranks the systems the way the paper's Fig.
//! "Trajectory visualization" and Table "User study" describe: TacUMI smoother and more
//! consistent than SLAM-UMI, with no tracking loss; teleop longer and hesitant.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

mod support;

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
        let store = Store::builder(&store_dir).init_if_missing().open().await.unwrap();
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
    let group = |system: &str| group_of(&report, system);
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
    operators_add_up_to_their_systems(&store_dir, &report);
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
        let store = Store::builder(&store_dir).open().await.unwrap();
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

/// A store written by the last build of table layout 2 (tests/fixtures/store_format_v2) reads,
/// verifies and takes this build's metrics: the joint-space columns appended to `episodes`
/// are null in its files, then computed and committed beside them.
#[test]
fn a_store_of_the_previous_layout_reads_verifies_and_gains_joint_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    support::copy_dir(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_format_v2/store"),
        &store_dir,
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = Store::builder(&store_dir).create_if_missing().open().await.unwrap();
        let old = store.snapshot(None).await.unwrap();
        assert_eq!(old.version(), 3);
        let episodes = old.episodes().await.unwrap();
        assert_eq!(episodes.len(), 3);
        assert!(episodes.iter().all(|e| e.joint_quality.is_none()));
        // The old build filed the fork's bi_arx5 recordings as vr-teleop (this build files
        // them as kinesthetic): the stored label reads as written.
        assert!(
            episodes
                .iter()
                .all(|e| e.system == touchline_store::CollectionSystem::VrTeleop),
            "{:?}",
            episodes.iter().map(|e| e.system).collect::<Vec<_>>()
        );
        // The MCAP episode has poses, and their metrics were stored by the old build.
        assert_eq!(episodes.iter().filter(|e| e.quality.is_some()).count(), 1);
        let report = store.verify(None).await.unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);

        let run = touchline_transforms::quality_metrics(&store, &touchline_transforms::QualityOptions::default())
            .await
            .unwrap();
        assert_eq!((run.version, run.computed), (4, 3));
        for e in &run.episodes {
            let joints = e.joint_quality.unwrap_or_else(|| panic!("{} has joints: {e:?}", e.id));
            assert!(
                joints.jerk_rms.is_finite() && joints.path_length_rad > 0.0,
                "{joints:?}"
            );
        }
        let reread = store.snapshot(None).await.unwrap().episodes().await.unwrap();
        assert_eq!(reread, run.episodes);
        // The old version still reads as it was, and the whole history verifies.
        assert!(
            store.snapshot(Some(3)).await.unwrap().episodes().await.unwrap()[0]
                .joint_quality
                .is_none()
        );
        let report = store.verify(None).await.unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        assert_eq!(report.versions, vec![0, 1, 2, 3, 4]);
    });
}

/// `quality --by system-and-operator` on `store_dir` against the per-system `report`: the
/// simulated SLAM-UMI and VR-teleop recordings name their operator, the TacUMI ones (LeRobot
/// datasets, which have no such field) none; a system's operators add up to the system's
/// attempts and valid data.
fn operators_add_up_to_their_systems(store_dir: &std::path::Path, report: &serde_json::Value) {
    let group = |system: &str| group_of(report, system);
    let output = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(store_dir)
        .args(["--json", "quality", "--by", "system-and-operator"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let by_operator: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(by_operator["by"], "system_and_operator");
    let groups = by_operator["groups"].as_array().unwrap();
    let operator_of = |system: &str| groups.iter().find(|g| g["system"] == system).unwrap()["operator"].clone();
    assert_eq!(operator_of("slam-umi"), "simulator", "{by_operator}");
    assert!(operator_of("tacumi").is_null(), "{by_operator}");
    for system in ["tacumi", "slam-umi", "vr-teleop"] {
        let sum = |key: &str| -> u64 {
            groups
                .iter()
                .filter(|g| g["system"] == system)
                .map(|g| g[key].as_u64().unwrap())
                .sum()
        };
        let per_system = group(system);
        assert_eq!(
            (sum("attempts"), sum("valid")),
            (
                per_system["attempts"].as_u64().unwrap(),
                per_system["valid"].as_u64().unwrap()
            ),
            "{system}: {by_operator}"
        );
    }
}

/// The group of `system` in a `quality --json` report.
fn group_of(report: &serde_json::Value, system: &str) -> serde_json::Value {
    report["groups"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["system"] == system)
        .unwrap()
        .clone()
}
