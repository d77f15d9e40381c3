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

use common::backend::{Backend, TestStore, backends, s3};
use common::{Shape, id, stage, synthetic};
use futures::TryStreamExt;
use object_store::ObjectStore;
use rand::{Rng, SeedableRng};
use touchline_store::{CommitOutcome, S3Settings, Store, StoreLocation};

/// The two process tests time their kills by a calibration run: they must not share the
/// machine with each other.
static ALONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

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

/// The writer: commits sources 0..SOURCES in order, skipping those already present.
#[test]
#[ignore = "child process of `killed_writers_never_damage_the_store`"]
fn crash_child() {
    let Ok(location) = std::env::var(CHILD_ENV) else { return };
    touchline_testkit::current_thread_runtime().block_on(async {
        let store = open_spec(&location).await;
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

/// Writers to kill mid-run: 8 by default, `TOUCHLINE_CRASH_KILLS` for a stress run
/// (docs/RELIABILITY.md has the figures of a run with 200).
fn kill_points() -> usize {
    std::env::var("TOUCHLINE_CRASH_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8)
}

/// The children's temporary folder: spools must not land there (a killed writer's would be
/// out of `gc`'s reach), so the test checks it stays empty.
fn child_tmp(test: &TestStore) -> std::path::PathBuf {
    match &test.location {
        StoreLocation::Local(dir) => dir.with_extension("tmp"),
        StoreLocation::S3 { prefix, .. } => std::env::temp_dir().join(prefix.replace('/', "-")),
    }
}

/// A child's store, from the location it was given (S3 settings from the AWS environment).
async fn open_spec(location: &str) -> Store {
    let location = StoreLocation::parse(location).expect("location");
    Store::builder(&location)
        .with_s3(S3Settings::default())
        .open()
        .await
        .expect("store")
}

/// The command of a child process writing to `test`'s store: its location in `variable`
/// (with `prefix:` before it), and for S3 the AWS environment that reaches the server.
fn child_command(test: &TestStore, name: &str, variable: &str, prefix: &str) -> Command {
    let mut command = Command::new(std::env::current_exe().expect("test binary"));
    command
        .args(["--ignored", "--exact", name, "--test-threads", "1"])
        .env(variable, format!("{prefix}{}", test.location.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    if test.backend == Backend::S3 {
        command.envs(s3::server(name).expect("server").env());
    }
    command
}

fn spawn_child(test: &TestStore) -> std::process::Child {
    let tmp = child_tmp(test);
    std::fs::create_dir_all(&tmp).expect("child TMPDIR");
    child_command(test, "crash_child", CHILD_ENV, "")
        .env("TMPDIR", &tmp)
        .spawn()
        .expect("spawn child")
}

/// The objects under `prefix` (data files; on a local store the directory's files).
async fn count_objects(test: &TestStore, prefix: &str) -> usize {
    let listed: Vec<_> = test
        .raw
        .list(Some(&object_store::path::Path::from(prefix)))
        .try_collect()
        .await
        .expect("list");
    listed.len()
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
    let _alone = ALONE.lock();
    let rt = touchline_testkit::current_thread_runtime();
    // Rounds of 20 runs on a fresh store each, until the wanted number of writers were killed
    // mid-run: once a store holds every source a writer has little left to be killed in.
    for backend in backends("killed_writers_never_damage_the_store") {
        let wanted = kill_points();
        let (mut kills, mut runs, mut debris, mut rounds) = (0, 0, 0, 0);
        while kills < wanted {
            let (killed, left) = crash_round(&rt, backend, calibrate(&rt, backend), 7 + rounds as u64);
            kills += killed;
            debris += left;
            runs += 20;
            rounds += 1;
            // A fifth of the runs is the floor seen here: fewer means kills stopped landing.
            assert!(
                kills * 6 > runs,
                "{backend:?}: only {kills} of {runs} writers were killed mid-run"
            );
        }
        eprintln!(
            "{backend:?}: {kills} of {runs} writers killed mid-run over {rounds} rounds, leaving {debris} spool or unreferenced files for gc: 0 corrupt versions, 0 lost episodes"
        );
    }
}

/// How long a full uninterrupted run of the writer takes here, now (measured per round: the
/// machine's load moves).
fn calibrate(rt: &tokio::runtime::Runtime, backend: Backend) -> Duration {
    let (calibration, _store) = rt.block_on(TestStore::new(backend));
    let started = Instant::now();
    let status = spawn_child(&calibration).wait().expect("child runs");
    assert!(status.success());
    let full_run = started.elapsed();
    let _ = std::fs::remove_dir_all(child_tmp(&calibration));
    full_run
}

/// Twenty runs of the writer on a fresh store, each killed at a random point (when it has not
/// finished); after each, every version verifies and no committed episode is lost. Then a
/// re-run converges and `gc` leaves only referenced files. Returns the kills and the files
/// the killed writers left (spools, unreferenced data files) that `gc` removed.
fn crash_round(rt: &tokio::runtime::Runtime, backend: Backend, full_run: Duration, seed: u64) -> (usize, usize) {
    let (dir, _store) = rt.block_on(TestStore::new(backend));
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut kills = 0;
    let mut previous = 0;
    for _ in 0..20 {
        let mut child = spawn_child(&dir);
        // Kill somewhere inside one run (process start-up included).
        let delay = rng.random_range(0..full_run.as_millis().max(20) as u64 / 2);
        std::thread::sleep(Duration::from_millis(delay));
        if child.try_wait().expect("poll child").is_none() {
            child.kill().expect("kill");
            kills += 1;
        }
        let _ = child.wait();
        let fresh = rt.block_on(dir.reopen());
        let now = rt.block_on(assert_consistent(&fresh));
        assert!(now >= previous, "committed episodes were lost: {previous} -> {now}");
        previous = now;
    }

    // Re-running the same writes converges: every source exactly once.
    let status = spawn_child(&dir).wait().expect("child runs");
    assert!(status.success());
    let fresh = rt.block_on(dir.reopen());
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
    let stored = rt.block_on(count_objects(&dir, "data"));
    assert_eq!(
        stored,
        referenced,
        "{backend:?}: after gc only referenced files remain ({} removed)",
        gc.removed.len()
    );
    match &dir.location {
        StoreLocation::Local(root) => {
            assert_eq!(walk(&root.join("_staging")), 0, "gc removes the killed writers' spools");
            assert_eq!(walk(&child_tmp(&dir)), 0, "nothing was spooled outside the store");
        }
        // A writer to S3 spools in its temporary folder (a killed one's spool stays there for
        // the OS to clean); an upload killed half-way is an incomplete multipart upload that
        // no listing shows and no version references (docs/SCALING.md: the lifecycle rule).
        StoreLocation::S3 { .. } => {}
    }
    let _ = std::fs::remove_dir_all(child_tmp(&dir));
    (kills, gc.removed.len())
}

const COMPACT_ENV: &str = "TOUCHLINE_COMPACT_CHILD_STORE";
/// Episodes of the compaction test's store, and how many of them are deleted.
const COMPACT_EPISODES: u32 = 8;

/// The compaction: every deleted episode's rows, whatever their age.
#[test]
#[ignore = "child process of `killed_compactions_never_damage_the_store`"]
fn compact_child() {
    let Ok(location) = std::env::var(COMPACT_ENV) else {
        return;
    };
    touchline_testkit::current_thread_runtime().block_on(async {
        let store = open_spec(&location).await;
        let request = touchline_store::CompactRequest {
            older_than: Duration::ZERO,
            ..Default::default()
        };
        touchline_store::compact(&store, &request).await.expect("compact");
    });
}

/// A store of `COMPACT_EPISODES` episodes in one commit, all but every fourth deleted; the
/// live ones' ids.
async fn compactable(store: &Store) -> Vec<String> {
    let mut txn = store.begin().await.expect("begin");
    let episodes: Vec<_> = (0..COMPACT_EPISODES)
        .map(|k| synthetic(&format!("ep-{k:02}"), &SHAPE, k))
        .collect();
    stage(&mut txn, &episodes).await.expect("stage");
    txn.commit("episodes").await.expect("commit");
    let (live, gone): (Vec<String>, Vec<String>) = episodes
        .iter()
        .map(|e| e.episode.id.to_string())
        .partition(|id| id.ends_with("00") || id.ends_with("04"));
    let request = touchline_store::EditRequest {
        selection: touchline_store::EpisodeSelection {
            episodes: gone,
            ..Default::default()
        },
        edit: touchline_store::EpisodeEdit::Delete,
        reason: Some("crash test".into()),
        author: None,
        all: false,
        dry_run: false,
    };
    touchline_store::edit_episodes(store, &request).await.expect("delete");
    live
}

/// After a compaction killed anywhere: the version is the one before or the compaction's,
/// every version verifies, the live episodes read whole.
async fn assert_compaction_consistent(store: &Store, base: u64, live: &[String]) -> u64 {
    let latest = store.latest_version().await.expect("latest");
    assert!(
        latest == base || latest == base + 1,
        "version {latest} after base {base}"
    );
    let report = store.verify(None).await.expect("verify runs");
    assert!(report.ok(), "verify after a killed compaction: {:?}", report.problems);
    let snapshot = store.snapshot(None).await.expect("snapshot");
    let mut ids: Vec<String> = snapshot
        .episodes()
        .await
        .expect("episodes")
        .iter()
        .map(|e| e.id.to_string())
        .collect();
    ids.sort();
    assert_eq!(ids, live);
    for id in live {
        let frames = snapshot
            .frames(&touchline_store::EpisodeId::new(id.as_str()).expect("id"))
            .await;
        assert_eq!(frames.expect("frames").len(), SHAPE.frames as usize);
    }
    latest
}

#[test]
fn killed_compactions_never_damage_the_store() {
    let _alone = ALONE.lock();
    let rt = touchline_testkit::current_thread_runtime();
    for backend in backends("killed_compactions_never_damage_the_store") {
        let spawn = |test: &TestStore| {
            child_command(test, "compact_child", COMPACT_ENV, "")
                .spawn()
                .expect("spawn")
        };
        // How long one whole compaction takes here, now.
        let (calibration, store) = rt.block_on(TestStore::new(backend));
        rt.block_on(compactable(&store));
        let started = Instant::now();
        assert!(spawn(&calibration).wait().expect("child runs").success());
        let full_run = started.elapsed();
        let mut rng = rand::rngs::StdRng::seed_from_u64(13);
        let (mut kills, mut runs) = (0, 0);
        while kills < kill_points().min(6) && runs < 40 {
            runs += 1;
            let (test, store) = rt.block_on(TestStore::new(backend));
            let mut live = rt.block_on(compactable(&store));
            live.sort();
            let base = rt.block_on(store.latest_version()).expect("latest");
            let mut child = spawn(&test);
            std::thread::sleep(Duration::from_millis(
                rng.random_range(0..full_run.as_millis().max(20) as u64),
            ));
            if child.try_wait().expect("poll").is_none() {
                child.kill().expect("kill");
                kills += 1;
            }
            let _ = child.wait();
            rt.block_on(assert_compaction_consistent(&rt.block_on(test.reopen()), base, &live));
            // Run again to the end: compacted once, and gc leaves only what is referenced.
            assert!(spawn(&test).wait().expect("child runs").success());
            let fresh = rt.block_on(test.reopen());
            assert_eq!(rt.block_on(assert_compaction_consistent(&fresh, base, &live)), base + 1);
            let gc = rt.block_on(fresh.gc(Duration::ZERO, false)).expect("gc");
            assert_eq!(
                rt.block_on(count_objects(&test, "data")),
                gc.referenced_files,
                "{backend:?}"
            );
        }
        assert!(
            kills > 0,
            "{backend:?}: no compaction was killed mid-run in {runs} runs"
        );
        eprintln!("{backend:?}: {kills} of {runs} compactions killed mid-run: 0 corrupt versions, 0 lost episodes");
    }
}

const WRITER_ENV: &str = "TOUCHLINE_WRITER_CHILD";
const WRITERS: u32 = 8;
const SOURCES_PER_WRITER: u32 = 3;

/// One of the concurrent writers: commits its own sources, one transaction each.
#[test]
#[ignore = "child process of `concurrent_writer_processes_and_readers_lose_nothing`"]
fn writer_child() {
    let Ok(spec) = std::env::var(WRITER_ENV) else { return };
    let (k, location) = spec.split_once(':').expect("k:location");
    let k: u32 = k.parse().expect("writer index");
    touchline_testkit::current_thread_runtime().block_on(async {
        let store = open_spec(location).await;
        for s in 0..SOURCES_PER_WRITER {
            let n = k * SOURCES_PER_WRITER + s;
            let mut txn = store.begin().await.expect("begin");
            stage(&mut txn, &[synthetic(&format!("w{k}-{s}"), &SHAPE, n)])
                .await
                .expect("stage");
            txn.commit(format!("writer {k} source {s}")).await.expect("commit");
        }
    });
}

/// Eight writer processes commit at once while this process reads every version as it
/// appears: every read sees a whole version, and every episode lands exactly once.
/// `TOUCHLINE_CONCURRENCY_ROUNDS` repeats it (docs/RELIABILITY.md).
#[test]
fn concurrent_writer_processes_and_readers_lose_nothing() {
    let _alone = ALONE.lock();
    let rounds: usize = std::env::var("TOUCHLINE_CONCURRENCY_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let rt = touchline_testkit::current_thread_runtime();
    for backend in backends("concurrent_writer_processes_and_readers_lose_nothing") {
        let (mut reads, mut versions_read) = (0usize, 0usize);
        for _ in 0..rounds {
            let (dir, _store) = rt.block_on(TestStore::new(backend));
            let mut children: Vec<_> = (0..WRITERS)
                .map(|k| {
                    child_command(&dir, "writer_child", WRITER_ENV, &format!("{k}:"))
                        .spawn()
                        .expect("spawn writer")
                })
                .collect();
            let mut seen = 0u64;
            loop {
                let running = children.iter_mut().any(|c| c.try_wait().expect("poll").is_none());
                let reader = rt.block_on(dir.reopen());
                let latest = rt.block_on(reader.latest_version()).expect("latest");
                if latest > seen {
                    // A version once visible is whole: its episodes and their frames all read.
                    let snapshot = rt.block_on(reader.snapshot(Some(latest))).expect("snapshot");
                    let episodes = rt.block_on(snapshot.episodes()).expect("episodes");
                    assert_eq!(episodes.len() as u64, latest, "one episode per commit");
                    for episode in &episodes {
                        let frames = rt.block_on(snapshot.frames(&episode.id)).expect("frames");
                        assert_eq!(frames.len(), SHAPE.frames as usize);
                        reads += 1;
                    }
                    versions_read += 1;
                    seen = latest;
                }
                if !running {
                    break;
                }
            }
            for child in &mut children {
                assert!(child.wait().expect("writer").success(), "a writer failed");
            }
            let fresh = rt.block_on(dir.reopen());
            assert_eq!(
                rt.block_on(assert_consistent(&fresh)),
                (WRITERS * SOURCES_PER_WRITER) as usize,
                "{backend:?}: every episode landed once"
            );
        }
        eprintln!(
            "{backend:?}: {rounds} rounds of {WRITERS} writer processes: {versions_read} versions read whole, {reads} episode reads, 0 lost"
        );
    }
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
