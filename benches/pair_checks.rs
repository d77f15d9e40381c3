//! What the value checksums cost a pair batch and a projected take, measured pairwise: two
//! handles on the same store, one checking projections (the default) and one reading them
//! unchecked (`StoreOptions::without_projection_checks_for_benchmarks`), each batch drawn by
//! both, in alternating order, so that the machine's drift falls on both sides. The issue's
//! bound (issue 27) is 5 % of a pair batch or a take. Prints figures; no criterion (the
//! figure is a paired difference, which criterion's per-function statistics do not give).
//!
//! `cargo bench --workspace --bench pair_checks [-- ROUNDS]`

#![allow(
    clippy::expect_used,
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    clippy::cast_precision_loss
)] // a benchmark fails loudly

use std::time::Instant;

// The binary's allocator, so that the figures are the binary's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use rand::{Rng as _, SeedableRng as _};
use touchline_store::{CollectionSystem, FrameIndex, Snapshot, Store, StoreOptions, TableName};
use touchline_transforms::{PairSampler, PairSpec};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let at = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted.get(at).copied().unwrap_or(f64::NAN)
}

/// p25, p50, p75 of the paired shares, and the p50 times of both sides.
fn summary(checked: &mut [f64], unchecked: &mut [f64], shares: &mut [f64]) -> String {
    for v in [&mut *checked, &mut *unchecked, &mut *shares] {
        v.sort_by(f64::total_cmp);
    }
    format!(
        "{} pairs: p50 checked {:.2} ms, unchecked {:.2} ms; the checks' share, paired: p50 {:.1} % (p25 {:.1} %, p75 {:.1} %)",
        shares.len(),
        percentile(checked, 0.5),
        percentile(unchecked, 0.5),
        100.0 * percentile(shares, 0.5),
        100.0 * percentile(shares, 0.25),
        100.0 * percentile(shares, 0.75)
    )
}

async fn simulated_store(dir: &std::path::Path) -> Store {
    let store = Store::builder(dir.join("store"))
        .init_if_missing()
        .open()
        .await
        .expect("store");
    let recordings = dir.join("recordings");
    let options = touchline_sim::SimulateOptions::default();
    let written = tokio::task::spawn_blocking(move || touchline_sim::simulate_tacumi(&recordings, &options))
        .await
        .expect("simulate")
        .expect("simulate");
    touchline_ingest::ingest_path(
        &store,
        &written.path,
        None,
        &Default::default(),
        &touchline_ingest::NoProgress,
    )
    .await
    .expect("ingest");
    store
}

async fn pair_batches(checked: &Snapshot, unchecked: &Snapshot, rounds: usize) -> String {
    let mut spec = PairSpec::default();
    spec.episodes.systems = vec![CollectionSystem::TacUmi];
    let samplers = [
        PairSampler::new(checked.clone(), spec.clone()).await.expect("sampler"),
        PairSampler::new(unchecked.clone(), spec).await.expect("sampler"),
    ];
    let plan = samplers[0].plan(0).expect("plan");
    let ranges = samplers[0].shard(&plan, 0, 1).expect("shard");
    let full = ranges.first().map_or(0, |r| r.len());
    let (mut on, mut off, mut shares) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..rounds {
        for (k, range) in ranges.iter().enumerate().filter(|(_, r)| r.len() == full) {
            let mut ms = [0.0f64; 2];
            let order = if (round + k) % 2 == 0 { [0, 1] } else { [1, 0] };
            for side in order {
                let started = Instant::now();
                let batch = samplers[side].batch(&plan, range.clone()).await.expect("batch");
                std::hint::black_box(batch);
                ms[side] = started.elapsed().as_secs_f64() * 1e3;
            }
            on.push(ms[0]);
            off.push(ms[1]);
            shares.push((ms[0] - ms[1]) / ms[0]);
        }
    }
    format!(
        "pair batches of {full} (3 images, 2 force fields, actions, negatives): {}",
        summary(&mut on, &mut off, &mut shares)
    )
}

async fn projected_takes(checked: &Snapshot, unchecked: &Snapshot, rounds: usize) -> String {
    let episodes = checked.episodes().await.expect("episodes");
    let table = TableName::Media(touchline_store::StreamName::new("wrist_cam").expect("stream"));
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let (mut on, mut off, mut shares) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..rounds * 20 {
        let requests: Vec<_> = (0..64)
            .filter_map(|_| {
                let episode = episodes.get(rng.random_range(0..episodes.len()))?;
                let frame = rng.random_range(0..episode.frame_count.max(1));
                Some((episode.id.clone(), FrameIndex(frame)))
            })
            .collect();
        let mut ms = [0.0f64; 2];
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for side in order {
            let snapshot = if side == 0 { checked } else { unchecked };
            let started = Instant::now();
            let rows = snapshot
                .take_columns(&table, &requests, &["height", "width", "pixels"])
                .await
                .expect("take");
            std::hint::black_box(rows);
            ms[side] = started.elapsed().as_secs_f64() * 1e3;
        }
        on.push(ms[0]);
        off.push(ms[1]);
        shares.push((ms[0] - ms[1]) / ms[0]);
    }
    format!(
        "take_columns of 64 random wrist frames (height, width, pixels): {}",
        summary(&mut on, &mut off, &mut shares)
    )
}

fn main() {
    // `cargo bench` passes `--bench`; a number among the arguments is the rounds.
    let rounds = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(10usize);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let dir = tempfile::tempdir().expect("tempdir");
    runtime.block_on(async {
        let store = simulated_store(dir.path()).await;
        let unchecked_store = Store::builder(dir.path().join("store"))
            .with_options(StoreOptions::default().without_projection_checks_for_benchmarks())
            .open()
            .await
            .expect("store");
        let checked = store.snapshot(None).await.expect("snapshot");
        let unchecked = unchecked_store.snapshot(None).await.expect("snapshot");
        println!(
            "store: {} TacUMI frames; {rounds} rounds",
            store.info(None).await.expect("info").frames
        );
        println!("{}", pair_batches(&checked, &unchecked, rounds).await);
        println!("{}", projected_takes(&checked, &unchecked, rounds).await);
    });
}
