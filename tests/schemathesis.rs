//! schemathesis (the property-based OpenAPI tester) against a live server: every operation
//! of `/openapi.json`, generated requests valid and invalid, with an admin token; the run
//! must end with no failure (no 5xx, every status, content type and body as documented,
//! invalid input refused).
//!
//! `positive_data_acceptance` is left out: the document cannot say everything the server
//! checks (a recording's bytes, an existing episode id, `min_dt <= max_dt`, episodes that
//! share a layout), so a schema-valid request may rightly get a 4xx.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use touchline_api::ServiceConfig;
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};

use support::{fixtures, new_store, serve_fresh};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_no_failure() {
    let Some(python) = support::python_with("schemathesis", "schemathesis_finds_no_failure") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = new_store(&dir.path().join("store")).await;
    ingest_path(
        &store,
        &fixtures().join("vr_teleop/gappy.mcap"),
        None,
        &IngestConfig::default(),
        &NoProgress,
    )
    .await
    .unwrap();
    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", ServiceConfig::default()).await;
    let mut command = std::process::Command::new(&python);
    command
        .args([
            "-c",
            "import sys; from schemathesis.cli import schemathesis; sys.argv[0] = 'schemathesis'; schemathesis()",
            "run",
        ])
        .arg(server.url("/openapi.json"))
        .arg("--header")
        .arg(format!("Authorization: Bearer {}", server.tokens.admin))
        .args([
            "--max-examples",
            "25",
            "--seed",
            "20261215",
            "--exclude-checks",
            "positive_data_acceptance",
        ])
        .env("NO_COLOR", "1")
        .current_dir(dir.path());
    let output = tokio::task::spawn_blocking(move || command.output().unwrap())
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "schemathesis found failures:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("passed"), "{stdout}");
    server.stop().await;
}
