//! The service stays responsive while ingests and batch streams run: its own test binary,
//! so that no other test competes for the cores while it measures.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use futures::StreamExt as _;
use touchline_api::ServiceConfig;
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_transforms::PairSpec;

use support::{fixtures, new_store, serve_fresh};

/// One `GET /healthz` on a fresh connection from a plain thread (outside the runtime, as a
/// load balancer probes): how long until the whole answer is in.
fn probe(addr: std::net::SocketAddr) -> std::time::Duration {
    use std::io::{Read, Write};
    let started = std::time::Instant::now();
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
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
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    let dir = tempfile::tempdir().unwrap();
    let store = new_store(&dir.path().join("store")).await;
    ingest_path(
        &store,
        &fixtures().join("lerobot/v30"),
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

    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", ServiceConfig::default()).await;
    let addr = server.addr;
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
            let spec = PairSpec {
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
    let at = |q: f64| latencies[((latencies.len() - 1) as f64 * q) as usize];
    let (median, p95, max) = (at(0.5), at(0.95), at(1.0));
    assert!(
        latencies.len() >= 20 && batches.load(Ordering::SeqCst) >= 4,
        "the probes must overlap the work: {} probes, {} batches",
        latencies.len(),
        batches.load(Ordering::SeqCst)
    );
    // Quantiles, not the maximum: another process on the machine (a parallel build) can
    // delay a probe or two by a few hundred ms, while readers on the workers would hold
    // both workers for whole episodes and delay most probes during the work.
    assert!(
        median < std::time::Duration::from_millis(20) && p95 < std::time::Duration::from_millis(100),
        "health probes took median {median:?}, p95 {p95:?} (max {max:?}) over {} probes",
        latencies.len()
    );
    server.stop().await;
}
