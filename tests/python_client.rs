//! The Python client (`clients/python`) against a live server: upload, job, batches,
//! resumption, shards, zero-copy numpy views, and the torch dataset where torch is
//! installed; the batches it received equal the sampler's own.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::path::Path;

use touchline_api::ServiceConfig;
use touchline_transforms::{DrawOptions, PairSpec, draw_pairs};

use support::{decode, fixtures, new_store, serve_fresh};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_python_client_uploads_and_streams_batches() {
    let Some(python) = support::python_with("pyarrow, numpy", "the_python_client_uploads_and_streams_batches") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = new_store(&dir.path().join("store")).await;
    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", ServiceConfig::default()).await;
    let spec = PairSpec {
        batch_size: 8,
        image_side: Some(32),
        ..Default::default()
    };
    let out = dir.path().join("received.arrows");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let script = root.join("tests/python/client_test.py");
    let mut command = std::process::Command::new(&python);
    command
        .arg(&script)
        .arg(&server.base)
        .arg(&server.tokens.uploader)
        .arg(&server.tokens.reader)
        .arg(fixtures().join("vr_teleop/gappy.mcap"))
        .arg(serde_json::to_string(&spec).unwrap())
        .arg(&out)
        .env("PYTHONPATH", root.join("clients/python"));
    // The server answers on this runtime while the script runs on a blocking thread.
    let output = tokio::task::spawn_blocking(move || command.output().unwrap())
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{}\n{stdout}\n{}",
        script.display(),
        String::from_utf8_lossy(&output.stderr)
    );
    if stdout.contains("NOTICE") {
        use std::io::Write as _;
        let _ = write!(std::io::stderr(), "{stdout}");
    }
    let mut direct = Vec::new();
    draw_pairs(
        store.snapshot(None).await.unwrap(),
        spec,
        &DrawOptions::default(),
        Some(&mut direct),
    )
    .await
    .unwrap();
    let received = decode(&std::fs::read(&out).unwrap());
    let expected = decode(&direct);
    assert_eq!(received.len(), expected.len());
    assert!(received == expected, "the Python client received the sampler's batches");
    server.stop().await;
}
