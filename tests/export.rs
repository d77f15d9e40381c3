//! `touchline export lerobot`, checked by the other side's own library: datasets written by
//! lerobot (and one by pyarrow/PyAV) are ingested, exported, and opened by the real lerobot
//! 0.6 (tests/python/lerobot_export.py: `LeRobotDataset`, a DataLoader with a 16-step action
//! chunk, state and action bit for bit against the source, recorded images pixel for pixel,
//! meta/stats.json against lerobot's own statistics). Then the export goes back in, and what
//! an export must refuse.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use touchline_export::{ExportError, ExportOptions, export_lerobot, export_umi};
use touchline_store::{EpisodeQuery, Store};

/// The Python 3.12 interpreter with lerobot 0.6 (`TOUCHLINE_LEROBOT_PYTHON`, as .ci/run
/// installs it); `None` (the test skips) only outside CI and without TOUCHLINE_REQUIRE_OPTIONAL.
fn lerobot_python() -> Option<PathBuf> {
    if let Some(python) = std::env::var_os("TOUCHLINE_LEROBOT_PYTHON") {
        return Some(PathBuf::from(python));
    }
    touchline_testkit::skipped(
        "tests/export.rs",
        "TOUCHLINE_LEROBOT_PYTHON is not set: a Python 3.12 with `pip install 'lerobot[dataset]==0.6.1'`",
    );
    None
}

fn touchline(store: &Path, args: &[&str]) -> std::process::Output {
    let output = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(store)
        .args(args)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "touchline {args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// Runs tests/python/lerobot_export.py on an export (against the LeRobot dataset it came
/// from, if any) and returns what it compared.
fn lerobot_check(
    python: &Path,
    export: &Path,
    source: Option<&Path>,
    scratch: &Path,
    label: &str,
) -> serde_json::Value {
    let checked = scratch.join(format!("checked-{}.json", label.replace('/', "-")));
    python_check(
        python,
        "lerobot_export.py",
        &[export, source.unwrap_or(Path::new("-"))],
        &checked,
        scratch,
        label,
    )
}

/// Runs tests/python/`script` with `args` and then the report path `checked` (offline, the
/// Hugging Face cache in `scratch`), and returns the report it wrote.
fn python_check(
    python: &Path,
    script: &str,
    args: &[&Path],
    checked: &Path,
    scratch: &Path,
    label: &str,
) -> serde_json::Value {
    let run = Command::new(python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python").join(script))
        .args(args)
        .arg(checked)
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_DATASETS_CACHE", scratch.join("hf-cache"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{label}: {script}: {}\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_slice(&std::fs::read(checked).unwrap()).unwrap()
}

fn source_frames(dataset: &Path) -> u64 {
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dataset.join("meta/info.json")).unwrap()).unwrap();
    info["total_frames"].as_u64().unwrap()
}

#[tokio::test]
async fn lerobot_datasets_export_and_load_in_lerobot_with_the_sources_values() {
    let Some(python) = lerobot_python() else { return };
    let fixtures = support::fixtures();
    // Written by lerobot 0.6.1 itself (TacUMI's xense_flare, the fork's bi_arx5), and the
    // pyarrow/PyAV one with a PNG tactile stream (its images are compared pixel for pixel).
    for (name, state_len, image_source) in [
        ("lerobot_real", 10, false),
        ("lerobot_bi_arx5", 14, false),
        ("lerobot/v30", 10, true),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let store_dir = dir.path().join("store");
        let store = support::new_store(&store_dir).await;
        let source = fixtures.join(name);
        support::ingest(&store, &source).await;
        let out = dir.path().join("export");
        let output = touchline(
            &store_dir,
            &["--json", "export", "lerobot", "--out", out.to_str().unwrap()],
        );
        let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        let frames = source_frames(&source);
        assert_eq!(report["frames"].as_u64(), Some(frames), "{name}: {report}");
        assert_eq!(report["episodes"].as_u64(), Some(2), "{name}");
        let seen = lerobot_check(&python, &out, Some(&source), dir.path(), name);
        assert_eq!(seen["frames"].as_u64(), Some(frames), "{name}: {seen}");
        assert_eq!(
            seen["action_chunk_shape"],
            serde_json::json!([8, 16, state_len]),
            "{name}"
        );
        assert_eq!(
            seen["observation.state_bit_exact_values"].as_u64(),
            Some(frames * state_len),
            "{name}"
        );
        assert_eq!(
            seen["action_bit_exact_values"].as_u64(),
            Some(frames * state_len),
            "{name}"
        );
        assert_eq!(
            seen["touchline_episode_ids"].as_array().map(Vec::len),
            Some(2),
            "{name}"
        );
        assert!(seen["stats_compared"].as_u64().unwrap() >= 10 * 5, "{name}: {seen}");
        if image_source {
            assert_eq!(
                seen["images_equal_to_source"]["observation.images.left_tactile"].as_u64(),
                Some(frames)
            );
        }
        // Every video of the source is a video of the export, re-muxed: each frame as lerobot
        // decodes it equals the source's.
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(source.join("meta/info.json")).unwrap()).unwrap();
        let videos: Vec<&String> = info["features"]
            .as_object()
            .unwrap()
            .iter()
            .filter(|(_, f)| f["dtype"] == "video")
            .map(|(k, _)| k)
            .collect();
        assert!(!videos.is_empty(), "{name}");
        assert_eq!(
            seen["video_keys"].as_array().map(Vec::len),
            Some(videos.len()),
            "{name}: {seen}"
        );
        for key in videos {
            assert_eq!(
                seen["video_frames_equal_to_source"][key].as_u64(),
                Some(frames),
                "{name} {key}: {seen}"
            );
            let notes = report["notes"].to_string();
            assert!(
                notes.contains(&format!("{key}: the recorded av1 stream re-muxed")),
                "{notes}"
            );
        }
    }
}

#[tokio::test]
async fn an_export_goes_back_in_with_the_same_poses_and_is_recognised() {
    let dir = tempfile::tempdir().unwrap();
    let first = support::lerobot_store(&dir.path().join("first")).await;
    let out = dir.path().join("export");
    let snapshot = first.snapshot(None).await.unwrap();
    let options = ExportOptions {
        out: out.clone(),
        ..Default::default()
    };
    let report = export_lerobot(&snapshot, &options, &|_, _| {}).await.unwrap();
    assert_eq!((report.episodes, report.frames), (2, 35));
    assert_eq!(report.robot_type.as_deref(), Some("xense_flare"));

    let second = support::new_store(&dir.path().join("second")).await;
    let ingested = support::ingest(&second, &out).await;
    assert_eq!(ingested.episodes.len(), 2);
    assert!(!ingested.already_present);
    let again = support::ingest(&second, &out).await;
    assert!(again.already_present, "the same export again is recognised: {again:?}");
    let (a, b) = (snapshot.episodes().await.unwrap(), second.snapshot(None).await.unwrap());
    let b_episodes = b.episodes().await.unwrap();
    assert_eq!(a.len(), b_episodes.len());
    for (x, y) in a.iter().zip(&b_episodes) {
        assert_eq!(
            (x.frame_count, &x.task, x.robot_type.as_deref()),
            (y.frame_count, &y.task, y.robot_type.as_deref())
        );
        // The recorded video goes back in as it came out: the same compressed samples.
        assert!(!snapshot.video_streams().is_empty());
        assert_eq!(snapshot.video_streams(), b.video_streams());
        for stream in snapshot.video_streams() {
            let (vx, vy) = (
                snapshot.video_samples(&stream, &x.id).await.unwrap(),
                b.video_samples(&stream, &y.id).await.unwrap(),
            );
            assert_eq!(vx.len(), vy.len(), "{stream}");
            for (p, q) in vx.iter().zip(&vy) {
                assert_eq!(
                    (&p.data, p.frame_index, p.keyframe, &p.sample_entry),
                    (&q.data, q.frame_index, q.keyframe, &q.sample_entry),
                    "{stream}"
                );
            }
        }
        let (fx, fy) = (snapshot.frames(&x.id).await.unwrap(), b.frames(&y.id).await.unwrap());
        for (p, q) in fx.iter().zip(&fy) {
            assert_eq!(
                p.recorded_state, q.recorded_state,
                "recorded vectors go back in bit for bit"
            );
            for (ap, aq) in p.arms.iter().zip(&q.arms) {
                let (tp, tq) = (ap.base_from_ee.unwrap(), aq.base_from_ee.unwrap());
                assert!((tp.translation.vector - tq.translation.vector).norm() < 1e-6);
                assert!(tp.rotation.angle_to(&tq.rotation) < 1e-6);
                assert!((ap.gripper_width - aq.gripper_width).abs() < 1e-6);
            }
        }
    }
}

fn leftovers(parent: &Path) -> Vec<String> {
    std::fs::read_dir(parent)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial") || n.contains("replaced"))
        .collect()
}

#[tokio::test]
async fn exports_refuse_mixed_layouts_existing_outputs_and_empty_selections_leaving_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let store: Store = support::lerobot_store(&dir.path().join("store")).await;
    // A bimanual episode of another layout beside the TacUMI ones.
    let mut txn = store.begin().await.unwrap();
    let shape = touchline_testkit::Shape {
        arms: 2,
        ..touchline_testkit::SMALL
    };
    let other = touchline_testkit::synthetic("bimanual", &shape, 3);
    let other_id = other.episode.id.to_string();
    touchline_testkit::stage(&mut txn, &[other]).await.unwrap();
    txn.commit("another layout").await.unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    let exports = dir.path().join("exports");
    std::fs::create_dir_all(&exports).unwrap();

    let out = exports.join("mixed");
    let options = ExportOptions {
        out: out.clone(),
        ..Default::default()
    };
    let err = export_lerobot(&snapshot, &options, &|_, _| {}).await.unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, ExportError::MixedLayouts { .. }), "{text}");
    assert!(
        text.contains(&other_id) && text.contains("tacumi-"),
        "names both episodes: {text}"
    );
    assert!(!out.exists() && leftovers(&exports).is_empty());

    // The TacUMI episodes alone, by selection.
    let tacumi = ExportOptions {
        selection: Some(EpisodeQuery::parse("arms = 1").unwrap()),
        ..options.clone()
    };
    assert_eq!(
        export_lerobot(&snapshot, &tacumi, &|_, _| {}).await.unwrap().episodes,
        2
    );
    let info = std::fs::read(out.join("meta/info.json")).unwrap();

    // An existing export is refused, and kept as it was.
    let err = export_lerobot(&snapshot, &tacumi, &|_, _| {}).await.unwrap_err();
    assert!(
        matches!(err, ExportError::OutputExists { .. }) && err.to_string().contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(out.join("meta/info.json")).unwrap(), info);
    // --overwrite replaces it, once the new one is complete.
    let one = ExportOptions {
        overwrite: true,
        episodes: vec![snapshot.episodes().await.unwrap()[0].id.to_string()],
        ..tacumi.clone()
    };
    assert_eq!(export_lerobot(&snapshot, &one, &|_, _| {}).await.unwrap().episodes, 1);
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 1);
    assert!(leftovers(&exports).is_empty());

    // --overwrite replaces only an earlier export: not a folder of something else, and never
    // the store or a folder holding it.
    let other = exports.join("notes");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("keep.txt"), "mine").unwrap();
    let onto = ExportOptions {
        out: other.clone(),
        ..one.clone()
    };
    let err = export_lerobot(&snapshot, &onto, &|_, _| {}).await.unwrap_err();
    assert!(matches!(err, ExportError::NotAnExport { .. }), "{err}");
    assert_eq!(std::fs::read_to_string(other.join("keep.txt")).unwrap(), "mine");
    for out in [
        dir.path().join("store"),
        dir.path().to_owned(),
        dir.path().join("store/inside"),
    ] {
        let into = ExportOptions { out, ..one.clone() };
        let err = export_lerobot(&snapshot, &into, &|_, _| {}).await.unwrap_err();
        assert!(matches!(err, ExportError::OutputIsStore { .. }), "{err}");
    }
    assert!(store.verify(None).await.unwrap().problems.is_empty());

    // A selection of nothing names itself.
    let none = ExportOptions {
        out: exports.join("none"),
        selection: Some(EpisodeQuery::parse("jerk_rms > 1e9").unwrap()),
        ..Default::default()
    };
    let err = export_lerobot(&snapshot, &none, &|_, _| {})
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("jerk_rms > 1e9") && err.contains("selects none"), "{err}");
    assert!(!exports.join("none").exists());
}

#[tokio::test]
async fn simulated_slam_umi_and_vr_teleop_episodes_export_and_load_in_lerobot() {
    let Some(python) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let options = touchline_sim::SimulateOptions {
        demos_per_task: 1,
        tasks: vec![touchline_sim::Task::VaseWiping],
        seed: 4,
        ..Default::default()
    };
    let written = touchline_sim::simulate(&dir.path().join("rec"), &options).unwrap();
    let store_dir = dir.path().join("store");
    let store = support::new_store(&store_dir).await;
    for w in &written {
        let replay_buffer = w.path.to_string_lossy().contains(".zarr");
        if replay_buffer || w.system == touchline_store::CollectionSystem::VrTeleop {
            support::ingest(&store, &w.path).await;
        }
    }
    for (system, fps) in [("slam-umi", 60), ("vr-teleop", 30)] {
        let out = dir.path().join(format!("export-{system}"));
        let output = touchline(
            &store_dir,
            &[
                "--json",
                "export",
                "lerobot",
                "--out",
                out.to_str().unwrap(),
                "--system",
                system,
            ],
        );
        let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        assert!(report["episodes"].as_u64().unwrap() >= 1, "{system}: {report}");
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
        // UMI's GoPro clock (59.94 Hz) is LeRobot's integer 60, and the report says so.
        assert_eq!(info["fps"], fps, "{system}");
        if fps == 60 {
            assert!(report["notes"].to_string().contains("59.94"), "{report}");
        }
        let first_name = info["features"]["observation.state"]["names"][0]
            .as_str()
            .unwrap()
            .to_owned();
        assert!(
            first_name.ends_with("tcp.x"),
            "{system}: the poses' layout, not joints: {first_name}"
        );
        let seen = lerobot_check(&python, &out, None, dir.path(), system);
        assert_eq!(seen["frames"], report["frames"], "{system}");
        assert_eq!(seen["action_chunk_shape"][1], 16, "{system}");
        let png_bytes = report["bytes"].as_u64().unwrap();
        encoded_export_matches_the_lossless_one(&python, &store_dir, (&out, png_bytes), system, dir.path());

        // The export reads back (as a LeRobot dataset, so filed as TacUMI unless claimed)
        // with the poses and gripper widths of the first store.
        let again = support::new_store(&dir.path().join(format!("again-{system}"))).await;
        support::ingest(&again, &out).await;
        let (first, second) = (store.snapshot(None).await.unwrap(), again.snapshot(None).await.unwrap());
        let originals: Vec<_> = first
            .episodes()
            .await
            .unwrap()
            .into_iter()
            .filter(|e| e.system.as_str() == system)
            .collect();
        let copies = second.episodes().await.unwrap();
        assert_eq!(originals.len(), copies.len(), "{system}");
        for (x, y) in originals.iter().zip(&copies) {
            assert_eq!(x.frame_count, y.frame_count);
            let (fx, fy) = (
                first.arm_tracks(&x.id).await.unwrap(),
                second.arm_tracks(&y.id).await.unwrap(),
            );
            for (p, q) in fx.iter().zip(&fy) {
                for (a, b) in p.iter().zip(q) {
                    let (ta, tb) = (a.base_from_ee.unwrap(), b.base_from_ee.unwrap());
                    assert!(
                        (ta.translation.vector - tb.translation.vector).norm() < 1e-6,
                        "{system}"
                    );
                    assert!(ta.rotation.angle_to(&tb.rotation) < 1e-6, "{system}");
                    assert!((a.gripper_width - b.gripper_width).abs() < 1e-6, "{system}");
                }
            }
        }
    }
}

/// `--encode av1` of the same selection as the lossless export `png`: every image feature of
/// that one is an AV1 video feature here, which lerobot loads (and whose statistics agree with
/// lerobot's over the decoded frames), and every frame as lerobot decodes it is within 40 dB
/// PSNR of the lossless frame.
fn encoded_export_matches_the_lossless_one(
    python: &Path,
    store: &Path,
    (png, lossless_bytes): (&Path, u64),
    system: &str,
    scratch: &Path,
) {
    let out = scratch.join(format!("export-{system}-av1"));
    let output = touchline(
        store,
        &[
            "--json",
            "export",
            "lerobot",
            "--out",
            out.to_str().unwrap(),
            "--system",
            system,
            "--encode",
            "av1",
        ],
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let features = |root: &Path| -> serde_json::Value {
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(root.join("meta/info.json")).unwrap()).unwrap();
        info["features"].clone()
    };
    let (lossless, encoded) = (features(png), features(&out));
    let images: Vec<&String> = lossless
        .as_object()
        .unwrap()
        .iter()
        .filter(|(_, f)| f["dtype"] == "image")
        .map(|(k, _)| k)
        .collect();
    assert!(!images.is_empty(), "{system}: {lossless}");
    for key in &images {
        assert_eq!(encoded[key.as_str()]["dtype"], "video", "{system} {key}: {encoded}");
        assert_eq!(encoded[key.as_str()]["info"]["video.codec"], "av1", "{system} {key}");
        assert_eq!(
            encoded[key.as_str()]["shape"],
            lossless[key.as_str()]["shape"],
            "{system} {key}"
        );
        assert!(
            report["notes"].to_string().contains(&format!("{key}: encoded as AV1")),
            "{report}"
        );
    }
    let seen = lerobot_check(python, &out, None, scratch, &format!("{system}-av1"));
    assert_eq!(
        seen["video_keys"].as_array().map(Vec::len),
        Some(images.len()),
        "{seen}"
    );
    let checked = scratch.join(format!("psnr-{system}.json"));
    let psnr = python_check(python, "lerobot_psnr.py", &[&out, png], &checked, scratch, system);
    for key in &images {
        let worst = psnr["keys"][key.as_str()]["worst_db"].as_f64().unwrap();
        assert!(worst >= 40.0, "{system} {key}: worst frame {worst:.2} dB: {psnr}");
    }
    let encoded_bytes = report["bytes"].as_u64().unwrap();
    eprintln!("{system}: --encode av1 {encoded_bytes} bytes, png {lossless_bytes} bytes; PSNR {psnr}");
}

/// A store of an earlier layout (tests/fixtures/store_format_v2: no recorded vectors) exports
/// each of its layouts from what it stored, and the report says where the vectors came from.
#[tokio::test]
async fn a_store_of_an_earlier_layout_exports_from_its_poses_and_joints() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    support::copy_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_format_v2/store"),
        &store_dir,
    );
    let store = Store::builder(&store_dir).open().await.unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    let episodes = snapshot.episodes().await.unwrap();
    assert!(episodes.iter().all(|e| e.recorded_state_names.is_none()));
    let mut layouts = Vec::new();
    for e in &episodes {
        let out = dir.path().join(format!("export-{}", e.id));
        let options = ExportOptions {
            out: out.clone(),
            episodes: vec![e.id.to_string()],
            ..Default::default()
        };
        let report = export_lerobot(&snapshot, &options, &|_, _| {}).await.unwrap();
        assert_eq!(report.frames, u64::from(e.frame_count));
        assert!(
            report.notes[0].contains("built from the stored poses/joints"),
            "{:?}",
            report.notes
        );
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
        let names = info["features"]["observation.state"]["names"].clone();
        let len = info["features"]["observation.state"]["shape"][0].as_u64().unwrap();
        assert_eq!(names.as_array().map(|n| n.len() as u64), Some(len));
        layouts.push(names[0].as_str().unwrap().to_owned());
    }
    // The MCAP episode exports its poses, the joint-space ones their joints.
    assert!(layouts.iter().any(|n| n == "tcp.x"), "{layouts:?}");
    assert!(layouts.iter().any(|n| n != "tcp.x"), "{layouts:?}");
}

/// A UMI replay buffer, ingested and exported as one: zarr v2 and a reader that opens it as
/// UMI's ReplayBuffer does (tests/python/umi_export.py) find UMI's arrays with the source's
/// values (positions and widths bit for bit, the JPEG XL frames verbatim); the export goes
/// back in with the same poses; an episode recorded in joint space is refused by name.
#[tokio::test]
async fn a_umi_replay_buffer_exports_as_one_that_zarr_and_umis_reader_open() {
    let dir = tempfile::tempdir().unwrap();
    let source = support::fixtures().join("slam_umi/dataset.zarr.zip");
    let store_dir = dir.path().join("store");
    let store = support::new_store(&store_dir).await;
    support::ingest(&store, &source).await;
    let out = dir.path().join("out.zarr.zip");
    let output = touchline(&store_dir, &["--json", "export", "umi", "--out", out.to_str().unwrap()]);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(
        (report["episodes"].as_u64(), report["frames"].as_u64()),
        (Some(2), Some(21)),
        "{report}"
    );

    if let Some(python) = touchline_testkit::python_with("zarr, numcodecs, imagecodecs", "tests/export.rs umi") {
        let checked = dir.path().join("umi.json");
        let run = Command::new(python)
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/umi_export.py"))
            .arg(&out)
            .arg(&source)
            .arg(&checked)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "umi_export.py: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        let seen: serde_json::Value = serde_json::from_slice(&std::fs::read(&checked).unwrap()).unwrap();
        assert_eq!(seen["episode_ends"], serde_json::json!([12, 21]));
        assert_eq!(seen["compared"]["camera0_rgb"], "pixels equal");
        assert_eq!(seen["compared"]["robot1_eef_pos"], "bit for bit");
    }

    // Back in: the same poses and widths; the same export again is recognised.
    let again = support::new_store(&dir.path().join("again")).await;
    assert_eq!(support::ingest(&again, &out).await.episodes.len(), 2);
    assert!(support::ingest(&again, &out).await.already_present);
    let (first, second) = (store.snapshot(None).await.unwrap(), again.snapshot(None).await.unwrap());
    for (x, y) in first
        .episodes()
        .await
        .unwrap()
        .iter()
        .zip(&second.episodes().await.unwrap())
    {
        let (a, b) = (
            first.arm_tracks(&x.id).await.unwrap(),
            second.arm_tracks(&y.id).await.unwrap(),
        );
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().flatten().zip(b.iter().flatten()) {
            let (tp, tq) = (p.base_from_ee.unwrap(), q.base_from_ee.unwrap());
            assert!((tp.translation.vector - tq.translation.vector).norm() < 1e-6);
            assert!(tp.rotation.angle_to(&tq.rotation) < 1e-6);
            assert_eq!(p.gripper_width, q.gripper_width);
        }
    }

    // Joint-space episodes have no poses for a replay buffer: refused by name, nothing left.
    let old_dir = dir.path().join("old");
    support::copy_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_format_v2/store"),
        &old_dir,
    );
    let old = Store::builder(&old_dir)
        .open()
        .await
        .unwrap()
        .snapshot(None)
        .await
        .unwrap();
    let joints = old
        .episodes()
        .await
        .unwrap()
        .into_iter()
        .find(|e| !e.joint_names.is_empty())
        .unwrap();
    let refused = dir.path().join("joints.zarr.zip");
    let options = ExportOptions {
        out: refused.clone(),
        episodes: vec![joints.id.to_string()],
        ..Default::default()
    };
    let err = export_umi(&old, &options, &|_, _| {}).await.unwrap_err().to_string();
    assert!(err.contains(joints.id.as_str()) && err.contains("joint space"), "{err}");
    assert!(!refused.exists() && leftovers(dir.path()).is_empty());
}

/// POSTs `body` to `/v1/exports` with `token`: the status and the answer's JSON.
async fn ask_export(server: &support::Server, token: &str, body: serde_json::Value) -> (u16, serde_json::Value) {
    let response = reqwest::Client::new()
        .post(server.url("/v1/exports"))
        .bearer_auth(token)
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or_default())
}

/// Polls the export until `state` (at most `seconds`).
async fn wait_export(server: &support::Server, token: &str, id: &str, state: &str, seconds: u64) -> serde_json::Value {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(seconds);
    loop {
        let row = server.get_json(&format!("/v1/exports/{id}"), token).await;
        if row["state"] == state || std::time::Instant::now() > deadline {
            assert_eq!(row["state"], state, "export {id} did not become {state}: {row}");
            return row;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}

/// `GET /v1/exports/{id}/dataset.tar` with `token`.
async fn download(server: &support::Server, token: &str, id: &str) -> reqwest::Response {
    reqwest::Client::new()
        .get(server.url(&format!("/v1/exports/{id}/dataset.tar")))
        .bearer_auth(token)
        .send()
        .await
        .unwrap()
}

/// A store holding the LeRobot v3.0 fixture, in `dir/store`.
async fn fixture_store(dir: &Path) -> Store {
    let store = support::new_store(&dir.join("store")).await;
    support::ingest(&store, &support::fixtures().join("lerobot/v30")).await;
    store
}

/// `POST /v1/exports` answers at once what it cannot export: an expression that does not
/// parse or selects nothing (422 naming it), LeRobot options for UMI (422), unknown fields
/// (400), no token (401), a selection past `export_max_episodes` (422), exports past
/// `export_max_pending` (429); a queued export's dataset is not ready (409).
#[tokio::test]
async fn export_requests_that_cannot_be_served_are_refused_at_once() {
    for kind in support::database_kinds() {
        refused_at_once(kind).await;
    }
}

async fn refused_at_once(kind: &str) {
    let dir = tempfile::tempdir().unwrap();
    let store = fixture_store(dir.path()).await;
    let config = touchline_api::ServiceConfig {
        export_runners: 0,
        export_max_episodes: 1,
        export_max_pending: 3,
        ..Default::default()
    };
    let (_, server) = support::serve_fresh(&store, dir.path(), kind, config).await;
    let reader = server.tokens.reader.clone();
    let refused = |body: serde_json::Value| {
        let (server, reader) = (&server, &reader);
        async move { ask_export(server, reader, body).await }
    };
    let (status, body) = refused(serde_json::json!({"format": "lerobot", "where": "valid and ("})).await;
    assert_eq!(status, 422, "{body}");
    assert!(body["error"].as_str().unwrap().starts_with("where: "), "{body}");
    let (status, body) = refused(serde_json::json!({"format": "lerobot", "where": "frame_count > 100000"})).await;
    assert_eq!(status, 422, "{body}");
    assert!(
        body["error"].as_str().unwrap().contains("frame_count > 100000"),
        "{body}"
    );
    let (status, body) = refused(serde_json::json!({"format": "umi", "encode": "av1"})).await;
    assert_eq!(status, 422, "{body}");
    let (status, _) = refused(serde_json::json!({"format": "lerobot", "colour": "red"})).await;
    assert_eq!(status, 400);
    let (status, _) = ask_export(&server, "not-a-token", serde_json::json!({"format": "lerobot"})).await;
    assert_eq!(status, 401);
    let (status, body) = refused(serde_json::json!({"format": "lerobot"})).await;
    assert_eq!(status, 422, "{body}");
    assert!(
        body["error"]
            .as_str()
            .unwrap()
            .contains("at most 1 (export_max_episodes)"),
        "{body}"
    );
    let first = store.snapshot(None).await.unwrap().episodes().await.unwrap()[0]
        .id
        .to_string();
    let one = serde_json::json!({"format": "lerobot", "episodes": [first]});
    // Eight requests at once against a bound of three waiting: three are queued, whatever
    // the order they reach the database in.
    let answers = futures::future::join_all((0..8).map(|_| refused(one.clone()))).await;
    let queued: Vec<&serde_json::Value> = answers.iter().filter(|(s, _)| *s == 202).map(|(_, b)| b).collect();
    assert_eq!(queued.len(), 3, "{answers:?}");
    for (status, body) in answers.iter().filter(|(s, _)| *s != 202) {
        assert_eq!(*status, 429, "{body}");
        assert!(
            body["error"].as_str().unwrap().starts_with("3 exports are waiting"),
            "{body}"
        );
    }
    let queued = queued[0];
    assert_eq!(queued["state"], "queued", "{queued}");
    let early = download(&server, &reader, queued["id"].as_str().unwrap()).await;
    assert_eq!(early.status(), 409);
    server.stop().await;
}

/// A queued export is written by the server's runner, downloads as a tar that unpacks to a
/// dataset the real lerobot loads with the source's values bit for bit and the same files as
/// `touchline export lerobot`; once its time is up its files are gone (410).
#[tokio::test]
async fn the_service_exports_a_selection_as_a_tar_that_lerobot_loads_then_removes_it() {
    let Some(python) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let source = support::fixtures().join("lerobot/v30");
    let store = fixture_store(dir.path()).await;
    // Long enough for the download below on a loaded machine; the expiry is waited for.
    let config = touchline_api::ServiceConfig {
        export_keep_s: 8,
        ..Default::default()
    };
    let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", config).await;
    let reader = server.tokens.reader.clone();
    let (status, queued) = ask_export(&server, &reader, serde_json::json!({"format": "lerobot"})).await;
    assert_eq!(status, 202, "{queued}");
    let id = queued["id"].as_str().unwrap().to_owned();
    assert_eq!(queued["episodes"], 2, "{queued}");
    let version = queued["version"].as_i64().unwrap();
    assert_eq!(version, store.latest_version().await.unwrap() as i64);
    let done = wait_export(&server, &reader, &id, "succeeded", 120).await;
    assert_eq!(done["download"], format!("/v1/exports/{id}/dataset.tar"), "{done}");
    assert_eq!(done["report"]["episodes"], 2, "{done}");
    assert!(
        done["report"].get("out").is_none(),
        "the server's paths stay on the server: {done}"
    );
    assert!(
        done["bytes"].as_i64().unwrap() > 0 && done["expires_ms"].as_i64().is_some(),
        "{done}"
    );
    let listed = server.get_json("/v1/exports", &reader).await;
    assert_eq!(listed[0]["id"], id.as_str(), "{listed}");

    let response = download(&server, &reader, &id).await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/x-tar");
    let tar_bytes = response.bytes().await.unwrap();
    let unpacked = dir.path().join("downloaded");
    tar::Archive::new(tar_bytes.as_ref()).unpack(&unpacked).unwrap();
    let dataset = unpacked.join(format!("touchline-v{version}-{}", &id[..8]));
    assert!(dataset.join("meta/info.json").is_file(), "{}", dataset.display());

    // The same files as the CLI's export of the same selection.
    let cli = dir.path().join("cli-export");
    let options = ExportOptions {
        out: cli.clone(),
        ..Default::default()
    };
    export_lerobot(&store.snapshot(None).await.unwrap(), &options, &|_, _| {})
        .await
        .unwrap();
    let files = |root: &Path| {
        let mut out: Vec<String> = walk(root)
            .into_iter()
            .map(|p| p.strip_prefix(root).unwrap().display().to_string())
            .collect();
        out.sort();
        out
    };
    assert_eq!(files(&dataset), files(&cli));
    for file in files(&cli)
        .iter()
        .filter(|f| f.starts_with("data/") || f.starts_with("videos/"))
    {
        assert_eq!(
            std::fs::read(dataset.join(file)).unwrap(),
            std::fs::read(cli.join(file)).unwrap(),
            "{file}"
        );
    }
    let seen = lerobot_check(&python, &dataset, Some(&source), dir.path(), "service export");
    let frames = source_frames(&source);
    assert_eq!(
        seen["observation.state_bit_exact_values"].as_u64(),
        Some(frames * 10),
        "{seen}"
    );

    // Its time is up: the files go, the download is refused as gone.
    let expired = wait_export(&server, &reader, &id, "expired", 30).await;
    assert!(expired["download"].is_null(), "{expired}");
    assert_eq!(download(&server, &reader, &id).await.status(), 410);
    assert!(!dir.path().join("service/exports").join(&id).exists());
    server.stop().await;
}

/// A store in a bucket: the runner puts the export's tar beside the store (`_exports/<id>.tar`,
/// named by `location`) and leaves nothing on the server's disk; `dataset.tar` streams it
/// from the bucket.
#[tokio::test]
async fn an_export_of_a_store_in_a_bucket_goes_beside_it_and_downloads_from_there() {
    let Some(s3) = support::s3::server("an_export_of_a_store_in_a_bucket_goes_beside_it_and_downloads_from_there")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let location = s3.fresh_location();
    let store = Store::builder(&location)
        .with_s3(s3.settings())
        .init_if_missing()
        .open()
        .await
        .unwrap();
    support::ingest(&store, &support::fixtures().join("lerobot/v30")).await;
    let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
    // Through touchline-client, as a lab's script would.
    let client = server.client(&server.tokens.reader);
    let request = touchline_client::ExportRequest {
        format: touchline_client::ExportFormat::Lerobot,
        version: None,
        selection: Some("valid".into()),
        systems: Vec::new(),
        tasks: Vec::new(),
        episodes: Vec::new(),
        image_size: touchline_client::ExportImageSize::Original,
        encode: touchline_client::ExportEncode::Png,
    };
    let queued = client.create_export(&request).await.unwrap();
    let id = queued.id.clone();
    let done = client
        .wait_export(&id, std::time::Duration::from_secs(120))
        .await
        .unwrap();
    assert_eq!(done.state, touchline_client::ExportState::Succeeded, "{done:?}");
    let expected = format!("{}/_exports/{id}.tar", location.display().trim_end_matches('/'));
    assert_eq!(done.location.as_deref(), Some(expected.as_str()), "{done:?}");
    assert!(
        !dir.path().join("service/exports").join(&id).exists(),
        "the local copy is removed"
    );
    let tar_path = dir.path().join("dataset.tar");
    let written = client.download_export(&id, &tar_path).await.unwrap();
    assert_eq!(Some(written as i64), done.bytes, "{done:?}");
    let unpacked = dir.path().join("downloaded");
    tar::Archive::new(std::fs::File::open(&tar_path).unwrap())
        .unpack(&unpacked)
        .unwrap();
    let version = done.version;
    let info: serde_json::Value = serde_json::from_slice(
        &std::fs::read(unpacked.join(format!("touchline-v{version}-{}/meta/info.json", &id[..8]))).unwrap(),
    )
    .unwrap();
    assert_eq!(info["total_episodes"], 2, "{info}");
    server.stop().await;
}

/// Every file under `root`.
fn walk(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(root).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out
}

/// Busy frames (the testkit's sawtooth pixels, about 33 dB at quantizer 60 alone) exported
/// with `--encode av1`: the per-frame check encodes the pairs that fall short again, and every
/// frame as lerobot decodes it reaches 40 dB against the same frame of the PNG export.
#[tokio::test]
async fn an_av1_export_of_busy_frames_reaches_40_db_in_every_frame_as_lerobot_decodes_it() {
    let Some(python) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let store = support::new_store(&dir.path().join("store")).await;
    let shape = touchline_testkit::Shape {
        frames: 24,
        image_side: 32,
        ..touchline_testkit::SMALL
    };
    // Seeds 0 and 3: the same collection system, so one layout.
    let episodes = [
        touchline_testkit::synthetic("busy-a", &shape, 0),
        touchline_testkit::synthetic("busy-b", &shape, 3),
    ];
    let mut txn = store.begin().await.unwrap();
    touchline_testkit::stage(&mut txn, &episodes).await.unwrap();
    txn.commit("busy frames").await.unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    let export = |name: &str, encode| ExportOptions {
        out: dir.path().join(name),
        encode,
        ..Default::default()
    };
    let png = export("png", touchline_export::Encode::Png);
    export_lerobot(&snapshot, &png, &|_, _| {}).await.unwrap();
    let av1 = export("av1", touchline_export::Encode::Av1);
    let report = export_lerobot(&snapshot, &av1, &|_, _| {}).await.unwrap();
    let keys = ["observation.images.wrist_cam", "observation.images.left_tactile"];
    for key in keys {
        let note = report
            .notes
            .iter()
            .find(|n| n.starts_with(&format!("{key}: encoded as AV1")))
            .unwrap_or_else(|| panic!("{key}: {:?}", report.notes));
        assert!(
            note.contains("every frame at least 40 dB PSNR") && note.contains("encoded again, down to quantizer"),
            "{note}"
        );
    }
    let checked = dir.path().join("psnr-busy.json");
    let psnr = python_check(
        &python,
        "lerobot_psnr.py",
        &[&av1.out, &png.out],
        &checked,
        dir.path(),
        "busy",
    );
    for key in keys {
        assert_eq!(psnr["keys"][key]["frames"], 48, "{psnr}");
        let worst = psnr["keys"][key]["worst_db"].as_f64().unwrap();
        assert!(worst >= 40.0, "{key}: worst frame {worst:.2} dB: {psnr}");
    }
    eprintln!("busy frames: {:?}; PSNR as lerobot decodes {psnr}", report.notes);
}
