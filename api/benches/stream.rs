//! The batch stream over loopback, printed as figures (not a timed test):
//!
//! `cargo bench -p touchline-api --bench stream [-- --load SECONDS]`
//!
//! 1. samples/s and MB/s of `POST /v1/batches` for batches of 64 with a wrist view and two
//!    tactile images at 224 x 224 and a 16-step chunk, for 1 and 4 concurrent clients,
//!    beside a raw loopback TCP copy of as many bytes (the ceiling) and the sampler alone;
//! 2. backpressure: a client reading one batch a second holds the server's memory flat, and
//!    a client that goes away stops the work for it;
//! 3. with `--load S`: 16 concurrent batch streams and 4 uploads for S seconds (60 in the
//!    issue): errors and the process's peak memory.

#![allow(
    clippy::too_many_lines,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    missing_docs
)] // a bench may fail loudly

use std::time::{Duration, Instant};

use futures::StreamExt as _;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use touchline_api::{BatchRequest, Cursor, Role, Service, ServiceConfig};
use touchline_store::{CollectionSystem, Store, StreamName};
use touchline_transforms::{DrawOptions, PairSpec, draw_pairs};

fn rss_kib(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

fn spec() -> PairSpec {
    let mut spec = PairSpec {
        batch_size: 64,
        image_side: Some(224),
        streams: ["wrist_cam", "left_tactile", "right_tactile"]
            .iter()
            .map(|s| StreamName::new((*s).to_owned()).unwrap())
            .collect(),
        ..Default::default()
    };
    spec.chunk.horizon = 16;
    spec.episodes.systems = vec![CollectionSystem::TacUmi];
    spec
}

async fn read_all(response: reqwest::Response) -> (usize, usize) {
    let batches: usize = response
        .headers()
        .get("x-touchline-batches")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let mut bytes = 0;
    let mut body = response.bytes_stream();
    while let Some(chunk) = body.next().await {
        bytes += chunk.unwrap().len();
    }
    (batches, bytes)
}

/// A raw loopback TCP copy of `bytes` over `connections` connections at once: MB/s.
async fn tcp_ceiling(bytes: usize, connections: usize) -> f64 {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let per = bytes / connections;
    let server = tokio::spawn(async move {
        let mut sends = Vec::new();
        for _ in 0..connections {
            let (mut socket, _) = listener.accept().await.unwrap();
            sends.push(tokio::spawn(async move {
                let chunk = vec![7u8; 1 << 16];
                let mut left = per;
                while left > 0 {
                    let n = left.min(chunk.len());
                    socket.write_all(&chunk[..n]).await.unwrap();
                    left -= n;
                }
            }));
        }
        for s in sends {
            s.await.unwrap();
        }
    });
    let started = Instant::now();
    let reads: Vec<_> = (0..connections)
        .map(|_| {
            tokio::spawn(async move {
                let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
                let mut buffer = vec![0u8; 1 << 16];
                let mut got = 0;
                while got < per {
                    let n = socket.read(&mut buffer).await.unwrap();
                    if n == 0 {
                        break;
                    }
                    got += n;
                }
                got
            })
        })
        .collect();
    let mut total = 0;
    for r in reads {
        total += r.await.unwrap();
    }
    server.await.unwrap();
    total as f64 / 1e6 / started.elapsed().as_secs_f64()
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let load_s: Option<u64> = args
        .iter()
        .position(|a| a == "--load")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok());
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = Store::builder(&store_dir).init_if_missing().open().await.unwrap();
    let recordings = dir.path().join("recordings");
    let options = touchline_sim::SimulateOptions {
        demos_per_task: 2,
        duration_scale: 2.0,
        ..Default::default()
    };
    let written = {
        let recordings = recordings.clone();
        tokio::task::spawn_blocking(move || touchline_sim::simulate(&recordings, &options).unwrap())
            .await
            .unwrap()
    };
    let mut uploads = Vec::new();
    for w in &written {
        if w.system == CollectionSystem::TacUmi {
            touchline_ingest::ingest_path(
                &store,
                &w.path,
                None,
                &Default::default(),
                &touchline_ingest::NoProgress,
            )
            .await
            .unwrap();
        } else if w.path.extension().is_some_and(|e| e == "mcap") || w.path.is_file() {
            uploads.push(w.path.clone());
        }
    }
    let frames: u64 = store.info(None).await.unwrap().frames;
    let service = Service::open(
        store.clone(),
        dir.path().join("service"),
        &format!("sqlite://{}", dir.path().join("service.db").display()),
        ServiceConfig::default(),
        Default::default(),
    )
    .await
    .unwrap();
    let token = service.db().create_token("bench", Role::Admin).await.unwrap().token;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(touchline_api::serve(listener, service.clone(), std::future::pending()));
    let client = touchline_client::Client::new(&base, &token).unwrap();
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    println!(
        "store: {frames} TacUMI frames; {cores} cores; batches of 64: wrist + 2 tactile at 224 x 224, 16-step chunk, force fields, negatives"
    );

    // The sampler is fitted on the first request for a spec; time the streams after it.
    let request = |cursor: Cursor| BatchRequest { spec: spec(), cursor };
    read_all(
        client
            .batch_bytes(&request(Cursor {
                limit: Some(1),
                ..Cursor::default()
            }))
            .await
            .unwrap(),
    )
    .await;

    let snapshot = store.snapshot(None).await.unwrap();
    let alone = draw_pairs(snapshot, spec(), &DrawOptions::default(), None)
        .await
        .unwrap();
    println!(
        "sampler alone (no HTTP): {} batches, {:.0} samples/s, {:.0} MB/s",
        alone.batches, alone.samples_per_s, alone.mb_per_s
    );
    for clients in [1usize, 4] {
        let started = Instant::now();
        let streams: Vec<_> = (0..clients)
            .map(|rank| {
                let client = client.clone();
                let request = request(Cursor {
                    rank,
                    world_size: clients,
                    ..Cursor::default()
                });
                tokio::spawn(async move { read_all(client.batch_bytes(&request).await.unwrap()).await })
            })
            .collect();
        let (mut batches, mut bytes) = (0, 0);
        for s in streams {
            let (b, n) = s.await.unwrap();
            batches += b;
            bytes += n;
        }
        let seconds = started.elapsed().as_secs_f64();
        let mb_s = bytes as f64 / 1e6 / seconds;
        let ceiling = tcp_ceiling(bytes, clients).await;
        println!(
            "{clients} client(s): {batches} batches, {:.0} samples/s, {mb_s:.0} MB/s over HTTP; raw TCP copy of {:.0} MB: {ceiling:.0} MB/s ({:.0} % of the ceiling)",
            (batches * 64) as f64 / seconds,
            bytes as f64 / 1e6,
            100.0 * mb_s / ceiling
        );
    }

    // Backpressure: one batch a second for ten seconds.
    let before = rss_kib("VmRSS:");
    let response = client.batch_bytes(&request(Cursor::default())).await.unwrap();
    let mut body = response.bytes_stream();
    let mut peak = before;
    let mut read = 0;
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(10) {
        if let Some(chunk) = body.next().await {
            read += chunk.unwrap().len();
        }
        peak = peak.max(rss_kib("VmRSS:"));
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    drop(body);
    tokio::time::sleep(Duration::from_secs(1)).await;
    let metrics = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let open = metrics
        .lines()
        .find(|l| l.starts_with("touchline_batch_streams_open "))
        .unwrap_or("?")
        .to_owned();
    println!(
        "slow client (reads a piece every 200 ms for 10 s, {:.0} MB read): RSS {} -> peak {} MiB; after it left: {open}",
        read as f64 / 1e6,
        before / 1024,
        peak / 1024
    );

    if let Some(seconds) = load_s {
        let deadline = Instant::now() + Duration::from_secs(seconds);
        let errors = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let samples = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let mut tasks = Vec::new();
        for i in 0..16 {
            let (client, errors, samples) = (client.clone(), errors.clone(), samples.clone());
            tasks.push(tokio::spawn(async move {
                let mut epoch = 0;
                while Instant::now() < deadline {
                    let request = BatchRequest {
                        spec: spec(),
                        cursor: Cursor {
                            epoch,
                            rank: i % 4,
                            world_size: 4,
                            ..Cursor::default()
                        },
                    };
                    match client.batches(&request).await {
                        Ok(mut stream) => {
                            while let Some(batch) = stream.next().await {
                                match batch {
                                    Ok(b) => {
                                        samples.fetch_add(b.num_rows(), std::sync::atomic::Ordering::Relaxed);
                                    }
                                    Err(_) => {
                                        errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                                    }
                                }
                                if Instant::now() >= deadline {
                                    break;
                                }
                            }
                        }
                        Err(_) => {
                            errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        }
                    }
                    epoch += 1;
                }
            }));
        }
        let upload_errors = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let jobs = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        for path in uploads.into_iter().take(4) {
            let (client, upload_errors, jobs) = (client.clone(), upload_errors.clone(), jobs.clone());
            tasks.push(tokio::spawn(async move {
                // The first upload ingests; the rest of the minute re-sends the same bytes
                // (answered from the first job without ingesting).
                while Instant::now() < deadline {
                    match client.upload(&path, None).await {
                        Ok(accepted) => match client.wait_job(&accepted.job.id, Duration::from_secs(600)).await {
                            Ok(job) if job.state == touchline_api::JobState::Succeeded => {
                                jobs.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            }
                            _ => {
                                upload_errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            }
                        },
                        Err(_) => {
                            upload_errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        }
                    }
                }
            }));
        }
        for t in tasks {
            t.await.unwrap();
        }
        println!(
            "load: 16 batch streams + 4 uploaders for {seconds} s: {} samples ({:.0}/s), {} uploads answered, {} stream errors, {} upload errors; process peak RSS {} MiB",
            samples.load(std::sync::atomic::Ordering::Relaxed),
            samples.load(std::sync::atomic::Ordering::Relaxed) as f64 / seconds as f64,
            jobs.load(std::sync::atomic::Ordering::Relaxed),
            errors.load(std::sync::atomic::Ordering::Relaxed),
            upload_errors.load(std::sync::atomic::Ordering::Relaxed),
            rss_kib("VmHWM:") / 1024
        );
    }
}
