//! A real server on a loopback port over a real store and a real database (SQLite, and
//! PostgreSQL where `TOUCHLINE_TEST_POSTGRES` names a server), for the service tests.
// Helpers for the test files that include this module: `pub` for them, not an API.
#![allow(unreachable_pub)]
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use touchline_api::{Role, Service, ServiceConfig};
use touchline_store::Store;

pub mod browser;
pub mod s3;

// Each test binary that includes this module uses some of them.
#[allow(unused_imports)]
pub use touchline_testkit::{optional_tools_required, python_with};

/// The databases the service tests run against: SQLite always, PostgreSQL when
/// `TOUCHLINE_TEST_POSTGRES` is set (`.ci/run` starts one); without it a visible notice says
/// it was skipped, never a silent pass.
pub fn database_kinds() -> Vec<&'static str> {
    if std::env::var("TOUCHLINE_TEST_POSTGRES").is_ok_and(|v| !v.is_empty()) {
        vec!["sqlite", "postgres"]
    } else {
        assert!(
            !optional_tools_required(),
            "TOUCHLINE_TEST_POSTGRES is not set (CI starts a PostgreSQL server: see .ci/run)"
        );
        use std::io::Write as _;
        // Straight to stderr: the harness captures eprintln!, and a skip must be seen.
        let _ = writeln!(
            std::io::stderr(),
            "NOTICE: the PostgreSQL part of the service tests SKIPPED: set \
             TOUCHLINE_TEST_POSTGRES=postgres://USER:PASSWORD@HOST/DB (a user that may CREATE DATABASE; \
             .ci/run starts one) to run it"
        );
        vec!["sqlite"]
    }
}

/// A fresh, empty database of `kind` for one test.
pub async fn fresh_database(kind: &str, dir: &Path) -> String {
    match kind {
        "sqlite" => format!(
            "sqlite://{}",
            dir.join(format!("service-{}.db", uuid::Uuid::new_v4())).display()
        ),
        "postgres" => {
            let base = std::env::var("TOUCHLINE_TEST_POSTGRES").unwrap();
            sqlx::any::install_default_drivers();
            let mut admin = <sqlx::AnyConnection as sqlx::Connection>::connect(&base).await.unwrap();
            let name = format!("touchline_test_{}", uuid::Uuid::new_v4().simple());
            sqlx::query(&format!("CREATE DATABASE {name}"))
                .execute(&mut admin)
                .await
                .unwrap();
            // Same server and credentials, the new database.
            let (prefix, _) = base.rsplit_once('/').unwrap();
            format!("{prefix}/{name}")
        }
        other => panic!("unknown database kind {other}"),
    }
}

/// The three tokens every test server has.
#[derive(Debug, Clone)]
pub struct Tokens {
    pub admin: String,
    pub uploader: String,
    pub reader: String,
}

pub struct Server {
    pub addr: SocketAddr,
    pub base: String,
    pub service: Service,
    pub tokens: Tokens,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<touchline_api::Result<()>>,
}

impl Server {
    /// A server over `store`, its files in `dir`, its state in `database`; makes the three
    /// tokens unless given (a second server over the same database).
    pub async fn start(
        store: &Store,
        dir: &Path,
        database: &str,
        config: ServiceConfig,
        tokens: Option<Tokens>,
    ) -> Server {
        let service = Service::open(store.clone(), dir.to_owned(), database, config, Default::default())
            .await
            .unwrap();
        let tokens = match tokens {
            Some(tokens) => tokens,
            None => {
                let db = service.db();
                Tokens {
                    admin: db.create_token("admin", Role::Admin).await.unwrap().token,
                    uploader: db.create_token("uploader", Role::Uploader).await.unwrap().token,
                    reader: db.create_token("reader", Role::Reader).await.unwrap().token,
                }
            }
        };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(touchline_api::serve(listener, service.clone(), async move {
            let _ = stopped.await;
        }));
        Server {
            addr,
            base: format!("http://{addr}"),
            service,
            tokens,
            stop: Some(stop),
            handle,
        }
    }

    pub fn client(&self, token: &str) -> touchline_client::Client {
        touchline_client::Client::new(&self.base, token).unwrap()
    }

    /// `GET path` with `token`, its body as JSON (whatever the status: tests assert on it).
    pub async fn get_json(&self, path: &str, token: &str) -> serde_json::Value {
        reqwest::Client::new()
            .get(self.url(path))
            .bearer_auth(token)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// A graceful stop: stop accepting, let jobs finish for the grace period, park the rest.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.handle.await.unwrap().unwrap();
    }

    /// As if the process died: nothing is released or finished.
    pub async fn kill(self) {
        self.handle.abort();
        let _ = self.handle.await;
    }
}

/// A fresh database of `kind` and a server over `store` using it, its files in
/// `dir/service`: the start of most service tests.
pub async fn serve_fresh(store: &Store, dir: &Path, kind: &str, config: ServiceConfig) -> (String, Server) {
    let database = fresh_database(kind, dir).await;
    let server = Server::start(store, &dir.join("service"), &database, config, None).await;
    (database, server)
}

/// The record batches of an Arrow IPC stream.
pub fn decode(bytes: &[u8]) -> Vec<touchline_store::arrow::record_batch::RecordBatch> {
    touchline_store::arrow::ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None)
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

/// A new, initialised store in `dir`.
pub async fn new_store(dir: &Path) -> Store {
    Store::builder(dir).init_if_missing().open().await.unwrap()
}

/// A new store holding the LeRobot v3.0 fixture (ingest/tests/fixtures/lerobot/v30).
pub async fn lerobot_store(dir: &Path) -> Store {
    let store = new_store(dir).await;
    ingest(&store, &fixtures().join("lerobot/v30")).await;
    store
}

/// Ingests `path` into `store` with the default configuration; the test fails if it does not go in.
pub async fn ingest(store: &Store, path: &Path) -> touchline_ingest::IngestReport {
    touchline_ingest::ingest_path(
        store,
        path,
        None,
        &touchline_ingest::IngestConfig::default(),
        &touchline_ingest::NoProgress,
    )
    .await
    .unwrap()
}

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("ingest/tests/fixtures")
}

/// A zip of the folder `root`, its entries under `prefix/`.
pub fn zip_folder(root: &Path, prefix: &str, out: &Path) {
    use std::io::Write as _;
    let file = std::fs::File::create(out).unwrap();
    let mut zip = zip::ZipWriter::new(file);
    let options = zip::write::SimpleFileOptions::default();
    let mut stack = vec![root.to_owned()];
    while let Some(dir) = stack.pop() {
        let mut entries: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.path()).collect();
        entries.sort();
        for path in entries {
            let rel = path.strip_prefix(root).unwrap().to_string_lossy().replace('\\', "/");
            let name = if prefix.is_empty() {
                rel
            } else {
                format!("{prefix}/{rel}")
            };
            if path.is_dir() {
                zip.add_directory(format!("{name}/"), options).unwrap();
                stack.push(path);
            } else {
                zip.start_file(name, options).unwrap();
                zip.write_all(&std::fs::read(&path).unwrap()).unwrap();
            }
        }
    }
    zip.finish().unwrap();
}

/// A tar of the folder `root` under `prefix/`.
pub fn tar_folder(root: &Path, prefix: &str, out: &Path) {
    let file = std::fs::File::create(out).unwrap();
    let mut tar = tar::Builder::new(file);
    tar.append_dir_all(prefix, root).unwrap();
    tar.finish().unwrap();
}

/// A copy of the folder `from` at `to` (a store fixture the test may then change).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// `touchline --store STORE ARGS...` as a user runs it (`TOUCHLINE_USER=ana`: the author of
/// the edits it makes).
pub fn touchline(store: &Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(store)
        .args(args)
        .env("TOUCHLINE_USER", "ana")
        .output()
        .unwrap()
}

/// What a command that must succeed printed, as JSON (`null` where it printed none); the
/// test fails with its output where it failed.
pub fn json_of(output: &std::process::Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap_or(serde_json::Value::Null)
}

/// The error a command that must fail printed.
pub fn failure(output: &std::process::Output) -> String {
    assert!(!output.status.success(), "{}", String::from_utf8_lossy(&output.stdout));
    String::from_utf8_lossy(&output.stderr).into_owned()
}
