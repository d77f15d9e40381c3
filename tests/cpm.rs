//! The CPM trained from the simulator's TacUMI recordings through the pair sampler: it
//! learns (held-out retrieval far above chance), its score peaks at the true pair and falls
//! with the time shift (the paper's appendix figure), and a run resumed from a checkpoint
//! ends with exactly the weights of a straight run.

#![allow(clippy::too_many_lines, clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use std::sync::OnceLock;

use touchline_store::arrow::array::RecordBatch;

use burn::prelude::*;
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_sim::{SimulateOptions, Task, simulate_tacumi};
use touchline_store::{CollectionSystem, EpisodeId, Store};
use touchline_train::{BatchSource, LocalSource, TrainConfig, Trainer, episode_scores, window_offsets};
use touchline_transforms::{EpisodeFilter, NoiseMode, PairSpec};

/// A store holding one simulated TacUMI recording of `options`.
fn simulated_store(options: &SimulateOptions) -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let written = simulate_tacumi(&dir.path().join("rec"), options).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let store = rt.block_on(async {
        let store = Store::builder(dir.path().join("store"))
            .init_if_missing()
            .open()
            .await
            .unwrap();
        ingest_path(&store, &written.path, None, &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
        store
    });
    (dir, store)
}

/// One simulated TacUMI store for every test of this file: 4 demos of two tasks.
fn tacumi_store() -> &'static Store {
    static STORE: OnceLock<(tempfile::TempDir, Store)> = OnceLock::new();
    &STORE
        .get_or_init(|| {
            simulated_store(&SimulateOptions {
                demos_per_task: 4,
                tasks: vec![Task::LockOpening, Task::VaseWiping],
                seed: 5,
                ..Default::default()
            })
        })
        .1
}

fn episode_ids(store: &Store) -> Vec<EpisodeId> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut ids: Vec<EpisodeId> = store
            .snapshot(None)
            .await
            .unwrap()
            .episodes()
            .await
            .unwrap()
            .into_iter()
            .map(|e| e.id)
            .collect();
        ids.sort();
        ids
    })
}

/// The batches of one epoch drawn once and replayed for every epoch: the resumption test
/// measures the trainer, not the sampler.
struct Replay(Vec<RecordBatch>);

impl BatchSource for Replay {
    fn epoch(
        &mut self,
        _epoch: u32,
        start: usize,
    ) -> touchline_train::Result<Box<dyn Iterator<Item = touchline_train::Result<RecordBatch>> + '_>> {
        Ok(Box::new(self.0.iter().skip(start).cloned().map(Ok)))
    }
    fn batches_per_epoch(&mut self) -> touchline_train::Result<usize> {
        Ok(self.0.len())
    }
    fn version(&self) -> Option<u64> {
        None
    }
}

fn spec(config: &TrainConfig, filter: EpisodeFilter) -> PairSpec {
    PairSpec {
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..filter
        },
        ..config.spec.clone()
    }
}

#[test]
fn a_short_cpu_run_learns_and_its_score_peaks_at_the_true_pair() {
    let dir = tempfile::tempdir().unwrap();
    let store = tacumi_store();
    let ids = episode_ids(store);
    assert_eq!(ids.len(), 8, "{ids:?}");
    // Two of the eight episodes (one per task) are held out.
    let held_out: Vec<EpisodeId> = vec![ids[0].clone(), ids[7].clone()];
    // The demo's run (`touchline demo` trains with it): the noise ramp over its 6 epochs.
    let mut config = TrainConfig::demo();
    config.validation_batches = Some(6);
    let train_spec = spec(
        &config,
        EpisodeFilter {
            exclude_ids: held_out.clone(),
            ..Default::default()
        },
    );
    let mut val_spec = spec(
        &config,
        EpisodeFilter {
            ids: held_out.clone(),
            ..Default::default()
        },
    );
    val_spec.noise.max_fraction = 0.0;
    config.spec = train_spec.clone();
    let mut source = LocalSource::new(store, None, train_spec).unwrap();
    let device = Device::flex().autodiff();
    let mut trainer = Trainer::new(config, &mut source, device.clone()).unwrap();
    // Validation is drawn with the run's normaliser (fitted on the training episodes).
    val_spec.normalizer = trainer.config().spec.normalizer.clone();
    let mut validation = LocalSource::new(store, None, val_spec).unwrap();
    let before = trainer.validate(&mut validation).unwrap();
    let out = dir.path().join("run");
    let started = std::time::Instant::now();
    let history = trainer
        .run(&mut source, Some(&mut validation), &out, None, &mut |_| {})
        .unwrap();
    eprintln!(
        "trained {} steps in {:.1} s",
        trainer.state().step,
        started.elapsed().as_secs_f64()
    );
    let after = history.last().unwrap();
    let chance = after.chance.unwrap();
    eprintln!("before {before:?}\nafter {after:?}");
    // Chance is 1 / 32 for a batch of 32. A trained CPM finds the true pair among 31 others
    // (7 of them from the same episode, at least 5 frames away) far more often.
    let (o2a, a2o) = (after.accuracy_o_to_a.unwrap(), after.accuracy_a_to_o.unwrap());
    assert!(
        o2a >= 5.0 * chance && a2o >= 5.0 * chance,
        "retrieval {o2a} / {a2o}, chance {chance}"
    );
    assert!(
        after.loss < before.loss - 0.5,
        "validation loss {} -> {}",
        before.loss,
        after.loss
    );
    // metrics.jsonl: one line per step and one per epoch's validation; a final checkpoint.
    let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    let steps = trainer.state().step;
    assert_eq!(lines.lines().count() as u64, steps + 6);
    let latest = std::fs::read_to_string(out.join("checkpoints/latest")).unwrap();
    assert_eq!(latest, format!("step-{steps:08}"));

    // The appendix figure: a held-out episode's recorded actions against the observations
    // six steps (at 10 Hz: 3 frames at 30 fps) before and after.
    let mut score_spec = spec(
        trainer.config(),
        EpisodeFilter {
            ids: held_out.clone(),
            ..Default::default()
        },
    );
    score_spec.noise.mode = NoiseMode::None;
    let scoring = LocalSource::new(store, None, score_spec).unwrap();
    let frames = scoring
        .block_on(async { store.snapshot(None).await.unwrap().episodes().await.unwrap() })
        .into_iter()
        .find(|e| e.id == held_out[0])
        .unwrap()
        .frame_count;
    let offsets = window_offsets(6, 10.0, 30.0);
    assert_eq!(offsets, vec![-18, -15, -12, -9, -6, -3, 0, 3, 6, 9, 12, 15, 18]);
    let model = trainer.model().valid();
    let scores = scoring
        .block_on(episode_scores(
            &model,
            &trainer.config().cpm,
            scoring.sampler(),
            (0, frames),
            &offsets,
            64,
            &Device::flex(),
        ))
        .unwrap();
    let mean = scores.mean_by_offset();
    eprintln!("mean score by offset {mean:?}");
    let at = |dt: i32| mean[offsets.iter().position(|&o| o == dt).unwrap()];
    // Averaged over both directions, the score is highest for the true pair and falls
    // strictly with |dt| (measured: 0.71, 0.69, 0.65, 0.59, 0.50, 0.41, 0.31).
    let by_shift: Vec<f64> = (0..=6).map(|k| (at(3 * k) + at(-3 * k)) / 2.0).collect();
    for k in 1..by_shift.len() {
        assert!(by_shift[k] < by_shift[k - 1], "score by |dt|: {by_shift:?}");
    }
    // And in each direction the true pair beats every shift of 6 frames or more; from 9
    // frames (3 steps at 10 Hz) on by at least 0.02, the demo's visible peak.
    for dt in [6, 9, 12, 15, 18] {
        let margin = if dt >= 9 { 0.02 } else { 0.0 };
        assert!(
            at(0) > at(dt) + margin && at(0) > at(-dt) + margin,
            "true pair {} vs +-{dt}: {} / {}",
            at(0),
            at(dt),
            at(-dt)
        );
    }
}

#[test]
fn a_resumed_run_ends_with_the_weights_of_a_straight_run() {
    let dir = tempfile::tempdir().unwrap();
    let store = tacumi_store();
    let mut config = TrainConfig::cpu_small();
    // A small model and batch: 2000 steps in a test.
    config.spec = spec(&config, EpisodeFilter::default());
    config.spec.batch_size = 8;
    config.spec.group_size = 4;
    config.spec.image_side = Some(16);
    config.cpm.d_model = 16;
    config.cpm.heads = 2;
    config.cpm.layers = 1;
    config.cpm.embed_dim = 8;
    config.cpm.cnn_channels = [4, 4, 8];
    config.cpm.action_channels = 8;
    let device = Device::flex().autodiff();
    let mut local = LocalSource::new(store, None, config.spec.clone()).unwrap();
    let batches: Vec<RecordBatch> = local.epoch(0, 0).unwrap().take(40).map(Result::unwrap).collect();
    let mut source = Replay(batches);
    let per_epoch = source.batches_per_epoch().unwrap() as u64;
    // At least 2000 steps; the split falls inside an epoch (the stream cursor resumes).
    config.epochs = 2000_u64.div_ceil(per_epoch) as u32;
    config.steps_per_epoch = None;
    let total = per_epoch * u64::from(config.epochs);
    let half = total / 2 + u64::from((total / 2).is_multiple_of(per_epoch));
    assert!(!half.is_multiple_of(per_epoch), "{half} of {per_epoch} per epoch");

    // Both runs start from one checkpoint of the initial weights (so that no other test's
    // use of the random generator can make their starts differ).
    let mut straight = Trainer::new(config, &mut source, device.clone()).unwrap();
    let start = straight.checkpoint(&dir.path().join("init")).unwrap();
    let mut split = Trainer::resume(&start, device.clone()).unwrap();
    straight
        .run(&mut source, None, &dir.path().join("straight"), None, &mut |_| {})
        .unwrap();
    split
        .run(&mut source, None, &dir.path().join("split"), Some(half), &mut |_| {})
        .unwrap();
    drop(split);
    let checkpoint = dir.path().join(format!("split/checkpoints/step-{half:08}"));
    let mut resumed = Trainer::resume(&checkpoint, device).unwrap();
    assert_eq!(resumed.state().step, half);
    resumed
        .run(&mut source, None, &dir.path().join("split"), None, &mut |_| {})
        .unwrap();
    assert_eq!((resumed.state().step, straight.state().step), (total, total));
    let weights = |t: &Trainer| -> Vec<Vec<f32>> {
        let m = t.model();
        vec![
            m.logit_scale.val().into_data().try_to_vec().unwrap(),
            m.blocks[0].attn.query.weight.val().into_data().try_to_vec().unwrap(),
            m.action.fc2.weight.val().into_data().try_to_vec().unwrap(),
            m.encoders[0]
                .cnn
                .as_ref()
                .unwrap()
                .conv1
                .weight
                .val()
                .into_data()
                .try_to_vec()
                .unwrap(),
            m.pos.val().into_data().try_to_vec().unwrap(),
        ]
    };
    assert_eq!(
        weights(&straight),
        weights(&resumed),
        "half + resume + half must equal the straight run"
    );
}

/// The demo's TacUMI data: `touchline demo`'s recordings (seed 0, 3 demos of each task).
fn demo_store() -> (tempfile::TempDir, Store) {
    simulated_store(&SimulateOptions {
        demos_per_task: 3,
        seed: 0,
        ..Default::default()
    })
}

/// The demo's run on the demo's own recordings: what `cargo run --release -- demo` prints.
/// 14 minutes in a debug build (most of it simulating and training unoptimised), so not in the
/// default run: `cargo test --release --test cpm -- --ignored`. Measured: held-out retrieval
/// 17.2 % both ways against 3.1 % chance; mean score 0.702 at 0, 0.567 / 0.600 at -9 / +9
/// frames.
#[test]
#[ignore = "the demo's full data: 14 min in a debug build; run with --release -- --ignored"]
fn the_demos_cpm_learns_visibly() {
    use touchline_transforms::{Holdout, SplitPart};
    let (dir, store) = demo_store();
    // The demo's run, split as `touchline train cpm` splits it.
    let mut config = TrainConfig::demo();
    config.spec.episodes.systems = vec![CollectionSystem::TacUmi];
    let holdout = |part| {
        Some(Holdout {
            fraction: config.validation_fraction,
            part,
        })
    };
    config.spec.episodes.holdout = holdout(SplitPart::Train);
    let mut val_spec = config.spec.clone();
    val_spec.episodes.holdout = holdout(SplitPart::Validation);
    let mut source = LocalSource::new(&store, None, config.spec.clone()).unwrap();
    let device = Device::flex().autodiff();
    let mut trainer = Trainer::new(config, &mut source, device).unwrap();
    val_spec.normalizer = trainer.config().spec.normalizer.clone();
    val_spec.noise.max_fraction = 0.0;
    let mut validation = LocalSource::new(&store, None, val_spec).unwrap();
    let started = std::time::Instant::now();
    let history = trainer
        .run(
            &mut source,
            Some(&mut validation),
            &dir.path().join("run"),
            None,
            &mut |_| {},
        )
        .unwrap();
    let last = history.last().unwrap();
    eprintln!(
        "the demo's CPM: {} steps in {:.1} s; {last:?}",
        trainer.state().step,
        started.elapsed().as_secs_f64()
    );
    let (o2a, a2o, chance) = (
        last.accuracy_o_to_a.unwrap(),
        last.accuracy_a_to_o.unwrap(),
        last.chance.unwrap(),
    );
    assert!(
        o2a >= 5.0 * chance && a2o >= 5.0 * chance,
        "held-out retrieval {o2a} / {a2o}, chance {chance}"
    );
    // The demo's scores: every TacUMI frame, 6 steps of 10 Hz either side (3 frames each).
    let mut score_spec = trainer.config().spec.clone();
    score_spec.episodes.holdout = None;
    score_spec.noise.mode = NoiseMode::None;
    let scoring = LocalSource::new(&store, None, score_spec).unwrap();
    let records = scoring.block_on(async { store.snapshot(None).await.unwrap().episodes().await.unwrap() });
    let offsets = window_offsets(6, 10.0, 30.0);
    let model = trainer.model().valid();
    let (mut sums, mut counts) = (vec![0.0; offsets.len()], vec![0usize; offsets.len()]);
    for (index, id) in scoring.sampler().episode_ids().iter().enumerate() {
        let frames = records.iter().find(|e| &e.id == id).unwrap().frame_count;
        let scores = scoring
            .block_on(episode_scores(
                &model,
                &trainer.config().cpm,
                scoring.sampler(),
                (index as u32, frames),
                &offsets,
                64,
                &Device::flex(),
            ))
            .unwrap();
        for row in &scores.scores {
            for (k, s) in row.iter().enumerate() {
                if s.is_finite() {
                    sums[k] += f64::from(*s);
                    counts[k] += 1;
                }
            }
        }
    }
    let mean: Vec<f64> = sums.iter().zip(&counts).map(|(s, &n)| s / n.max(1) as f64).collect();
    eprintln!("the demo's mean score by offset (frames {offsets:?}): {mean:?}");
    let peak = mean[6];
    for (k, &dt) in offsets.iter().enumerate() {
        if dt.abs() >= 9 {
            assert!(
                mean[k] <= peak - 0.02,
                "offset {dt}: {} against the true pair's {peak}",
                mean[k]
            );
        }
        assert!(mean[k] <= peak, "the curve peaks at 0: offset {dt} {}", mean[k]);
    }
}

/// A checkpoint written by an earlier build (ef929fd: one small CNN shared by every image
/// stream, before per-stream encoders) still loads and scores its batch as that build did.
#[test]
fn a_checkpoint_of_an_earlier_build_scores_as_it_did() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cpm_checkpoint_ef929fd");
    let trainer = Trainer::resume(&dir, Device::flex()).unwrap();
    let file = std::fs::File::open(dir.join("batch.arrows")).unwrap();
    let batch = touchline_store::arrow::ipc::reader::StreamReader::try_new(file, None)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let t = touchline_train::TrainBatch::from_record_batch(
        &batch,
        &trainer.config().cpm,
        touchline_train::ActionColumn::Clean,
        1,
        &Device::flex(),
    )
    .unwrap();
    let model = trainer.model();
    let o = model.observe(&t.observation);
    let a = model.act(t.actions);
    let similarity: Vec<f32> = o.matmul(a.transpose()).into_data().try_to_vec().unwrap();
    let path = dir.join("similarity.json");
    if std::env::var_os("TOUCHLINE_WRITE_FIXTURES").is_some() {
        std::fs::write(&path, serde_json::to_string_pretty(&similarity).unwrap()).unwrap();
    }
    let expected: Vec<f32> = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(similarity.len(), 16);
    for (got, want) in similarity.iter().zip(&expected) {
        assert!((got - want).abs() < 1e-6, "{similarity:?} vs {expected:?}");
    }
}

/// The simulated TacUMI store of [`tacumi_store`] (its own copy) with the tiny DINOv2's
/// embeddings of every stream at 56 px: pooled (`tiny`) and with a 2 x 2 patch grid
/// (`tiny_grid`).
fn embedded_store() -> &'static Store {
    static STORE: OnceLock<(tempfile::TempDir, Store)> = OnceLock::new();
    &STORE
        .get_or_init(|| {
            let (dir, store) = simulated_store(&SimulateOptions {
                demos_per_task: 4,
                tasks: vec![Task::LockOpening, Task::VaseWiping],
                seed: 5,
                ..Default::default()
            });
            let folder = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("train/fixtures/dinov2_tiny");
            let spec = format!("dinov2:{}", folder.display());
            let device = Device::flex();
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            for (name, grid) in [("tiny", None), ("tiny_grid", Some(2))] {
                let mut encoder = touchline_train::FrozenEncoder::open(&spec, 56, &device).unwrap();
                if let Some(grid) = grid {
                    encoder = encoder.with_patch_grid(grid).unwrap();
                }
                let name = touchline_store::StreamName::new(name).unwrap();
                // On a pool of its own, as the runs (`held_out_retrieval`): the embeddings are
                // then the same in every run of the tests.
                let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
                pool.install(|| rt.block_on(touchline_train::embed_store(&store, &encoder, &name, &[], 32, &device)))
                    .unwrap();
            }
            (dir, store)
        })
        .1
}

/// Held-out retrieval after the demo's run of `config` (force fields off: the images are
/// the whole observation, so the configuration's image path must carry what is learnt),
/// two of the eight episodes (one per task) held out.
fn held_out_retrieval(store: &Store, mut config: TrainConfig, steps: usize) -> (f64, f64, f64, TrainConfig) {
    let ids = episode_ids(store);
    let held_out: Vec<EpisodeId> = vec![ids[0].clone(), ids[7].clone()];
    config.validation_batches = Some(6);
    config.steps_per_epoch = Some(steps / config.epochs as usize);
    config.spec.force_fields = false;
    let train_spec = spec(
        &config,
        EpisodeFilter {
            exclude_ids: held_out.clone(),
            ..Default::default()
        },
    );
    let mut val_spec = spec(
        &config,
        EpisodeFilter {
            ids: held_out,
            ..Default::default()
        },
    );
    val_spec.noise.max_fraction = 0.0;
    config.spec = train_spec.clone();
    // burn-flex splits its reductions over the current rayon pool as work is stolen: on the
    // process's shared pool, the tests that train beside each other change each other's
    // sums. A pool of one thread per run makes a run a function of its inputs (the tests run
    // two at a time on two cores, so the cores stay busy).
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let mut source = LocalSource::new(store, None, train_spec).unwrap();
    let mut trainer = pool.install(|| Trainer::new(config, &mut source, Device::flex().autodiff()).unwrap());
    val_spec.normalizer = trainer.config().spec.normalizer.clone();
    let mut validation = LocalSource::new(store, None, val_spec).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let started = std::time::Instant::now();
    let history = pool
        .install(|| trainer.run(&mut source, Some(&mut validation), dir.path(), None, &mut |_| {}))
        .unwrap();
    let last = history.last().unwrap();
    eprintln!(
        "{:?}: {} steps in {:.1} s, {last:?}",
        trainer.config().cpm.streams,
        trainer.state().step,
        started.elapsed().as_secs_f64()
    );
    (
        last.accuracy_o_to_a.unwrap(),
        last.accuracy_a_to_o.unwrap(),
        last.chance.unwrap(),
        trainer.config().clone(),
    )
}

/// Held-out retrieval at least five times chance in both directions (the bound).
/// Validation asks 192 queries (6 batches of 32): at chance (1/32) about 6 hits with a
/// standard deviation of 2.4, so five times chance (30 hits) cannot come by chance. Each run
/// trains on a rayon pool of its own (`held_out_retrieval`), so it no longer depends on the
/// tests beside it: on the shared pool the DINOv2 + ResNet18 run measured 4.0x to 7.5x from
/// run to run. Measured on pools of their own (2026-12-22, four runs each): ResNet18 for
/// touch 0.219 / 0.219 every run; patch tokens 0.21-0.30 / 0.23-0.32; DINOv2 + ResNet18
/// 0.18-0.21 / 0.22-0.25, the lowest 5.8x. The two runs over stored embeddings still vary
/// from process to process (their batches do not, within one:
/// `batches_of_stored_embeddings_are_a_function_of_the_spec`).
fn assert_learns((o2a, a2o, chance, _): &(f64, f64, f64, TrainConfig)) {
    assert!(
        *o2a >= 5.0 * chance && *a2o >= 5.0 * chance,
        "held-out retrieval {o2a} / {a2o}, chance {chance}"
    );
}

fn encoders(config: &TrainConfig) -> Vec<(String, touchline_train::StreamInput)> {
    config.cpm.streams.iter().map(|s| (s.name.clone(), s.input)).collect()
}

/// ResNet18's layers at an eighth of its widths (`cpm.resnet18_width = 8`: stages of 8 to
/// 64 channels) co-trained on two 32-pixel streams: the full widths take over 20 minutes in
/// a debug build. `cpm::tests::a_co_trained_resnet18_trains_its_batch_norm` checks the
/// co-training itself at torchvision's widths.
#[test]
fn a_cpm_with_resnet18_co_trained_for_touch_learns() {
    use touchline_train::{ImageEncoder, StreamInput};
    let mut config = TrainConfig::demo();
    config.cpm.resnet18_width = 8;
    for stream in ["left_tactile", "right_tactile"] {
        config.cpm.stream_encoders.insert(stream.into(), ImageEncoder::Resnet18);
    }
    let out = held_out_retrieval(tacumi_store(), config, 300);
    let pixels = |encoder| StreamInput::Pixels { encoder };
    assert_eq!(
        encoders(&out.3),
        vec![
            ("left_tactile".into(), pixels(ImageEncoder::Resnet18)),
            ("right_tactile".into(), pixels(ImageEncoder::Resnet18)),
            ("wrist_cam".into(), pixels(ImageEncoder::SmallCnn)),
        ]
    );
    assert_learns(&out);
}

/// ResNet18's layers at an eighth of its widths (`cpm.resnet18_width = 8`: stages of 8 to
/// 64 channels) co-trained on two 32-pixel streams: the full widths take over 20 minutes in
/// a debug build. `cpm::tests::a_co_trained_resnet18_trains_its_batch_norm` checks the
/// co-training itself at torchvision's widths.
#[test]
fn a_cpm_with_frozen_dinov2_for_the_camera_and_resnet18_for_touch_learns() {
    use touchline_train::{ImageEncoder, StreamInput};
    use touchline_transforms::EmbeddingChoice;
    let mut config = TrainConfig::demo();
    config.epochs = 12;
    config.cpm.resnet18_width = 8;
    config.cpm.image_encoder = ImageEncoder::Resnet18;
    config.spec.embeddings = Some(EmbeddingChoice::PerStream(
        [(
            touchline_store::StreamName::new("wrist_cam").unwrap(),
            touchline_store::StreamName::new("tiny").unwrap(),
        )]
        .into(),
    ));
    let out = held_out_retrieval(embedded_store(), config, 600);
    let resnet = StreamInput::Pixels {
        encoder: ImageEncoder::Resnet18,
    };
    assert_eq!(
        encoders(&out.3),
        vec![
            ("left_tactile".into(), resnet),
            ("right_tactile".into(), resnet),
            ("wrist_cam".into(), StreamInput::Embeddings { width: 32, tokens: 1 }),
        ]
    );
    assert_learns(&out);
}

/// Measured: held-out retrieval 0.29 / 0.31 against 0.031 chance after 162 steps. The same
/// run over the same random DINOv2's pooled (CLS) embeddings alone stays at chance (0.031 /
/// 0.031, loss 3.43 against ln 32 = 3.47): a random ViT's CLS token carries too little of the
/// image, its patch tokens carry where things are (the pooled path is exercised by the
/// camera stream of the ResNet18 test above).
#[test]
fn a_cpm_over_frozen_dinov2_patch_tokens_learns() {
    let mut config = TrainConfig::demo();
    config.spec.embeddings = touchline_store::StreamName::new("tiny_grid").ok().map(Into::into);
    let out = held_out_retrieval(embedded_store(), config, 300);
    // The CLS token, then per stream and step the pooled token and the 2 x 2 grid's four.
    assert!(
        encoders(&out.3)
            .iter()
            .all(|(_, input)| *input == touchline_train::StreamInput::Embeddings { width: 32, tokens: 5 })
    );
    assert_eq!(out.3.cpm.tokens(), 3 * 5 * out.3.cpm.n_obs);
    assert_learns(&out);
}

/// A pair spec that serves frozen embeddings (patch tokens) gives the same batches from two
/// samplers: the runs over embeddings depend only on their inputs, as the pixel runs do.
#[test]
fn batches_of_stored_embeddings_are_a_function_of_the_spec() {
    let store = embedded_store();
    let mut config = TrainConfig::demo();
    config.spec.embeddings = touchline_store::StreamName::new("tiny_grid").ok().map(Into::into);
    let pair_spec = spec(&config, EpisodeFilter::default());
    let draw = |epoch: u32| -> Vec<RecordBatch> {
        let mut source = LocalSource::new(store, None, pair_spec.clone()).unwrap();
        source.epoch(epoch, 0).unwrap().take(4).map(Result::unwrap).collect()
    };
    for epoch in [0, 3] {
        let (first, second) = (draw(epoch), draw(epoch));
        assert_eq!(first.len(), 4);
        assert_eq!(first, second, "epoch {epoch}");
    }
}

/// `touchline export cpm`'s library call: a checkpoint's parameters as a PyTorch state dict
/// (the twin's names and layout) beside a `cpm.json` naming the checkpoint; the tensors load
/// back into the same model, value for value.
#[test]
fn a_checkpoint_exports_as_a_torch_state_dict_that_loads_back_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let store = tacumi_store();
    let mut config = TrainConfig::cpu_small();
    config.spec = spec(&config, EpisodeFilter::default());
    config.spec.batch_size = 8;
    config.spec.group_size = 4;
    config.spec.image_side = Some(16);
    config.cpm.d_model = 16;
    config.cpm.heads = 2;
    config.cpm.layers = 1;
    config.cpm.embed_dim = 8;
    config.cpm.cnn_channels = [4, 4, 8];
    config.cpm.action_channels = 8;
    let device = Device::flex();
    let mut local = LocalSource::new(store, None, config.spec.clone()).unwrap();
    let batches: Vec<RecordBatch> = local.epoch(0, 0).unwrap().take(2).map(Result::unwrap).collect();
    let mut source = Replay(batches.clone());
    let trainer = Trainer::new(config, &mut source, device.clone().autodiff()).unwrap();
    let checkpoint = trainer.checkpoint(&dir.path().join("run")).unwrap();

    let out = dir.path().join("cpm");
    let report = touchline_train::export_cpm(&checkpoint, &out).unwrap();
    assert!(report.tensors > 10 && report.parameters > 1000, "{report:?}");
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cpm.json")).unwrap()).unwrap();
    assert_eq!(doc["format"], "touchline-cpm");
    assert_eq!(
        doc["checkpoint"]["sha256"],
        report.checkpoint_sha256.as_deref().unwrap()
    );
    assert_eq!(doc["cpm"]["d_model"], 16);
    assert_eq!(doc["spec"]["batch_size"], 8);
    let weights = touchline_train::WeightFile::open(&out.join("model.safetensors")).unwrap();
    let names: Vec<&str> = weights.names().collect();
    // PyTorch's names and layouts: a norm's weight (not gamma), Linear weights [out, in].
    assert!(
        names.contains(&"norm.weight") && names.contains(&"norm.bias"),
        "{names:?}"
    );
    assert!(!names.iter().any(|n| n.ends_with("gamma")), "{names:?}");
    let model = trainer.model().clone().valid();
    let loaded = weights
        .load(
            trainer.config().cpm.init(&device).unwrap(),
            &touchline_train::SamePaths::default(),
        )
        .unwrap();
    assert_eq!(
        touchline_train::torch_tensors(&loaded, &touchline_train::SamePaths::default()).unwrap(),
        touchline_train::torch_tensors(&model, &touchline_train::SamePaths::default()).unwrap()
    );
    let refused = touchline_train::export_cpm(&checkpoint, &out).unwrap_err();
    assert!(refused.to_string().contains("not empty"), "{refused}");
}
