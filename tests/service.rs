//! The HTTP service over a store that ingest filled: a real server on a loopback port.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::path::Path;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_store::Store;

async fn get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    stream
        .write_all(format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    let status = response
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let body = response.split("\r\n\r\n").nth(1).unwrap_or("").to_owned();
    (status, body)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn info_episodes_and_dashboard_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::create_local(dir.path()).unwrap();
    store.init().await.unwrap();
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("ingest/tests/fixtures/vr_teleop/clean");
    let report = ingest_path(&store, &bag, None, &IngestConfig::default(), &NoProgress)
        .await
        .unwrap();
    assert_eq!(report.version, Some(1));
    let again = ingest_path(&store, &bag, None, &IngestConfig::default(), &NoProgress)
        .await
        .unwrap();
    assert!(again.already_present, "the same bytes twice are a no-op");
    assert_eq!(store.latest_version().await.unwrap(), 1);

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(touchline_api::serve(listener, store.clone()));

    let (status, body) = get(addr, "/health").await;
    assert_eq!((status, body.as_str()), (200, "ok"));
    let (status, body) = get(addr, "/v1/info").await;
    assert_eq!(status, 200);
    let info: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(info["episodes"], 1);
    assert_eq!(info["frames"], 61);
    assert_eq!(info["systems"]["vr-teleop"], 1);
    assert_eq!(info["media"]["wrist_cam"], 61);
    let (status, body) = get(addr, "/v1/episodes").await;
    assert_eq!(status, 200);
    let episodes: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(episodes["episodes"][0]["task"], "vase wiping");
    let (status, body) = get(addr, "/v1/info?version=0").await;
    assert_eq!(status, 200);
    assert!(body.contains("\"episodes\":0"), "{body}");
    let (status, body) = get(addr, "/v1/info?version=9").await;
    assert_eq!(status, 404);
    assert!(body.contains("version 9 does not exist"), "{body}");
    let (status, body) = get(addr, "/dashboard").await;
    assert_eq!(status, 200);
    assert!(
        body.contains("<td>vr-teleop</td><td>vase wiping</td><td>1</td><td>1</td>"),
        "{body}"
    );
}

/// One `GET /health` on a fresh connection from a plain thread (outside the runtime, as a
/// load balancer probes): how long until the whole answer is in.
fn probe(addr: std::net::SocketAddr) -> std::time::Duration {
    use std::io::{Read, Write};
    let started = std::time::Instant::now();
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream
        .write_all(b"GET /health HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    assert!(
        response.starts_with("HTTP/1.1 200") && response.ends_with("ok"),
        "{response}"
    );
    started.elapsed()
}

/// CPU work (reading and decoding recordings, assembling batches) runs off the runtime's
/// worker threads: with ingests and a batch stream busy on a 2-worker runtime, the server
/// still answers a health probe at once. Were any of them on a worker, both workers would be
/// held for whole episodes and batches (hundreds of milliseconds to seconds).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_runtime_answers_while_an_ingest_and_a_batch_stream_run() {
    use futures::StreamExt as _;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    let dir = tempfile::tempdir().unwrap();
    let store = Store::create_local(dir.path().join("store")).unwrap();
    store.init().await.unwrap();
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("ingest/tests/fixtures");
    ingest_path(
        &store,
        &fixtures.join("lerobot/v30"),
        None,
        &IngestConfig::default(),
        &NoProgress,
    )
    .await
    .unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    // Episodes of a few seconds each, so that a reader holding a worker would hold it for
    // whole seconds.
    let options = touchline_sim::SimulateOptions {
        demos_per_task: 1,
        tasks: vec![touchline_sim::Task::VaseWiping],
        duration_scale: 3.0,
        ..Default::default()
    };
    let recordings = dir.path().join("recordings");
    let written = tokio::task::spawn_blocking(move || touchline_sim::simulate(&recordings, &options).unwrap())
        .await
        .unwrap();

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(touchline_api::serve(listener, store.clone()));
    tokio::task::spawn_blocking(move || probe(addr)).await.unwrap();

    let done = Arc::new(AtomicBool::new(false));
    let ingest = tokio::spawn({
        let (store, done) = (store.clone(), Arc::clone(&done));
        async move {
            // All at once, as uploads arrive: more ingests than worker threads.
            let ingests: Vec<_> = written
                .iter()
                .map(|w| {
                    let (store, path) = (store.clone(), w.path.clone());
                    tokio::spawn(async move {
                        ingest_path(&store, &path, None, &IngestConfig::default(), &NoProgress)
                            .await
                            .unwrap()
                    })
                })
                .collect();
            for ingest in ingests {
                ingest.await.unwrap();
            }
            done.store(true, Ordering::SeqCst);
        }
    });
    let batches = Arc::new(AtomicUsize::new(0));
    let stream = tokio::spawn({
        let (done, batches) = (Arc::clone(&done), Arc::clone(&batches));
        async move {
            let spec = touchline_transforms::PairSpec {
                batch_size: 16,
                ..Default::default()
            };
            let sampler = Arc::new(touchline_transforms::PairSampler::new(snapshot, spec).await.unwrap());
            let mut epoch = 0;
            while !done.load(Ordering::SeqCst) {
                let mut epoch_batches = Box::pin(sampler.epoch_stream(epoch, 0, 1, 4).unwrap());
                while let Some(batch) = epoch_batches.next().await {
                    batch.unwrap();
                    batches.fetch_add(1, Ordering::SeqCst);
                }
                epoch += 1;
            }
        }
    });
    let prober = std::thread::spawn({
        let done = Arc::clone(&done);
        move || {
            let mut latencies = Vec::new();
            while !done.load(Ordering::SeqCst) {
                latencies.push(probe(addr));
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            latencies
        }
    });
    ingest.await.unwrap();
    stream.await.unwrap();
    let mut latencies = tokio::task::spawn_blocking(move || prober.join().unwrap())
        .await
        .unwrap();
    latencies.sort();
    let (median, max) = (latencies[latencies.len() / 2], latencies[latencies.len() - 1]);
    assert!(
        latencies.len() >= 20 && batches.load(Ordering::SeqCst) >= 4,
        "the probes must overlap the work: {} probes, {} batches",
        latencies.len(),
        batches.load(Ordering::SeqCst)
    );
    assert!(
        median < std::time::Duration::from_millis(20) && max < std::time::Duration::from_millis(250),
        "health probes took median {median:?}, max {max:?} over {} probes",
        latencies.len()
    );
}
