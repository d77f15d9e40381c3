//! One CPM, one action space: fitted normaliser parameters travel unchanged (the same batches
//! whichever episodes are selected beside each other, from the service as from the sampler),
//! a base policy's LeRobot statistics become the batches' normaliser, dual-arm joint actions
//! are the fork's 14 values, flow-matching noise follows pi0's distribution of `t`, and
//! scores are taken on each episode's own clock.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::prelude::*;
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_store::arrow::array::{AsArray, RecordBatch};
use touchline_store::arrow::datatypes::{Float32Type, Int32Type};
use touchline_store::{CollectionSystem, EpisodeId, Store, TableName};
use touchline_transforms::{
    ActionSpace, ChunkSpec, EpisodeFilter, EpochPlan, FittedNormalizer, LerobotMode, NoiseMode, NoiseSpec,
    NormalizerSpec, PairSampler, PairSpec, absolute_state,
};

fn base_spec() -> PairSpec {
    PairSpec {
        seed: 3,
        chunk: ChunkSpec {
            horizon: 8,
            ..ChunkSpec::default()
        },
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..EpisodeFilter::default()
        },
        image_side: Some(16),
        batch_size: 8,
        group_size: 4,
        min_dt: 2,
        max_dt: 6,
        noise: NoiseSpec {
            max_fraction: 0.5,
            epochs: 0,
            ..NoiseSpec::default()
        },
        ..PairSpec::default()
    }
}

fn values(batch: &RecordBatch, column: &str, row: usize) -> Vec<f32> {
    batch
        .column_by_name(column)
        .unwrap_or_else(|| panic!("no column {column}"))
        .as_fixed_size_list()
        .value(row)
        .as_primitive::<Float32Type>()
        .values()
        .to_vec()
}

/// Every frame of the sampler's `episode`-th episode, as one batch.
async fn every_frame(sampler: &PairSampler, episode: u32, frames: u32) -> RecordBatch {
    let plan = EpochPlan::every_frame(episode, frames);
    sampler.batch(&plan, 0..frames as usize).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fitted_parameters_give_the_same_batches_whatever_the_selection_and_wherever_drawn() {
    let dir = tempfile::tempdir().unwrap();
    let store = support::lerobot_store(&dir.path().join("store")).await;
    let snapshot = store.snapshot(None).await.unwrap();
    let records = snapshot.episodes().await.unwrap();
    let base = base_spec();
    let both = PairSampler::new(snapshot.clone(), base.clone()).await.unwrap();
    let ids = both.episode_ids();
    assert_eq!(ids.len(), 2);
    let fitted = both.normalizer().clone();
    let only = |spec: &PairSpec| PairSpec {
        episodes: EpisodeFilter {
            ids: vec![ids[0].clone()],
            ..spec.episodes.clone()
        },
        ..spec.clone()
    };
    // A mode is fitted on whatever is selected: one episode alone gets other parameters
    // (what made a checkpoint's scores move with the episodes scored beside them).
    let mean_std = PairSpec {
        normalizer: NormalizerSpec::Kind(touchline_transforms::Normalizer::MeanStd),
        ..base.clone()
    };
    let refit = PairSampler::new(snapshot.clone(), only(&mean_std)).await.unwrap();
    let together = PairSampler::new(snapshot.clone(), mean_std).await.unwrap();
    assert_ne!(refit.normalizer().offset, together.normalizer().offset);

    // Fitted parameters are used as given.
    let given = PairSpec {
        normalizer: NormalizerSpec::Fitted(fitted.clone()),
        ..base.clone()
    };
    let alone = PairSampler::new(snapshot.clone(), only(&given)).await.unwrap();
    let beside = PairSampler::new(snapshot.clone(), given.clone()).await.unwrap();
    assert_eq!(alone.normalizer(), &fitted);
    let frames = records.iter().find(|e| e.id == ids[0]).unwrap().frame_count;
    let (a, b) = (
        every_frame(&alone, 0, frames).await,
        every_frame(&beside, 0, frames).await,
    );
    for row in 0..frames as usize {
        assert_eq!(values(&a, "action", row), values(&b, "action", row), "frame {row}");
    }
    let meta: FittedNormalizer = serde_json::from_str(&a.schema().metadata()["touchline.normalizer"]).unwrap();
    assert_eq!(meta, fitted);

    // The service draws the same bytes from a spec that carries the parameters.
    let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
    let request = touchline_api::BatchRequest {
        spec: given.clone(),
        cursor: touchline_api::Cursor {
            version: Some(snapshot.version()),
            ..Default::default()
        },
    };
    let client = server.client(&server.tokens.reader);
    let response = client.batch_bytes(&request).await.unwrap();
    assert_eq!(response.status(), 200);
    let served = response.bytes().await.unwrap().to_vec();
    let mut direct = Vec::new();
    touchline_transforms::draw_pairs(
        snapshot.clone(),
        given.clone(),
        &touchline_transforms::DrawOptions::default(),
        Some(&mut direct),
    )
    .await
    .unwrap();
    assert!(
        served == direct,
        "served {} bytes, the sampler {}",
        served.len(),
        direct.len()
    );

    // Parameters that do not fit the action are refused, locally and by the service.
    let short = FittedNormalizer {
        scale: vec![1.0; 3],
        offset: vec![0.0; 3],
        ..fitted.clone()
    };
    let wrong = PairSpec {
        normalizer: NormalizerSpec::Fitted(short),
        ..base.clone()
    };
    let error = PairSampler::new(snapshot.clone(), wrong.clone())
        .await
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("10 values per action step") && error.contains("3 scale"),
        "{error}"
    );
    let request = touchline_api::BatchRequest { spec: wrong, ..request };
    let error = client.batch_bytes(&request).await.unwrap_err().to_string();
    assert!(
        error.contains("422") && error.contains("10 values per action step"),
        "{error}"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policys_lerobot_statistics_normalise_absolute_end_effector_actions() {
    let dir = tempfile::tempdir().unwrap();
    let store = support::lerobot_store(&dir.path().join("store")).await;
    let snapshot = store.snapshot(None).await.unwrap();
    // The fixture's own meta/stats.json, written by lerobot: `action` is the fork's TacUMI
    // action, the absolute TCP pose and gripper (10 values).
    let stats = support::fixtures().join("lerobot/v30/meta/stats.json");
    let text = std::fs::read_to_string(&stats).unwrap();
    let policy = FittedNormalizer::from_lerobot_stats(&text, "stats.json", "action", LerobotMode::MinMax).unwrap();
    assert_eq!(policy.dim(), 10);
    let spec = PairSpec {
        action_space: ActionSpace::EeAbsolute,
        normalizer: NormalizerSpec::Fitted(policy.clone()),
        noise: NoiseSpec {
            mode: NoiseMode::None,
            ..NoiseSpec::default()
        },
        ..base_spec()
    };
    let sampler = PairSampler::new(snapshot.clone(), spec.clone()).await.unwrap();
    assert_eq!(sampler.normalizer(), &policy);
    let id = sampler.episode_ids()[0].clone();
    let tracks = snapshot.arm_tracks(&id).await.unwrap();
    let batch = every_frame(&sampler, 0, tracks.len() as u32).await;
    for t in [0usize, 5, tracks.len() - 1] {
        let mut raw = values(&batch, "action", t);
        policy.invert(&mut raw);
        // Step 0 of an absolute chunk is the pose at t; the last frame pads with itself.
        let want = absolute_state(&tracks[t], spec.chunk.rotation).unwrap();
        for (got, want) in raw[..10].iter().zip(&want) {
            assert!((got - want).abs() < 1e-4, "frame {t}: {got} vs {want}");
        }
    }
}

/// The fork's bi_arx5 generator's analytic state (bench/lerobot_bi_arx5.py): 6 joints and a
/// gripper per arm.
fn bi_arx5_state(e: usize, k: usize) -> Vec<f32> {
    let t = k as f64 / 30.0;
    let mut out = Vec::new();
    for a in 0..2 {
        for j in 1..=6 {
            let j = j as f64;
            out.push((0.1 * j + 0.05 * a as f64 + 0.2 * (t + 0.3 * j).sin() + 0.01 * e as f64) as f32);
        }
        out.push((0.02 + 0.01 * a as f64 + 0.005 * (2.0 * t).sin()) as f32);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bi_arx5_joint_actions_are_the_forks_14_values_with_the_grippers() {
    let dir = tempfile::tempdir().unwrap();
    let store = support::new_store(&dir.path().join("store")).await;
    let report = ingest_path(
        &store,
        &support::fixtures().join("lerobot_bi_arx5"),
        None,
        &IngestConfig::default(),
        &NoProgress,
    )
    .await
    .unwrap();
    // Recorded by hand guiding in TEACH_MODE (the fork's `mock_teleop`): kinesthetic, not VR.
    assert_eq!(report.system, CollectionSystem::Kinesthetic);
    let snapshot = store.snapshot(None).await.unwrap();
    let spec = PairSpec {
        action_space: ActionSpace::Joints,
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::Kinesthetic],
            ..EpisodeFilter::default()
        },
        force_fields: false,
        chunk: ChunkSpec {
            horizon: 4,
            ..ChunkSpec::default()
        },
        noise: NoiseSpec {
            mode: NoiseMode::None,
            ..NoiseSpec::default()
        },
        ..base_spec()
    };
    let sampler = PairSampler::new(snapshot.clone(), spec).await.unwrap();
    let layout = sampler.layout();
    assert_eq!(layout.action_dim, 14);
    let mut names: Vec<String> = Vec::new();
    for side in ["left", "right"] {
        names.extend((1..=6).map(|j| format!("{side}_joint_{j}")));
        names.push(format!("{side}_gripper"));
    }
    assert_eq!(layout.joint_names, names);
    let batch = every_frame(&sampler, 0, 10).await;
    let field = batch.schema().field_with_name("action").unwrap().clone();
    assert_eq!(field.metadata()["shape"], "[4,14]");
    let e = if sampler.episode_ids()[0].as_str().ends_with('0') {
        0
    } else {
        1
    };
    for k in 0..10 {
        let mut action = values(&batch, "action", k);
        sampler.normalizer().invert(&mut action);
        for step in 0..4 {
            let want = bi_arx5_state(e, (k + step).min(9));
            for (d, (got, want)) in action[step * 14..(step + 1) * 14].iter().zip(&want).enumerate() {
                assert!(
                    (got - want).abs() < 1e-5,
                    "frame {k} step {step} value {d}: {got} vs {want}"
                );
            }
        }
        assert_eq!(values(&batch, "observation.state", k).len(), 14);
    }
    // The normaliser covers the grippers too (their own range, not a joint's).
    assert_eq!(sampler.normalizer().dim(), 14);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flow_matching_draws_t_from_pi0s_distribution_whatever_the_steps() {
    let dir = tempfile::tempdir().unwrap();
    let store = support::lerobot_store(&dir.path().join("store")).await;
    let spec = PairSpec {
        noise: NoiseSpec {
            mode: NoiseMode::Flow,
            steps: 10,
            max_fraction: 1.0,
            epochs: 0,
            ..NoiseSpec::default()
        },
        ..base_spec()
    };
    let sampler = Arc::new(
        PairSampler::new(store.snapshot(None).await.unwrap(), spec)
            .await
            .unwrap(),
    );
    let mut t = Vec::new();
    for epoch in 0..12 {
        let plan = sampler.plan(epoch).unwrap();
        let batch = sampler.batch(&plan, 0..plan.samples.len()).await.unwrap();
        let column = batch.column_by_name("flow_t").unwrap().as_primitive::<Float32Type>();
        t.extend(column.iter().flatten().map(f64::from));
    }
    assert!(t.len() > 300, "{} noised samples", t.len());
    // 0.999 Beta(1.5, 1) + 0.001: mean 0.6004, P(t > 0.99) = 1.5 %. The grid of 10 steps with
    // Geometric(0.05) put 63 % of them at t = 1.
    let mean = t.iter().sum::<f64>() / t.len() as f64;
    let near_noise = t.iter().filter(|&&x| x > 0.99).count() as f64 / t.len() as f64;
    assert!((mean - 0.6004).abs() < 0.05, "mean t {mean}");
    assert!(near_noise < 0.06, "{near_noise} of the samples at t > 0.99");
    assert!(t.iter().all(|&x| (0.001..=1.0).contains(&x)));
}

/// Two of the simulator's UMI replay buffers, one ingested at UMI's 59.94 fps and one
/// recorded at 30 fps (`slam_umi.replay_buffer_fps`), in one store.
async fn mixed_rate_store(dir: &Path) -> Store {
    let options = touchline_sim::SimulateOptions {
        demos_per_task: 1,
        tasks: vec![touchline_sim::Task::VaseWiping, touchline_sim::Task::LockOpening],
        seed: 2,
        ..Default::default()
    };
    let written = touchline_sim::simulate(&dir.join("rec"), &options).unwrap();
    let store = support::new_store(&dir.join("store")).await;
    let buffers: Vec<PathBuf> = written
        .iter()
        .filter(|w| w.system == CollectionSystem::SlamUmi && w.path.to_string_lossy().contains(".zarr"))
        .map(|w| w.path.clone())
        .collect();
    assert!(buffers.len() >= 2, "{written:?}");
    for (k, source) in buffers.iter().take(2).enumerate() {
        let mut config = IngestConfig::default();
        if k == 1 {
            config.slam_umi.replay_buffer_fps = 30.0;
        }
        ingest_path(&store, source, None, &config, &NoProgress).await.unwrap();
    }
    store
}

#[test]
fn scores_are_taken_on_each_episodes_own_clock() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let store = rt.block_on(mixed_rate_store(dir.path()));
    let records = rt.block_on(async { store.snapshot(None).await.unwrap().episodes().await.unwrap() });
    let rates: std::collections::BTreeSet<u64> = records.iter().map(|e| (e.fps * 100.0).round() as u64).collect();
    assert!(rates.len() >= 2, "rates {rates:?}");
    let spec = PairSpec {
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::SlamUmi],
            include_invalid: true,
            ..EpisodeFilter::default()
        },
        streams: Vec::new(),
        force_fields: false,
        skip_lost: false,
        ..base_spec()
    };
    // Any CPM of the batches' shape will do: the offsets are under test, not the model.
    let mut source = touchline_train::LocalSource::new(&store, None, spec.clone()).unwrap();
    let mut config = touchline_train::TrainConfig::cpu_small();
    config.spec = spec.clone();
    config.epochs = 1;
    config.steps_per_epoch = Some(1);
    let device = Device::flex().autodiff();
    let trainer = touchline_train::Trainer::new(config, &mut source, device.clone()).unwrap();
    let model = trainer.model().valid();
    let report = rt
        .block_on(touchline_train::score_store(
            &store,
            &model,
            &trainer.config().cpm,
            trainer.config().spec.clone(),
            touchline_train::ScoreWindow { steps: 6, hz: 10.0 },
            "test",
            &device.inner(),
        ))
        .unwrap();
    assert_eq!(report.steps, (-6..=6).collect::<Vec<_>>());
    let snapshot = rt.block_on(store.snapshot(Some(report.version))).unwrap();
    let mut seen = std::collections::BTreeMap::new();
    for batch in rt.block_on(snapshot.scan_table(&TableName::Scores)).unwrap() {
        let ids = batch.column_by_name("episode_id").unwrap().as_string::<i32>();
        let offsets = batch.column_by_name("observation_offsets").unwrap().as_list::<i32>();
        for row in 0..batch.num_rows() {
            let id = EpisodeId::new(ids.value(row)).unwrap();
            let o = offsets.value(row);
            let o = o.as_primitive::<Int32Type>().values().to_vec();
            seen.entry(id).or_insert(o);
        }
    }
    for e in &records {
        let Some(offsets) = seen.get(&e.id) else {
            continue;
        };
        // 10 Hz steps: 3 frames at 30 fps, 6 at 59.94 fps.
        let stride = (e.fps / 10.0).round() as i32;
        let want: Vec<i32> = (-6..=6).map(|k| k * stride).collect();
        assert_eq!(offsets, &want, "{} at {} fps", e.id, e.fps);
    }
    let strides: std::collections::BTreeSet<i32> = seen.values().map(|o| o[7]).collect();
    assert!(strides.len() >= 2, "both clocks scored: strides {strides:?}");
}
