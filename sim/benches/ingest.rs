//! Ingest throughput (frames/s, MB/s, real-time factor) per system and peak memory for a short
//! and a 10x longer recording. Each measurement runs in a child process so its peak RSS is its
//! own.
//!
//! `cargo bench --workspace --bench ingest`
//!
//! With `TOUCHLINE_BENCH_LEROBOT=dir[,dir...]` it also ingests LeRobot datasets written by the
//! real lerobot library (bench/lerobot_tacumi.py) and only those.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a bench may fail loudly

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_sim::{SimulateOptions, Task, simulate};
use touchline_store::{CollectionSystem, Store};

fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn child(store_dir: &Path, source: &Path) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = Store::builder(store_dir).init_if_missing().open().await.unwrap();
        let started = Instant::now();
        let report = ingest_path(&store, source, None, &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
        let seconds = started.elapsed().as_secs_f64();
        let recorded: f64 = report.episodes.iter().map(|e| e.duration_s).sum();
        println!(
            "{} {} {} {seconds} {} {recorded}",
            report.system.as_str(),
            report.frames(),
            report.bytes,
            peak_rss_kib()
        );
    });
}

fn sources(root: &Path, scale: f64) -> Vec<(String, PathBuf)> {
    let options = SimulateOptions {
        demos_per_task: 1,
        tasks: vec![Task::VaseWiping],
        duration_scale: scale,
        ..Default::default()
    };
    let written = simulate(root, &options).unwrap();
    let pick = |system: CollectionSystem, suffix: &str| {
        written
            .iter()
            .find(|w| w.system == system && w.path.to_string_lossy().ends_with(suffix))
            .map(|w| w.path.clone())
            .unwrap()
    };
    vec![
        (
            "tacumi (LeRobot v3, AV1 + PNG + force)".into(),
            pick(CollectionSystem::TacUmi, "tacumi_demos"),
        ),
        (
            "slam-umi (camera_trajectory.csv)".into(),
            pick(CollectionSystem::SlamUmi, "vase_wiping_00"),
        ),
        (
            "slam-umi (replay buffer, JPEG XL)".into(),
            pick(CollectionSystem::SlamUmi, ".zarr.zip"),
        ),
        (
            "vr-teleop (MCAP, JPEG)".into(),
            pick(CollectionSystem::VrTeleop, "vase_wiping_00"),
        ),
    ]
}

/// Runs one ingest in a child process and prints its row.
fn measure(label: &str, scale: &str, store: &Path, path: &Path) {
    let output = Command::new(std::env::current_exe().unwrap())
        .arg("--child")
        .arg(store)
        .arg(path)
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let text = String::from_utf8_lossy(&output.stdout);
    let fields: Vec<&str> = text.split_whitespace().collect();
    let frames: f64 = fields[1].parse().unwrap();
    let mb = fields[2].parse::<f64>().unwrap() / 1e6;
    let seconds: f64 = fields[3].parse().unwrap();
    let peak = fields[4].parse::<f64>().unwrap() / 1024.0;
    let recorded: f64 = fields[5].parse().unwrap();
    println!(
        "{label:<40} {scale:>5} {frames:>8} {mb:>8.2} {seconds:>7.2} {:>9.0} {:>7.2} {:>8.1}x {peak:>9.0}",
        frames / seconds,
        mb / seconds,
        recorded / seconds
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(at) = args.iter().position(|a| a == "--child") {
        child(Path::new(&args[at + 1]), Path::new(&args[at + 2]));
        return;
    }
    if args.iter().any(|a| a == "--list") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    println!(
        "{:<40} {:>5} {:>8} {:>8} {:>7} {:>9} {:>7} {:>9} {:>9}",
        "source", "scale", "frames", "MB", "s", "frames/s", "MB/s", "realtime", "peak MiB"
    );
    if let Ok(list) = std::env::var("TOUCHLINE_BENCH_LEROBOT") {
        for (i, path) in list.split(',').filter(|p| !p.is_empty()).enumerate() {
            let path = Path::new(path);
            let label = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            measure(&label, "-", &dir.path().join(format!("store-{i}")), path);
        }
        return;
    }
    for scale in [1.0, 10.0] {
        let root = dir.path().join(format!("x{scale}"));
        for (label, path) in sources(&root, scale) {
            let store = root.join(format!("store-{}", label.len()));
            measure(&label, &scale.to_string(), &store, &path);
        }
    }
}
