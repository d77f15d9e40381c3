//! Write throughput of frames and media, and latency of taking one random frame with all its
//! streams from a store of 100 episodes. `cargo bench -p touchline-store --bench store`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests and benches may fail loudly

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::{Duration, Instant};

use common::{Shape, id, stage, synthetic};
use criterion::{Criterion, Throughput, criterion_group};
use rand::{Rng, SeedableRng};
use touchline_store::{FrameIndex, Store, StreamName, TableName, frames_to_batch, media_to_batch};

const FRAMES_SHAPE: Shape = Shape {
    frames: 1000,
    arms: 1,
    force_sensors: 2,
    streams: &[],
    image_side: 224,
};
const MEDIA_SHAPE: Shape = Shape {
    frames: 100,
    arms: 1,
    force_sensors: 0,
    streams: &["wrist_cam"],
    image_side: 224,
};
const TAKE_SHAPE: Shape = Shape {
    frames: 40,
    arms: 1,
    force_sensors: 2,
    streams: &["wrist_cam", "left_tactile"],
    image_side: 224,
};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

fn writes(c: &mut Criterion) {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::create_local(dir.path()).expect("store");
    rt.block_on(store.init()).expect("init");

    let frames = frames_to_batch(&synthetic("bench-frames", &FRAMES_SHAPE, 1).frames).expect("batch");
    let mut group = c.benchmark_group("write");
    group.sample_size(10);
    group.throughput(Throughput::Bytes(frames.get_array_memory_size() as u64));
    group.bench_function("frames_1000_with_2_force_fields", |b| {
        b.iter(|| {
            rt.block_on(async {
                let mut txn = store.begin().await.expect("begin");
                txn.write_table(TableName::Frames, std::slice::from_ref(&frames))
                    .await
                    .expect("write");
            })
        })
    });
    let media = synthetic("bench-media", &MEDIA_SHAPE, 2);
    let media = media_to_batch(&media.media[0].1).expect("batch");
    group.throughput(Throughput::Bytes(media.get_array_memory_size() as u64));
    group.bench_function("media_100_images_224x224", |b| {
        b.iter(|| {
            rt.block_on(async {
                let mut txn = store.begin().await.expect("begin");
                txn.write_table(
                    TableName::Media(StreamName::new("wrist_cam").expect("stream")),
                    std::slice::from_ref(&media),
                )
                .await
                .expect("write");
            })
        })
    });
    group.finish();
}

fn build_take_store(rt: &tokio::runtime::Runtime, dir: &std::path::Path) -> Store {
    let store = Store::create_local(dir).expect("store");
    rt.block_on(async {
        store.init().await.expect("init");
        for commit in 0..10u32 {
            let episodes: Vec<_> = (0..10u32)
                .map(|k| synthetic(&format!("ep-{commit:02}-{k:02}"), &TAKE_SHAPE, commit * 10 + k))
                .collect();
            let mut txn = store.begin().await.expect("begin");
            stage(&mut txn, &episodes).await.expect("stage");
            txn.commit(format!("batch {commit}")).await.expect("commit");
        }
    });
    store
}

fn random_request(rng: &mut impl Rng) -> (touchline_store::EpisodeId, FrameIndex) {
    let commit = rng.random_range(0..10);
    let k = rng.random_range(0..10);
    (
        id(&format!("ep-{commit:02}-{k:02}")),
        FrameIndex(rng.random_range(0..TAKE_SHAPE.frames)),
    )
}

fn take(c: &mut Criterion) {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tempdir");
    let store = build_take_store(&rt, dir.path());
    let snapshot = rt.block_on(store.snapshot(None)).expect("snapshot");
    let streams = vec![
        StreamName::new("wrist_cam").expect("s"),
        StreamName::new("left_tactile").expect("s"),
    ];
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    // Warm the footer cache the way a long-running server would.
    for _ in 0..200 {
        rt.block_on(snapshot.take(&[random_request(&mut rng)], &streams))
            .expect("take");
    }
    let mut group = c.benchmark_group("take");
    group.bench_function("one_random_frame_with_2_streams_of_100_episodes", |b| {
        b.iter(|| {
            rt.block_on(snapshot.take(&[random_request(&mut rng)], &streams))
                .expect("take")
        })
    });
    group.finish();

    // Percentiles, which criterion does not report.
    let mut latencies: Vec<Duration> = (0..2000)
        .map(|_| {
            let request = random_request(&mut rng);
            let started = Instant::now();
            let sample = rt.block_on(snapshot.take(&[request], &streams)).expect("take");
            let elapsed = started.elapsed();
            assert_eq!(sample[0].media.len(), 2);
            elapsed
        })
        .collect();
    latencies.sort_unstable();
    let pct = |p: f64| latencies[((latencies.len() as f64 - 1.0) * p) as usize];
    println!(
        "take one random frame + 2 media streams, 100 episodes x {} frames, 2000 takes: p50 {:?}, p99 {:?}, max {:?}",
        TAKE_SHAPE.frames,
        pct(0.5),
        pct(0.99),
        latencies[latencies.len() - 1]
    );
}

criterion_group!(benches, writes, take);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
