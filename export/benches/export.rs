//! Export throughput: a LeRobot recording ingested into a fresh store, then exported back as a
//! LeRobot v3.0 dataset, with the recorded videos re-muxed (the default), with the training
//! copies as PNG images (`--image-size training`) and with them encoded as AV1 in process
//! (`--image-size training --encode av1`: the encode path). Prints the store bytes each table took,
//! the ingest time, and per export the seconds, the real-time factor (recording seconds /
//! export seconds), frames/s and the bytes of the exported videos against the source's.
//!
//! `cargo bench --workspace --bench export`
//!
//! With `TOUCHLINE_BENCH_LEROBOT=dir[,dir...]` it exports those LeRobot datasets (written by
//! the real lerobot library, bench/lerobot_tacumi.py); else the committed fixture
//! ingest/tests/fixtures/lerobot_real. `TOUCHLINE_BENCH_RUNS` exports each that many times.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a bench may fail loudly

use std::path::{Path, PathBuf};
use std::time::Instant;

use touchline_export::{Encode, ExportOptions, ImageSize, export_lerobot};
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_store::Store;

/// Bytes of the files under `dir` (recursively), 0 where it does not exist.
fn bytes_under(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| {
            let path = e.path();
            if path.is_dir() {
                bytes_under(&path)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            }
        })
        .sum()
}

/// Bytes of the store's data files per table kind: `video.*`, `media.*`, the rest.
fn store_tables(store: &Path) -> (u64, u64, u64) {
    let (mut video, mut media, mut other) = (0, 0, 0);
    for entry in std::fs::read_dir(store.join("data")).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let size = bytes_under(&entry.path());
        if name.starts_with("video.") {
            video += size;
        } else if name.starts_with("media.") {
            media += size;
        } else {
            other += size;
        }
    }
    (video, media, other)
}

fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

fn main() {
    // `cargo bench` passes `--bench`; this harness takes no arguments of its own.
    let sources: Vec<PathBuf> = match std::env::var("TOUCHLINE_BENCH_LEROBOT") {
        Ok(list) => list.split(',').map(PathBuf::from).collect(),
        Err(_) => vec![Path::new(env!("CARGO_MANIFEST_DIR")).join("../ingest/tests/fixtures/lerobot_real")],
    };
    let runs: usize = std::env::var("TOUCHLINE_BENCH_RUNS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        for source in &sources {
            let scratch = tempfile::tempdir().unwrap();
            let store_dir = scratch.path().join("store");
            let store = Store::builder(&store_dir).init_if_missing().open().await.unwrap();
            let started = Instant::now();
            let report = ingest_path(&store, source, None, &IngestConfig::default(), &NoProgress)
                .await
                .unwrap();
            let ingest_s = started.elapsed().as_secs_f64();
            let recorded: f64 = report.episodes.iter().map(|e| e.duration_s).sum();
            let (video, media, other) = store_tables(&store_dir);
            let source_videos = bytes_under(&source.join("videos"));
            println!("{}", source.display());
            println!(
                "  recording {recorded:.1} s, {} frames, {:.2} MB (videos {:.2} MB); ingest {ingest_s:.2} s",
                report.frames(),
                mb(report.bytes),
                mb(source_videos)
            );
            println!(
                "  store: video.* {:.2} MB ({:.1} % of the store), media.* {:.2} MB, other tables {:.2} MB",
                mb(video),
                100.0 * video as f64 / (video + media + other).max(1) as f64,
                mb(media),
                mb(other)
            );
            let snapshot = store.snapshot(None).await.unwrap();
            for (label, image_size, encode) in [
                ("videos re-muxed", ImageSize::Original, Encode::Png),
                ("training copies as PNG", ImageSize::Training, Encode::Png),
                ("training copies encoded as AV1", ImageSize::Training, Encode::Av1),
            ] {
                let mut seconds = Vec::new();
                let mut last = None;
                for run in 0..runs {
                    let out = scratch.path().join(format!("out-{run}"));
                    let options = ExportOptions {
                        out: out.clone(),
                        overwrite: true,
                        image_size,
                        encode,
                        ..Default::default()
                    };
                    let started = Instant::now();
                    let exported = export_lerobot(&snapshot, &options, &|_, _| {}).await.unwrap();
                    seconds.push(started.elapsed().as_secs_f64());
                    last = Some((exported, bytes_under(&out.join("videos"))));
                }
                let (exported, videos) = last.unwrap();
                seconds.sort_by(f64::total_cmp);
                let best = seconds[0];
                println!(
                    "  export ({label}): {} frames, {:.2}-{:.2} s over {runs} runs, {:.1}x real time, {:.0} frames/s, {:.2} MB written (videos {:.2} MB)",
                    exported.frames,
                    best,
                    seconds[seconds.len() - 1],
                    recorded / best,
                    exported.frames as f64 / best,
                    mb(exported.bytes),
                    mb(videos)
                );
                // The per-frame PSNR check's figures of the encoded streams.
                for note in exported.notes.iter().filter(|n| n.contains("dB PSNR")) {
                    println!("    {note}");
                }
            }
        }
    });
}
