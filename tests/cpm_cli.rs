//! `touchline train cpm` and `touchline score` as a user runs them: from a local store, and
//! from a live service through the Rust client (batches streamed over HTTP).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::path::Path;
use std::process::Command;

use touchline_store::arrow::array::AsArray;
use touchline_store::{Store, TableName};

/// A model and batches small enough for a few steps in a debug build.
const TINY: &str = r#"
epochs = 1
steps_per_epoch = 4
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

fn touchline(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_touchline"))
        .args(args)
        .output()
        .unwrap()
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn train_from_the_store_then_score_into_a_new_version() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    let before = store.snapshot(None).await.unwrap().version();
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).unwrap();
    let run = dir.path().join("run");
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let out = touchline(&[
        "--store",
        &s(&store_dir),
        "train",
        "cpm",
        "--config",
        &s(&config),
        "--out",
        &s(&run),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines = metrics(&run);
    assert_eq!(lines.iter().filter(|m| m["kind"] == "train").count(), 4);
    assert!(lines.iter().all(|m| m["loss"].as_f64().unwrap().is_finite()));
    // Checkpoints every 2 steps and at the end.
    for step in ["step-00000002", "step-00000004"] {
        assert!(run.join("checkpoints").join(step).join("model.bpk").is_file(), "{step}");
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoints/step-00000004/checkpoint.json")).unwrap()).unwrap();
    assert_eq!(meta["store_version"], before);
    assert_eq!(meta["config"]["cpm"]["horizon"], 8);
    assert!(meta["normalizer"]["scale"].is_array(), "{}", meta["normalizer"]);

    let checkpoint = run.join("checkpoints/step-00000004");
    let out = touchline(&[
        "--store",
        &s(&store_dir),
        "--json",
        "score",
        "--checkpoint",
        &s(&checkpoint),
        "--window",
        "2",
        "--hz",
        "15",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["version"], before + 1);
    assert_eq!(report["steps"], serde_json::json!([-2, -1, 0, 1, 2]));
    assert_eq!(report["hz"], 15.0);
    // The scores table: one row per frame of both episodes, five scores each, NaN only
    // where the neighbour is outside the episode.
    let store = Store::builder(&store_dir).open().await.unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    let batches = snapshot.scan_table(&TableName::Scores).await.unwrap();
    let rows: usize = batches.iter().map(|b| b.num_rows()).sum();
    assert_eq!(rows, 35);
    assert_eq!(report["rows"], 35);
    for batch in &batches {
        let scores = batch.column_by_name("scores").unwrap().as_list::<i32>();
        let frames = batch
            .column_by_name("frame_index")
            .unwrap()
            .as_primitive::<touchline_store::arrow::datatypes::UInt32Type>();
        for row in 0..batch.num_rows() {
            let values = scores.value(row);
            let values = values.as_primitive::<touchline_store::arrow::datatypes::Float32Type>();
            assert_eq!(values.len(), 5);
            assert!(values.value(2).is_finite() && values.value(2).abs() <= 1.0 + 1e-5);
            if frames.value(row) >= 4 {
                assert!(
                    values.value(0).is_finite(),
                    "frame {} has a neighbour 4 frames back",
                    frames.value(row)
                );
            } else {
                assert!(values.value(0).is_nan());
            }
        }
    }
    // `touchline viz --checkpoint` scores in memory: every frame's own score in the recording,
    // the same count as the stored scores give, and no new version.
    let rrd = dir.path().join("scored.rrd");
    let latest = store.latest_version().await.unwrap();
    let (store_arg, rrd_arg, checkpoint_arg) = (s(&store_dir), s(&rrd), s(&checkpoint));
    let scored = ["--checkpoint", checkpoint_arg.as_str(), "--window", "2", "--hz", "15"];
    for (args, what) in [(&scored[..], "checkpoint"), (&[][..], "stored")] {
        let mut argv = vec!["--store", store_arg.as_str(), "--json", "viz", "-o", rrd_arg.as_str()];
        argv.extend(args.iter().copied());
        let out = touchline(&argv);
        assert!(out.status.success(), "{what}: {}", String::from_utf8_lossy(&out.stderr));
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(summary["summary"]["scores"], 35, "{what}: {summary}");
        assert!(std::fs::metadata(&rrd).unwrap().len() > 1000);
    }
    assert_eq!(store.latest_version().await.unwrap(), latest, "viz committed nothing");
    // The version before the scores is unchanged (nothing committed is lost).
    let old = store
        .snapshot(Some(before))
        .await
        .unwrap()
        .scan_table(&TableName::Scores)
        .await
        .unwrap();
    assert_eq!(old.iter().map(|b| b.num_rows()).sum::<usize>(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn train_streams_batches_from_the_service() {
    let dir = tempfile::tempdir().unwrap();
    let store = support::lerobot_store(&dir.path().join("store")).await;
    let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).unwrap();
    let run = dir.path().join("run");
    let (base, token) = (server.base.clone(), server.tokens.reader.clone());
    let (config_s, run_s) = (config.to_str().unwrap().to_owned(), run.to_str().unwrap().to_owned());
    let out = tokio::task::spawn_blocking(move || {
        touchline(&[
            "train", "cpm", "--server", &base, "--token", &token, "--config", &config_s, "--out", &run_s, "--steps",
            "3",
        ])
    })
    .await
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(metrics(&run).iter().filter(|m| m["kind"] == "train").count(), 3);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoints/step-00000003/checkpoint.json")).unwrap()).unwrap();
    // Stopped inside the epoch: the cursor says where the stream resumes.
    assert_eq!(
        (meta["state"]["epoch"].as_u64(), meta["state"]["batch"].as_u64()),
        (Some(0), Some(3))
    );
    assert_eq!(meta["store_version"], store.snapshot(None).await.unwrap().version());
    // The lineage of a run over HTTP: the server, its version and the episodes it sampled.
    let mut ids: Vec<String> = store
        .snapshot(None)
        .await
        .unwrap()
        .episodes()
        .await
        .unwrap()
        .iter()
        .map(|e| e.id.to_string())
        .collect();
    ids.sort();
    assert_eq!(meta["lineage"]["store"], server.base.as_str(), "{meta}");
    assert_eq!(meta["lineage"]["version"], meta["store_version"]);
    assert_eq!(meta["lineage"]["episodes"], serde_json::json!(ids));
    // A wrong token is refused with the service's reason, not a panic.
    let (base, run_s) = (
        server.base.clone(),
        dir.path().join("run2").to_str().unwrap().to_owned(),
    );
    let config_s = config.to_str().unwrap().to_owned();
    let out = tokio::task::spawn_blocking(move || {
        touchline(&[
            "train",
            "cpm",
            "--server",
            &base,
            "--token",
            "not-a-token",
            "--config",
            &config_s,
            "--out",
            &run_s,
        ])
    })
    .await
    .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("401") || stderr.contains("token"), "{stderr}");
    server.stop().await;
}

/// The validation split travels in the spec (`episodes.holdout`): training from the service
/// holds out the same episodes as training from the store, so the two runs, same seed, see
/// the same batches and report the same validation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_and_the_store_hold_out_the_same_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
    let config = dir.path().join("split.toml");
    std::fs::write(
        &config,
        TINY.replace("validation_fraction = 0.0", "validation_fraction = 0.5"),
    )
    .unwrap();
    let (base, token) = (server.base.clone(), server.tokens.reader.clone());
    let paths = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    let (config_s, remote, local, store_s) = (
        config.to_str().unwrap().to_owned(),
        paths("remote"),
        paths("local"),
        store_dir.to_str().unwrap().to_owned(),
    );
    let (remote_out, local_out) = tokio::task::spawn_blocking(move || {
        (
            touchline(&[
                "train", "cpm", "--server", &base, "--token", &token, "--config", &config_s, "--out", &remote,
            ]),
            touchline(&[
                "--store", &store_s, "train", "cpm", "--config", &config_s, "--out", &local,
            ]),
        )
    })
    .await
    .unwrap();
    for out in [&remote_out, &local_out] {
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let validation = |run: &str| -> serde_json::Value {
        let lines = metrics(&dir.path().join(run));
        let found: Vec<_> = lines.into_iter().filter(|m| m["kind"] == "validation").collect();
        assert_eq!(found.len(), 1, "one epoch, one validation: {found:?}");
        found[0].clone()
    };
    let (remote, local) = (validation("remote"), validation("local"));
    assert!(remote["loss"].as_f64().is_some_and(f64::is_finite), "{remote}");
    assert_eq!(remote["loss"], local["loss"], "{remote}\n{local}");
    assert!(remote["accuracy_o_to_a"].as_f64().is_some(), "{remote}");
    assert_eq!(remote["accuracy_o_to_a"], local["accuracy_o_to_a"]);
    // The held-out side is not trained on: the checkpoints name the training side.
    let spec = |run: &str| -> serde_json::Value {
        let checkpoints = dir.path().join(run).join("checkpoints");
        let mut steps: Vec<_> = std::fs::read_dir(&checkpoints)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        steps.sort();
        let meta = std::fs::read(steps.last().unwrap().join("checkpoint.json")).unwrap();
        serde_json::from_slice::<serde_json::Value>(&meta).unwrap()["config"]["spec"]["episodes"]["holdout"].clone()
    };
    assert_eq!(spec("remote"), serde_json::json!({"fraction": 0.5, "part": "train"}));
    assert_eq!(spec("local"), spec("remote"));
    server.stop().await;
}

/// The `scores` rows of `episode` in the latest version, frame by frame.
async fn scores_of(store: &Store, episode: &str) -> Vec<Vec<f32>> {
    let snapshot = store.snapshot(None).await.unwrap();
    let mut rows = Vec::new();
    for batch in snapshot.scan_table(&TableName::Scores).await.unwrap() {
        let ids = batch.column_by_name("episode_id").unwrap().as_string::<i32>();
        let scores = batch.column_by_name("scores").unwrap().as_list::<i32>();
        for row in 0..batch.num_rows() {
            if ids.value(row) == episode {
                let v = scores.value(row);
                rows.push(
                    v.as_primitive::<touchline_store::arrow::datatypes::Float32Type>()
                        .values()
                        .to_vec(),
                );
            }
        }
    }
    rows
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_normaliser_for_the_run_validation_and_scores() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    let config = dir.path().join("tiny.toml");
    std::fs::write(
        &config,
        TINY.replace("validation_fraction = 0.0", "validation_fraction = 0.5"),
    )
    .unwrap();
    let run = dir.path().join("run");
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let out = touchline(&[
        "--store",
        &s(&store_dir),
        "train",
        "cpm",
        "--config",
        &s(&config),
        "--out",
        &s(&run),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("validation: loss"), "validation ran: {stderr}");
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    let checkpoint = run.join("checkpoints").join(latest.trim());
    let meta: touchline_train::CheckpointMeta =
        serde_json::from_slice(&std::fs::read(checkpoint.join("checkpoint.json")).unwrap()).unwrap();
    let fitted = meta.normalizer.clone().unwrap();
    // The run's spec carries the parameters fitted on the training split.
    assert_eq!(
        meta.config.spec.normalizer,
        touchline_transforms::NormalizerSpec::Fitted(fitted.clone())
    );
    // The noise ramp is the run's: noise.epochs = epochs.
    assert_eq!(meta.config.spec.noise.epochs, meta.config.epochs);

    // Validation batches (the held-out side of the checkpoint's spec) carry the checkpoint's
    // normaliser and invert with it to the raw relative chunk.
    let mut validation = meta.config.spec.clone();
    validation.episodes.holdout = Some(touchline_transforms::Holdout {
        fraction: 0.5,
        part: touchline_transforms::SplitPart::Validation,
    });
    let snapshot = store.snapshot(None).await.unwrap();
    let sampler = touchline_transforms::PairSampler::new(snapshot.clone(), validation.clone())
        .await
        .unwrap();
    assert_eq!(sampler.normalizer(), &fitted);
    let held_out = sampler.episode_ids();
    assert_eq!(held_out.len(), 1);
    let plan = sampler.plan(0).unwrap();
    let batch = sampler.batch(&plan, 0..plan.samples.len().min(8)).await.unwrap();
    let tracks = snapshot.arm_tracks(&held_out[0]).await.unwrap();
    let frames = batch
        .column_by_name("frame_index")
        .unwrap()
        .as_primitive::<touchline_store::arrow::datatypes::UInt32Type>();
    let actions = batch.column_by_name("action").unwrap().as_fixed_size_list();
    for row in 0..batch.num_rows() {
        let a = actions.value(row);
        let mut raw = a
            .as_primitive::<touchline_store::arrow::datatypes::Float32Type>()
            .values()
            .to_vec();
        fitted.invert(&mut raw);
        let want =
            touchline_transforms::relative_chunk(&tracks, frames.value(row) as usize, &validation.chunk).unwrap();
        for (got, want) in raw.iter().zip(&want.values) {
            assert!((got - want).abs() < 1e-5, "row {row}: {got} vs {want}");
        }
    }

    // `score --episodes A` and `score` of every episode give A the same scores.
    let episode = held_out[0].as_str().to_owned();
    let score = |extra: &[&str]| {
        let mut argv = vec![
            "--store",
            store_dir.to_str().unwrap(),
            "score",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
        ];
        argv.extend_from_slice(extra);
        let out = touchline(&argv);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    score(&["--episodes", &episode]);
    let alone = scores_of(&store, &episode).await;
    score(&[]);
    let beside = scores_of(&store, &episode).await;
    assert!(!alone.is_empty());
    let same = alone
        .iter()
        .zip(&beside)
        .all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert!(
        same && alone.len() == beside.len(),
        "alone {alone:?}\nbeside {beside:?}"
    );
}
