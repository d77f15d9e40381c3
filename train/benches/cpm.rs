//! CPM figures for docs/BENCHMARKS.md: training samples/s (sampler + model, and the model
//! alone on batches drawn beforehand), and the cost of TouchGuide's guidance per sampling
//! call with the toy policy and a CPM of the `cpu_small` size.
//!
//! `cargo bench --workspace --bench cpm` (release); `-- --steps N` changes the timed steps;
//! `-- --paper [--patch-grid G]` times the paper preset's training step instead.

#![allow(clippy::too_many_lines, clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a bench may fail loudly

use std::time::Instant;

use burn::prelude::*;
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_sim::{SimulateOptions, Task, simulate_tacumi};
use touchline_store::arrow::array::RecordBatch;
use touchline_store::{CollectionSystem, Store};
use touchline_train::{
    BatchSource, CpmGuide, Guidance, GuidanceSteps, LocalSource, SampleShape, Sampler, ToyGmmPolicy, TrainConfig,
    Trainer, sample,
};
use touchline_transforms::{DdpmSchedule, EpisodeFilter};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The paper preset's training step on inputs drawn once (as `bench/cpm_torch.py --preset
/// paper` times PyTorch's): three streams of frozen DINOv2-S/14 embeddings (384 wide; with
/// `grid`, `1 + grid^2` tokens each), two steps, two force sensors, one TacUMI arm's 16 x 10
/// chunk, batch 64, AdamW with clipping at 1.0.
fn paper_step(steps: usize, grid: Option<usize>) {
    use burn::optim::{AdamWConfig, GradientsParams};
    use touchline_train::{CpmConfig, StreamConfig, StreamData, StreamInput, info_nce};
    let tokens = 1 + grid.map_or(0, |g| g * g);
    let (b, n_obs, width) = (64, 2, 384);
    let config = CpmConfig {
        streams: ["wrist_cam", "left_tactile", "right_tactile"]
            .map(|name| StreamConfig {
                name: name.into(),
                input: StreamInput::Embeddings { width, tokens },
                frozen_encoder: None,
            })
            .to_vec(),
        image_streams: 3,
        n_obs,
        force_sensors: 2,
        horizon: 16,
        action_dim: 10,
        ..CpmConfig::paper()
    };
    let device = Device::flex().autodiff();
    device.seed(0);
    let mut model = config.init(&device).unwrap();
    println!(
        "CPM paper preset: {} trainable parameters; batch {b}: 3 streams x {n_obs} steps x {tokens} tokens of 384, 2 force sensors, {} tokens in all",
        model.num_params(),
        config.tokens() + 1
    );
    let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
    let obs = touchline_train::Observation {
        images: None,
        embeddings: None,
        streams: (0..3)
            .map(|_| StreamData::Embeddings(Tensor::random([b, n_obs * tokens, width], normal, &device)))
            .collect(),
        force: Some(Tensor::random(
            [b, n_obs * 2, touchline_train::FORCE_FIELD_VALUES],
            normal,
            &device,
        )),
        batch: b,
    };
    let actions = Tensor::<3>::random([b, 16, 10], normal, &device);
    let mut optim = AdamWConfig::new()
        .with_weight_decay(1e-4)
        .with_grad_clipping(Some(burn::optim::grad_clipping::GradientClippingConfig::Norm(1.0)))
        .init();
    let mut per_step = Vec::new();
    for i in 0..steps + 2 {
        let t = Instant::now();
        let out = info_nce(
            model.observe(&obs),
            model.act(actions.clone()),
            model.logit_scale.val(),
            None,
        );
        let grads = GradientsParams::from_grads(out.loss.backward(), &model);
        model = optim.step(1e-5, model, grads);
        // The first two steps allocate the optimiser's state: not timed.
        if i >= 2 {
            per_step.push(t.elapsed().as_secs_f64());
        }
    }
    let step = median(per_step);
    println!(
        "training step alone (paper preset, frozen embeddings): median {:.0} ms, {:.1} samples/s",
        1e3 * step,
        b as f64 / step
    );
}

fn main() {
    let arg = |name: &str| std::env::args().skip_while(|a| a != name).nth(1);
    let steps: usize = arg("--steps").and_then(|s| s.parse().ok()).unwrap_or(30);
    if std::env::args().any(|a| a == "--paper") {
        paper_step(steps, arg("--patch-grid").and_then(|s| s.parse().ok()));
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let options = SimulateOptions {
        demos_per_task: 3,
        tasks: vec![Task::LockOpening],
        seed: 1,
        ..Default::default()
    };
    let written = simulate_tacumi(&dir.path().join("rec"), &options).unwrap();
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
    drop(rt);

    let mut config = TrainConfig::cpu_small();
    config.spec.episodes = EpisodeFilter {
        systems: vec![CollectionSystem::TacUmi],
        ..Default::default()
    };
    config.steps_per_epoch = None;
    let batch_size = config.spec.batch_size;
    let mut source = LocalSource::new(&store, None, config.spec.clone()).unwrap();
    let device = Device::flex().autodiff();
    let mut trainer = Trainer::new(config.clone(), &mut source, device.clone()).unwrap();
    let cpm = trainer.config().cpm.clone();
    println!(
        "CPM cpu_small: {} parameters; batch {batch_size}: {} image streams x {} steps at {} px, {} force sensors, chunk {} x {}",
        trainer.model().num_params(),
        cpm.image_streams,
        cpm.n_obs,
        cpm.image_side,
        cpm.force_sensors,
        cpm.horizon,
        cpm.action_dim
    );

    // The sampler alone.
    let started = Instant::now();
    let batches: Vec<RecordBatch> = source
        .epoch(1, 0)
        .unwrap()
        .take(steps + 3)
        .map(Result::unwrap)
        .collect();
    let sampler_rate = (batches.len() * batch_size) as f64 / started.elapsed().as_secs_f64();
    println!("sampler alone (in process, 2 in flight): {sampler_rate:.0} samples/s");

    // The model alone on batches drawn beforehand: forward, backward, AdamW.
    for batch in &batches[..3] {
        trainer.step(batch).unwrap();
    }
    let mut per_step = Vec::new();
    for batch in &batches[3..] {
        let t = Instant::now();
        trainer.step(batch).unwrap();
        per_step.push(t.elapsed().as_secs_f64());
    }
    let model_rate = batch_size as f64 / median(per_step.clone());
    println!(
        "training step alone (pixels through the small CNN): median {:.1} ms, {model_rate:.0} samples/s",
        1e3 * median(per_step)
    );

    // Sampler and model together, as `touchline train cpm --store` runs.
    let t = Instant::now();
    let mut n = 0;
    for batch in source.epoch(2, 0).unwrap().take(steps) {
        trainer.step(&batch.unwrap()).unwrap();
        n += batch_size;
    }
    println!(
        "training from the store (sampler + model): {:.0} samples/s",
        n as f64 / t.elapsed().as_secs_f64()
    );

    // Guidance: one chunk per call (a robot's control step), toy policy, this CPM.
    let model = trainer.model();
    let first = touchline_train::TrainBatch::from_record_batch(
        &batches[0],
        &cpm,
        touchline_train::ActionColumn::Clean,
        1,
        &device,
    )
    .unwrap();
    let one = first.observation.samples(0, 1, cpm.image_streams * cpm.n_obs);
    let schedule = DdpmSchedule::squaredcos_cap_v2(100).unwrap();
    let per = cpm.horizon * cpm.action_dim;
    let shape = SampleShape {
        batch: 1,
        horizon: cpm.horizon,
        action_dim: cpm.action_dim,
    };
    for (sampler, flow_steps, guidance, label) in [
        (
            Sampler::Diffusion,
            0,
            Guidance {
                eta: 4.0,
                steps: GuidanceSteps::Last(20),
            },
            "DDPM 100 steps, K_TG 20",
        ),
        (
            Sampler::FlowMatching,
            10,
            Guidance {
                eta: 10.0,
                steps: GuidanceSteps::Fraction(0.3),
            },
            "flow 10 steps, K_TG 0.3",
        ),
    ] {
        let policy = ToyGmmPolicy {
            sampler,
            schedule: schedule.clone(),
            means: vec![vec![0.5; per], vec![-0.5; per]],
            weights: vec![0.5, 0.5],
            std: 0.1,
        };
        let (mut plain, mut guided) = (Vec::new(), Vec::new());
        for i in 0..20u64 {
            let t = Instant::now();
            sample(&policy, shape, &schedule, flow_steps, None, i).unwrap();
            plain.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let mut guide = CpmGuide::new(model, &one, cpm.horizon, cpm.action_dim).unwrap();
            sample(&policy, shape, &schedule, flow_steps, Some((&mut guide, guidance)), i).unwrap();
            guided.push(t.elapsed().as_secs_f64());
        }
        let (p, g) = (median(plain), median(guided));
        let cost = g - p;
        println!(
            "guidance, {label}: unguided {:.2} ms, guided {:.2} ms per call: +{:.2} ms = {:.1} % of DP's 78 ms frame (paper: 12.82 fps), {:.1} % of pi0.5's 54 ms (18.52 fps)",
            1e3 * p,
            1e3 * g,
            1e3 * cost,
            100.0 * cost / 0.078,
            100.0 * cost / 0.054
        );
    }
}
