//! A writer killed at random points of its commits never damages the store, and re-running
//! the same writes converges to the same content.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests and benches may fail loudly

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{Shape, id, stage, synthetic};
use rand::{Rng, SeedableRng};
use touchline_store::{CommitOutcome, Store};

const CHILD_ENV: &str = "TOUCHLINE_CRASH_CHILD_STORE";
const SOURCES: u32 = 8;
/// Big enough that a kill lands in the middle of writing data files as well as between steps.
const SHAPE: Shape = Shape {
    frames: 120,
    arms: 2,
    force_sensors: 2,
    streams: &["wrist_cam"],
    image_side: 16,
};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime")
}

/// The writer: commits sources 0..SOURCES in order, skipping those already present.
#[test]
#[ignore = "child process of `killed_writers_never_damage_the_store`"]
fn crash_child() {
    let Ok(dir) = std::env::var(CHILD_ENV) else { return };
    runtime().block_on(async {
        let store = Store::local(&dir).expect("store");
        for k in 0..SOURCES {
            let episode = synthetic(&format!("ep-{k:02}"), &SHAPE, k);
            if store
                .snapshot(None)
                .await
                .expect("snapshot")
                .manifest()
                .source(&episode.episode.source_sha256)
                .is_some()
            {
                continue;
            }
            let mut txn = store.begin().await.expect("begin");
            stage(&mut txn, &[episode]).await.expect("stage");
            txn.commit(format!("source {k}")).await.expect("commit");
        }
    });
}

fn spawn_child(dir: &std::path::Path) -> std::process::Child {
    Command::new(std::env::current_exe().expect("test binary"))
        .args(["--ignored", "--exact", "crash_child", "--test-threads", "1"])
        .env(CHILD_ENV, dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn child")
}

async fn assert_consistent(store: &Store) -> usize {
    let report = store.verify(None).await.expect("verify runs");
    assert!(report.ok(), "verify after a kill: {:?}", report.problems);
    let snapshot = store.snapshot(None).await.expect("latest version readable");
    let episodes = snapshot.episodes().await.expect("episodes readable");
    for episode in &episodes {
        let frames = snapshot.frames(&episode.id).await.expect("frames readable");
        assert_eq!(frames.len(), SHAPE.frames as usize);
    }
    assert_eq!(snapshot.manifest().sources.len(), episodes.len());
    episodes.len()
}

#[test]
fn killed_writers_never_damage_the_store() {
    let dir = tempfile::tempdir().expect("tempdir");
    let rt = runtime();
    let store = Store::create_local(dir.path()).expect("store");
    rt.block_on(store.init()).expect("init");

    // Calibrate: how long a full uninterrupted run of the writer takes here.
    let calibration_dir = tempfile::tempdir().expect("tempdir");
    let calibration = Store::create_local(calibration_dir.path()).expect("store");
    rt.block_on(calibration.init()).expect("init");
    let started = Instant::now();
    let status = spawn_child(calibration_dir.path()).wait().expect("child runs");
    assert!(status.success());
    let full_run = started.elapsed();

    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let mut kills = 0;
    let mut previous = 0;
    for _ in 0..20 {
        let mut child = spawn_child(dir.path());
        // Kill somewhere inside one run (process start-up included).
        let delay = rng.random_range(0..full_run.as_millis().max(20) as u64 / 2);
        std::thread::sleep(Duration::from_millis(delay));
        if child.try_wait().expect("poll child").is_none() {
            child.kill().expect("kill");
            kills += 1;
        }
        let _ = child.wait();
        let fresh = Store::create_local(dir.path()).expect("store");
        let now = rt.block_on(assert_consistent(&fresh));
        assert!(now >= previous, "committed episodes were lost: {previous} -> {now}");
        previous = now;
    }
    assert!(kills > 8, "only {kills} children were killed mid-run");

    // Re-running the same writes converges: every source exactly once.
    let status = spawn_child(dir.path()).wait().expect("child runs");
    assert!(status.success());
    let fresh = Store::create_local(dir.path()).expect("store");
    assert_eq!(rt.block_on(assert_consistent(&fresh)), SOURCES as usize);
    let snapshot = rt.block_on(fresh.snapshot(None)).expect("snapshot");
    for k in 0..SOURCES {
        let frames = rt
            .block_on(snapshot.frames(&id(&format!("ep-{k:02}"))))
            .expect("frames");
        assert_eq!(frames, synthetic(&format!("ep-{k:02}"), &SHAPE, k).frames);
    }
    // A repeated commit of an ingested source is a no-op.
    let mut txn = rt.block_on(fresh.begin()).expect("begin");
    rt.block_on(stage(&mut txn, &[synthetic("ep-03", &SHAPE, 3)]))
        .expect("stage");
    let outcome = rt.block_on(txn.commit("again")).expect("commit");
    assert!(matches!(outcome, CommitOutcome::AlreadyPresent { .. }), "{outcome:?}");

    // gc collects what the killed writers left, and the store still verifies.
    let gc = rt.block_on(fresh.gc(Duration::ZERO, false)).expect("gc");
    let verify = rt.block_on(fresh.verify(None)).expect("verify");
    assert!(verify.ok(), "{:?}", verify.problems);
    let referenced: usize = gc.referenced_files;
    let on_disk = walk(&dir.path().join("data"));
    assert_eq!(
        on_disk,
        referenced,
        "after gc only referenced files remain ({} removed)",
        gc.removed.len()
    );
}

fn walk(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .flatten()
                .map(|e| if e.path().is_dir() { walk(&e.path()) } else { 1 })
                .sum()
        })
        .unwrap_or(0)
}
