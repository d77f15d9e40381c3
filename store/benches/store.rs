//! Write throughput of frames and media, latency of taking one random frame with all its
//! streams from a store of 100 episodes, and what checking a pair batch's projected reads
//! against their value checksums costs. `cargo bench -p touchline-store --bench store`.

#![allow(
    clippy::too_many_lines,
    missing_docs,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic
)] // tests and benches may fail loudly

#[path = "../tests/common/mod.rs"]
mod common;

use std::collections::HashMap;
use std::time::{Duration, Instant};

use common::{Shape, id, stage, synthetic};
use criterion::{Criterion, Throughput, criterion_group};
use parquet::file::reader::FileReader;
use parquet::file::serialized_reader::{ReadOptionsBuilder, SerializedFileReader};
use rand::{Rng, SeedableRng};
use touchline_store::arrow::array::{AsArray, RecordBatch};
use touchline_store::arrow::datatypes::Float32Type;
use touchline_store::{
    EpisodeId, FrameIndex, Snapshot, Store, StreamName, TableName, VALUE_CHECKSUMS, frames_to_batch, media_to_batch,
};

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
    let store = rt
        .block_on(Store::builder(dir.path()).init_if_missing().open())
        .expect("store");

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
    let store = rt
        .block_on(Store::builder(dir).init_if_missing().open())
        .expect("store");
    rt.block_on(async {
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

/// The floor under `take`: the same pages of every column of `frames` and of each media table
/// read and decompressed by parquet's synchronous low-level page reader, given their offsets
/// (footers and page indexes parsed once beforehand, as the store caches them).
struct FloorFile {
    reader: SerializedFileReader<std::fs::File>,
    /// First row of each row group.
    starts: Vec<u64>,
}

fn floor_files(dir: &std::path::Path, snapshot: &touchline_store::Snapshot) -> HashMap<String, FloorFile> {
    let mut out = HashMap::new();
    for state in snapshot.manifest().tables.values() {
        for file in &state.files {
            let options = ReadOptionsBuilder::new().with_page_index().build();
            let handle = std::fs::File::open(dir.join(&file.path)).expect("open");
            let reader = SerializedFileReader::new_with_options(handle, options).expect("footer");
            let mut starts = Vec::new();
            let mut at = 0u64;
            for rg in reader.metadata().row_groups() {
                starts.push(at);
                at += rg.num_rows() as u64;
            }
            out.insert(file.path.clone(), FloorFile { reader, starts });
        }
    }
    out
}

/// (data file, row) of `request` in each of `tables`.
fn locate(
    snapshot: &touchline_store::Snapshot,
    tables: &[String],
    request: &(touchline_store::EpisodeId, FrameIndex),
) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    for table in tables {
        let state = &snapshot.manifest().tables[&touchline_store::TableName::parse(table).unwrap()];
        for file in &state.files {
            if let Some(span) = file.episodes.iter().find(|s| s.episode == request.0) {
                out.push((file.path.clone(), span.first_row + u64::from(request.1.0)));
            }
        }
    }
    out
}

fn floor_read(files: &HashMap<String, FloorFile>, located: &[(String, u64)]) -> usize {
    floor_read_columns(files, located, |_| true)
}

/// [`floor_read`] of the columns whose top-level name `keep` accepts.
fn floor_read_columns(
    files: &HashMap<String, FloorFile>,
    located: &[(String, u64)],
    keep: impl Fn(&str) -> bool,
) -> usize {
    let mut bytes = 0;
    for (path, row) in located {
        let file = &files[path];
        let rg = file.starts.partition_point(|&s| s <= *row) - 1;
        let row_in_group = (*row - file.starts[rg]) as i64;
        let group = file.reader.get_row_group(rg).expect("row group");
        let offsets = &file.reader.metadata().offset_index().expect("offset index")[rg];
        for (column, index) in offsets.iter().enumerate().take(group.num_columns()) {
            let root = group.metadata().column(column).column_path().parts()[0].as_str();
            if !keep(root) {
                continue;
            }
            let mut pages = group.get_column_page_reader(column).expect("pages");
            let locations = index.page_locations();
            let target = locations.partition_point(|p| p.first_row_index <= row_in_group) - 1;
            let mut data_pages = 0;
            while let Some(meta) = pages.peek_next_page().expect("peek") {
                if meta.is_dict {
                    bytes += pages
                        .get_next_page()
                        .expect("dict")
                        .map(|p| p.buffer().len())
                        .unwrap_or(0);
                    continue;
                }
                if data_pages == target {
                    bytes += pages
                        .get_next_page()
                        .expect("page")
                        .map(|p| p.buffer().len())
                        .unwrap_or(0);
                    break;
                }
                pages.skip_next_page().expect("skip");
                data_pages += 1;
            }
        }
    }
    bytes
}

/// p50 / p99 of `take` and of the floor, interleaved request by request in one run.
fn take_against_floor(_: &mut Criterion) {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tempdir");
    let store = build_take_store(&rt, dir.path());
    let snapshot = rt.block_on(store.snapshot(None)).expect("snapshot");
    let streams = vec![
        StreamName::new("wrist_cam").expect("s"),
        StreamName::new("left_tactile").expect("s"),
    ];
    let tables: Vec<String> = std::iter::once("frames".to_owned())
        .chain(streams.iter().map(|s| TableName::Media(s.clone()).to_string()))
        .collect();
    let files = floor_files(dir.path(), &snapshot);
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    for _ in 0..200 {
        let request = random_request(&mut rng);
        rt.block_on(snapshot.take(std::slice::from_ref(&request), &streams))
            .expect("take");
        floor_read(&files, &locate(&snapshot, &tables, &request));
    }
    let (mut takes, mut floors) = (Vec::new(), Vec::new());
    for _ in 0..2000 {
        let request = random_request(&mut rng);
        let started = Instant::now();
        rt.block_on(snapshot.take(std::slice::from_ref(&request), &streams))
            .expect("take");
        takes.push(started.elapsed());
        let started = Instant::now();
        let bytes = floor_read(&files, &locate(&snapshot, &tables, &request));
        floors.push(started.elapsed());
        assert!(bytes > 2 * 224 * 224 * 3, "the floor decompressed the images");
    }
    takes.sort_unstable();
    floors.sort_unstable();
    let pct = |v: &[Duration], p: f64| v[((v.len() as f64 - 1.0) * p) as usize];
    let ratio = |p: f64| pct(&takes, p).as_secs_f64() / pct(&floors, p).as_secs_f64();
    println!(
        "take vs floor (same pages, parquet page reader), 2000 interleaved: take p50 {:?} p99 {:?}; floor p50 {:?} p99 {:?}; ratio p50 {:.2}x p99 {:.2}x",
        pct(&takes, 0.5),
        pct(&takes, 0.99),
        pct(&floors, 0.5),
        pct(&floors, 0.99),
        ratio(0.5),
        ratio(0.99)
    );
}

/// Frames of one pair batch (the sampler's default `batch_size`).
const PAIR_BATCH: usize = 64;

fn pair_requests(rng: &mut impl Rng) -> Vec<(EpisodeId, FrameIndex)> {
    (0..PAIR_BATCH).map(|_| random_request(rng)).collect()
}

/// What `PairSampler::batch` reads from the store for one batch of `requests`: each stream's
/// pixels and the force fields, each a projection (`take_columns`) checked against the value
/// checksums.
async fn pair_batch_reads(
    snapshot: &Snapshot,
    streams: &[StreamName],
    requests: &[(EpisodeId, FrameIndex)],
) -> Vec<Option<RecordBatch>> {
    let mut out = Vec::new();
    for stream in streams {
        let table = TableName::Media(stream.clone());
        out.extend(
            snapshot
                .take_columns(&table, requests, &["height", "width", "pixels"])
                .await
                .expect("pixels"),
        );
    }
    out.extend(
        snapshot
            .take_columns(&TableName::Frames, requests, &["force_fields"])
            .await
            .expect("force fields"),
    );
    out
}

/// One CRC-32 pass over the values `rows` hold (pixels, force fields): the hashing the
/// checks add to a read.
fn hash_values(rows: &[Option<RecordBatch>]) -> u32 {
    let mut hasher = crc32fast::Hasher::new();
    for batch in rows.iter().flatten() {
        if let Some(pixels) = batch.column_by_name("pixels") {
            hasher.update(pixels.as_binary::<i32>().value(0));
        }
        if let Some(fields) = batch.column_by_name("force_fields") {
            let fields = fields.as_list::<i32>().value(0);
            let values = fields.as_fixed_size_list().values().as_primitive::<Float32Type>();
            hasher.update(values.values().inner().as_slice());
        }
    }
    hasher.finalize()
}

/// The share of a pair batch's reads that the value checksums take, in one run: the reads
/// (which include the checks) against, interleaved batch by batch, the two things the checks
/// add: the `_value_crc32` pages of the same rows read by parquet's page reader (as the floor
/// of `take`) and one CRC-32 pass over the values served. The bound is 5 %; the reads
/// are only part of a batch (actions, noise and assembly come on top), so the share of a
/// whole batch is smaller still. For `take` compare `take_against_floor` of this build and
/// of the build before, alternating.
fn pair_batch_checks(c: &mut Criterion) {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tempdir");
    let store = build_take_store(&rt, dir.path());
    let snapshot = rt.block_on(store.snapshot(None)).expect("snapshot");
    let streams = vec![
        StreamName::new("wrist_cam").expect("s"),
        StreamName::new("left_tactile").expect("s"),
    ];
    let tables: Vec<String> = std::iter::once("frames".to_owned())
        .chain(streams.iter().map(|s| TableName::Media(s.clone()).to_string()))
        .collect();
    let files = floor_files(dir.path(), &snapshot);
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for _ in 0..20 {
        rt.block_on(pair_batch_reads(&snapshot, &streams, &pair_requests(&mut rng)));
    }
    let mut group = c.benchmark_group("pair_batch_reads");
    group.sample_size(20);
    group.bench_function("64_random_frames_2_streams_and_force_fields", |b| {
        b.iter(|| rt.block_on(pair_batch_reads(&snapshot, &streams, &pair_requests(&mut rng))))
    });
    group.finish();

    let (mut reads, mut pages, mut hashes) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..200 {
        let requests = pair_requests(&mut rng);
        let located: Vec<(String, u64)> = requests
            .iter()
            .flat_map(|request| locate(&snapshot, &tables, request))
            .collect();
        let started = Instant::now();
        let rows = rt.block_on(pair_batch_reads(&snapshot, &streams, &requests));
        reads.push(started.elapsed());
        let started = Instant::now();
        let bytes = floor_read_columns(&files, &located, |name| name == VALUE_CHECKSUMS);
        pages.push(started.elapsed());
        assert!(bytes > 0, "the files have value checksums");
        let started = Instant::now();
        std::hint::black_box(hash_values(&rows));
        hashes.push(started.elapsed());
    }
    for v in [&mut reads, &mut pages, &mut hashes] {
        v.sort_unstable();
    }
    let p50 = |v: &[Duration]| v[v.len() / 2];
    let share = (p50(&pages) + p50(&hashes)).as_secs_f64() / p50(&reads).as_secs_f64();
    println!(
        "pair batch reads ({PAIR_BATCH} random frames: 2 streams' pixels + force fields), 200 interleaved: reads p50 {:?}; value-checksum pages p50 {:?}, CRC-32 of the values p50 {:?}: the checks {:.1} % of the reads",
        p50(&reads),
        p50(&pages),
        p50(&hashes),
        share * 100.0
    );
}

criterion_group!(benches, writes, take, take_against_floor, pair_batch_checks);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
