//! CPM figures for docs/BENCHMARKS.md: training samples/s (sampler + model, and the model
//! alone on batches drawn beforehand), and the cost of TouchGuide's guidance per sampling
//! call with the toy policy and a CPM of the `cpu_small` size.
//!
//! `cargo bench --workspace --bench cpm` (release); `-- --steps N` changes the timed steps.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a bench may fail loudly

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

fn main() {
    let steps: usize = std::env::args()
        .skip_while(|a| a != "--steps")
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let dir = tempfile::tempdir().unwrap();
    let options = SimulateOptions {
        demos_per_task: 3,
        tasks: vec![Task::LockOpening],
        seed: 1,
        ..Default::default()
    };
    let written = simulate_tacumi(&dir.path().join("rec"), &options).unwrap();
    let store = Store::create_local(dir.path().join("store")).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        store.init().await.unwrap();
        ingest_path(&store, &written.path, None, &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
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
