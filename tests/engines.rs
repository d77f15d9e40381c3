//! A snapshot's tables are plain Parquet that other engines read: `touchline store files`
//! lists exactly one version's files (and writes DuckDB views over them), and pyarrow,
//! polars and DuckDB reading those files, from a directory and from S3, get the row counts,
//! frames per system and values touchline has.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};

use support::s3;
use touchline_store::{S3Settings, Store, StoreLocation};

fn touchline(location: &str, env: &[(&'static str, String)], args: &[&str]) -> Output {
    let output = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(location)
        .args(args)
        .env_remove("TOUCHLINE_CONFIG")
        .env_remove("RUST_LOG")
        .envs(env.iter().cloned())
        .output()
        .expect("run touchline");
    assert!(
        output.status.success(),
        "touchline {args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn json(output: &Output) -> serde_json::Value {
    serde_json::from_slice(&output.stdout).expect("JSON on stdout")
}

/// The three systems' fixtures, one commit each.
const RECORDINGS: [&str; 3] = ["lerobot/v30", "slam_umi/dataset.zarr.zip", "vr_teleop/clean"];

/// What touchline itself says of the latest version: the sum of every frame's timestamp.
async fn timestamp_sum(location: &StoreLocation, settings: &S3Settings) -> f64 {
    let store = Store::builder(location).with_s3(settings.clone()).open().await.unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    let mut sum = 0.0;
    for episode in snapshot.episodes().await.unwrap() {
        sum += snapshot
            .frames(&episode.id)
            .await
            .unwrap()
            .iter()
            .map(|f| f.timestamp_s)
            .sum::<f64>();
    }
    sum
}

fn check_engines(python: &str, dir: &Path, location: &str, env: &[(&'static str, String)], endpoint: Option<&str>) {
    touchline(location, env, &["store", "init"]);
    for recording in RECORDINGS {
        let path = support::fixtures().join(recording);
        touchline(location, env, &["ingest", path.to_str().unwrap()]);
    }
    let files = json(&touchline(location, env, &["--json", "store", "files"]));
    let files = files.as_array().unwrap();
    let info = json(&touchline(location, env, &["--json", "store", "info"]));

    // One version's files, not the union of all: version 1 holds only the first recording.
    let first = json(&touchline(
        location,
        env,
        &["--json", "store", "files", "--version", "1", "--table", "frames"],
    ));
    let latest_frames: Vec<_> = files.iter().filter(|f| f["table"] == "frames").collect();
    assert_eq!(first.as_array().unwrap().len(), 1);
    assert_eq!(latest_frames.len(), 3, "one frames file per commit");
    assert!(first[0]["rows"].as_u64().unwrap() < info["frames"].as_u64().unwrap());
    for file in files {
        let url = file["url"].as_str().unwrap();
        match endpoint {
            Some(_) => assert!(url.starts_with(&format!("{location}/data/")), "{url}"),
            None => assert!(Path::new(url).is_absolute() && Path::new(url).exists(), "{url}"),
        }
    }
    let bad = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .args(["--store", location, "store", "files", "--table", "media.nope"])
        .envs(env.iter().cloned())
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("media.nope") && stderr.contains("frames"), "{stderr}");

    let files_json = dir.join("files.json");
    std::fs::write(&files_json, serde_json::to_vec(files).unwrap()).unwrap();
    let sql = dir.join("views.sql");
    std::fs::write(
        &sql,
        touchline(location, env, &["store", "files", "--sql", "duckdb"]).stdout,
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/engines.py");
    let mut command = Command::new(python);
    command
        .arg(&script)
        .arg(&files_json)
        .arg(&sql)
        .envs(env.iter().cloned());
    if let Some(endpoint) = endpoint {
        command.arg(endpoint);
    }
    let output = command.output().unwrap();
    assert!(
        output.status.success(),
        "engines.py: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let seen: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();

    let mut rows: BTreeMap<String, u64> = BTreeMap::new();
    for file in files {
        *rows.entry(file["table"].as_str().unwrap().to_owned()).or_default() += file["rows"].as_u64().unwrap();
    }
    let system_frames: BTreeMap<String, u64> = info["system_frames"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
        .filter(|(_, n)| *n > 0)
        .collect();
    assert_eq!(system_frames.len(), 3, "all three systems: {system_frames:?}");
    assert_eq!(system_frames.values().sum::<u64>(), info["frames"].as_u64().unwrap());
    let location_parsed = StoreLocation::parse(location).unwrap();
    let settings = match endpoint {
        Some(_) => s3::server("engines").unwrap().settings(),
        None => S3Settings::default(),
    };
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let sum = runtime.block_on(timestamp_sum(&location_parsed, &settings));
    for engine in ["pyarrow", "polars", "duckdb"] {
        let got = &seen[engine];
        let got_rows: BTreeMap<String, u64> = serde_json::from_value(got["rows"].clone()).unwrap();
        assert_eq!(got_rows, rows, "{engine}: rows per table");
        let got_systems: BTreeMap<String, u64> = serde_json::from_value(got["system_frames"].clone()).unwrap();
        assert_eq!(got_systems, system_frames, "{engine}: frames per system");
        let got_sum = got["timestamp_sum"].as_f64().unwrap();
        assert!(
            (got_sum - sum).abs() <= 1e-9 * sum.abs().max(1.0),
            "{engine}: sum of timestamp_s {got_sum} vs touchline's {sum}"
        );
    }
    eprintln!(
        "pyarrow, polars and DuckDB read {location} as touchline does: {rows:?}, frames per system {system_frames:?}"
    );
}

#[test]
fn duckdb_polars_and_pyarrow_read_a_snapshot_as_touchline_does() {
    let Some(python) = support::python_with(
        "pyarrow, polars, duckdb",
        "duckdb_polars_and_pyarrow_read_a_snapshot_as_touchline_does",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let local = dir.path().join("store");
    check_engines(&python, dir.path(), local.to_str().unwrap(), &[], None);

    let Some(server) = s3::server("duckdb_polars_and_pyarrow_read_a_snapshot_as_touchline_does") else {
        return;
    };
    let s3_python = support::python_with("pyarrow, polars, duckdb, s3fs", "the S3 part of the engines test");
    let Some(s3_python) = s3_python else { return };
    let location = server.fresh_location().display();
    check_engines(&s3_python, dir.path(), &location, &server.env(), Some(&server.endpoint));
}

/// `[store]` of touchline.toml reaches a bucket without any AWS variable; a location that is
/// neither a directory nor `s3://` is one line naming it.
#[test]
fn a_store_in_a_bucket_is_chosen_by_the_config() {
    let Some(server) = s3::server("a_store_in_a_bucket_is_chosen_by_the_config") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let location = server.fresh_location().display();
    let config = dir.path().join("touchline.toml");
    std::fs::write(
        &config,
        format!(
            "[store]\npath = \"{location}\"\nendpoint = \"{}\"\nregion = \"us-east-1\"\naccess_key_id = \"touchline\"\nsecret_access_key = \"touchline-secret\"\n",
            server.endpoint
        ),
    )
    .unwrap();
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_touchline"))
            .arg("--config")
            .arg(&config)
            .args(args)
            .env_remove("TOUCHLINE_STORE")
            .env_remove("AWS_ENDPOINT_URL")
            .env_remove("AWS_ACCESS_KEY_ID")
            .env_remove("AWS_SECRET_ACCESS_KEY")
            .env("HOME", dir.path())
            .current_dir(dir.path())
            .output()
            .unwrap()
    };
    let init = run(&["--json", "store", "init"]);
    assert!(init.status.success(), "{}", String::from_utf8_lossy(&init.stderr));
    let info = run(&["--json", "store", "info"]);
    assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
    let info = json(&info);
    assert_eq!(info["location"], location.as_str());
    assert_eq!(info["version"], 0);
    let bad = run(&["--store", "gs://bucket/x", "store", "info"]);
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("gs://bucket/x") && stderr.contains("s3://bucket/prefix"),
        "{stderr}"
    );
}
