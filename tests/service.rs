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
