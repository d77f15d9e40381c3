//! The store on S3 (moto's server on loopback) against the same store on the local disk:
//! latency of `take` (one random frame with two image streams), and commits by 8 concurrent
//! writers (latency of each commit, and the races lost and re-applied). Prints figures.
//! `cargo bench --workspace --bench s3` (needs `pip install "moto[server]"`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // benches may fail loudly

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::{Duration, Instant};

use common::backend::{Backend, TestStore, s3};
use common::{SMALL, Shape, id, stage, synthetic};
use rand::{Rng, SeedableRng};
use touchline_store::{FrameIndex, Store, StreamName};

const TAKE_SHAPE: Shape = Shape {
    frames: 40,
    arms: 1,
    force_sensors: 2,
    streams: &["wrist_cam", "left_tactile"],
    image_side: 224,
};
const COMMITS: u32 = 2;
const PER_COMMIT: u32 = 10;
const TAKES: usize = 400;
const WRITERS: u32 = 8;
const COMMITS_PER_WRITER: u32 = 5;

fn pct(v: &[Duration], p: f64) -> Duration {
    v[((v.len() as f64 - 1.0) * p) as usize]
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

async fn take_latency(backend: Backend) -> Vec<Duration> {
    let (_test, store) = TestStore::new(backend).await;
    for commit in 0..COMMITS {
        let episodes: Vec<_> = (0..PER_COMMIT)
            .map(|k| synthetic(&format!("ep-{commit}-{k}"), &TAKE_SHAPE, commit * PER_COMMIT + k))
            .collect();
        let mut txn = store.begin().await.unwrap();
        stage(&mut txn, &episodes).await.unwrap();
        txn.commit("bench").await.unwrap();
    }
    let snapshot = store.snapshot(None).await.unwrap();
    let streams = [
        StreamName::new("wrist_cam").unwrap(),
        StreamName::new("left_tactile").unwrap(),
    ];
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let mut request = move || {
        (
            id(&format!(
                "ep-{}-{}",
                rng.random_range(0..COMMITS),
                rng.random_range(0..PER_COMMIT)
            )),
            FrameIndex(rng.random_range(0..TAKE_SHAPE.frames)),
        )
    };
    // Footers cached as in a long-running server.
    for _ in 0..50 {
        snapshot.take(&[request()], &streams).await.unwrap();
    }
    let mut out = Vec::with_capacity(TAKES);
    for _ in 0..TAKES {
        let r = request();
        let started = Instant::now();
        let got = snapshot.take(std::slice::from_ref(&r), &streams).await.unwrap();
        out.push(started.elapsed());
        assert_eq!(got.len(), 1);
    }
    out.sort_unstable();
    out
}

/// Eight writers (own handles, as eight processes would have), five commits each, all at once.
async fn commit_latency(backend: Backend) -> (Vec<Duration>, u64, Duration) {
    let (test, _store) = TestStore::new(backend).await;
    let mut handles = Vec::new();
    for _ in 0..WRITERS {
        handles.push(test.reopen().await);
    }
    let started = Instant::now();
    let runs = handles
        .iter()
        .enumerate()
        .map(|(w, store): (usize, &Store)| async move {
            let mut latencies = Vec::new();
            for c in 0..COMMITS_PER_WRITER {
                let n = w as u32 * COMMITS_PER_WRITER + c;
                let mut txn = store.begin().await.unwrap();
                stage(&mut txn, &[synthetic(&format!("w{w}-{c}"), &SMALL, n)])
                    .await
                    .unwrap();
                let t = Instant::now();
                txn.commit("bench").await.unwrap();
                latencies.push(t.elapsed());
            }
            latencies
        });
    let mut all: Vec<Duration> = futures::future::join_all(runs).await.into_iter().flatten().collect();
    let wall = started.elapsed();
    all.sort_unstable();
    let retries = handles.iter().map(Store::commit_retries).sum();
    let latest = test.reopen().await.latest_version().await.unwrap();
    assert_eq!(latest, u64::from(WRITERS * COMMITS_PER_WRITER), "every commit landed");
    (all, retries, wall)
}

fn main() {
    if s3::server("the S3 bench").is_none() {
        return;
    }
    let rt = runtime();
    for backend in [Backend::Local, Backend::S3] {
        let takes = rt.block_on(take_latency(backend));
        println!(
            "take {backend:?}: {TAKES} random frames with 2 streams of 224 x 224 from {} episodes: p50 {:.2?} p99 {:.2?}",
            COMMITS * PER_COMMIT,
            pct(&takes, 0.5),
            pct(&takes, 0.99)
        );
    }
    for backend in [Backend::Local, Backend::S3] {
        let (latencies, retries, wall) = rt.block_on(commit_latency(backend));
        let commits = latencies.len();
        println!(
            "commit {backend:?}: {WRITERS} writers x {COMMITS_PER_WRITER} commits at once: p50 {:.2?} p99 {:.2?} max {:.2?}; {retries} lost races re-applied ({:.2} per commit); {:.1} commits/s",
            pct(&latencies, 0.5),
            pct(&latencies, 0.99),
            latencies[commits - 1],
            retries as f64 / commits as f64,
            commits as f64 / wall.as_secs_f64()
        );
    }
}
