//! A real S3-protocol server for the tests: moto's server mode (Python registry: `pip install
//! "moto[server]"`), one per test binary, on a free port of 127.0.0.1, with one bucket; each
//! store gets its own prefix. Shared by `store/tests` and the workspace's `tests/` (included
//! with `#[path]`: it uses only std and touchline-store).
//!
//! moto was picked over rustfs and s3s-fs because it implements what the commit protocol
//! needs as AWS does: `If-None-Match: *` on PutObject and on CompleteMultipartUpload (412 when
//! the key exists), multipart uploads with AWS's 5 MiB minimum part size, and ranged GETs;
//! it installs from the Python registry in seconds, where rustfs is a long build.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;

use touchline_store::{S3Settings, StoreLocation};

/// The bucket every test's stores live in.
pub const BUCKET: &str = "touchline-test";

/// The launcher: starts moto on an OS-chosen port, makes the bucket, prints `ready PORT`,
/// and exits when its parent (the test binary) is gone, so that no server outlives a run.
const LAUNCHER: &str = r#"
import logging, os, sys, time
import boto3
logging.getLogger("werkzeug").setLevel(logging.ERROR)
from moto.server import ThreadedMotoServer
host, bucket, parent = sys.argv[1], sys.argv[2], os.getppid()
server = ThreadedMotoServer(ip_address=host, port=0, verbose=False)
server.start()
port = server._server.server_port
boto3.client("s3", endpoint_url=f"http://{host}:{port}", aws_access_key_id="touchline",
             aws_secret_access_key="touchline-secret", region_name="us-east-1").create_bucket(Bucket=bucket)
print("ready", port, flush=True)
while os.getppid() == parent:
    time.sleep(0.2)
server.stop()
"#;

/// A running server.
pub struct S3Server {
    child: Child,
    /// `http://127.0.0.1:PORT`.
    pub endpoint: String,
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An interpreter that runs moto's server: `TOUCHLINE_PYTHON`, else `python3`.
fn moto_python() -> Option<String> {
    let candidates: Vec<String> = std::env::var("TOUCHLINE_PYTHON")
        .into_iter()
        .chain(["python3".to_owned()])
        .collect();
    candidates.into_iter().find(|python| {
        Command::new(python)
            .args(["-c", "import moto.server, boto3"])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

/// Starts a server bound to `host` (another process may need its own, e.g. in a network
/// namespace); `None` without moto.
pub fn start_on(host: &str) -> Option<S3Server> {
    start_with(&[], host)
}

/// As [`start_on`], the interpreter run through `prefix` (`ip netns exec NS`).
pub fn start_with(prefix: &[&str], host: &str) -> Option<S3Server> {
    let python = moto_python()?;
    let mut command = match prefix.split_first() {
        Some((program, args)) => {
            let mut c = Command::new(program);
            c.args(args).arg(&python);
            c
        }
        None => Command::new(&python),
    };
    let mut child = command
        .args(["-c", LAUNCHER, host, BUCKET])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start moto");
    let stdout = child.stdout.take().expect("moto stdout");
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).expect("moto's ready line");
    let port: u16 = line
        .trim()
        .strip_prefix("ready ")
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("moto did not start: {line:?}"));
    Some(S3Server {
        child,
        endpoint: format!("http://{host}:{port}"),
    })
}

static SERVER: OnceLock<Option<S3Server>> = OnceLock::new();

/// The binary's server, started on first use. Without moto, `test` says on the terminal
/// that its S3 part was skipped (under CI, where .ci/run installs moto, it fails instead).
pub fn server(test: &str) -> Option<&'static S3Server> {
    let server = SERVER.get_or_init(|| start_on("127.0.0.1")).as_ref();
    if server.is_none() {
        assert!(
            // Also included by path from store/tests (without tests/support/mod.rs): the check is
            // spelled out, as `support::optional_tools_required` does.
            std::env::var_os("CI").is_none() && !std::env::var("TOUCHLINE_REQUIRE_OPTIONAL").is_ok_and(|v| v == "1"),
            "no Python imports moto.server (CI installs it: see .ci/run)"
        );
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "NOTICE: the S3 part of {test} SKIPPED: no Python imports moto; enable it with \
             `pip install \"moto[server]\"` or TOUCHLINE_PYTHON=/path/to/python"
        );
    }
    server
}

impl S3Server {
    /// Settings that reach this server.
    pub fn settings(&self) -> S3Settings {
        S3Settings {
            endpoint: Some(self.endpoint.clone()),
            region: Some("us-east-1".into()),
            access_key_id: Some("touchline".into()),
            secret_access_key: Some("touchline-secret".into()),
            ..S3Settings::default()
        }
    }

    /// A location no other store uses.
    pub fn fresh_location(&self) -> StoreLocation {
        StoreLocation::S3 {
            bucket: BUCKET.into(),
            prefix: format!("stores/{}", uuid::Uuid::new_v4().simple()),
        }
    }

    /// The environment that points the CLI (or any AWS tool) at this server.
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_REGION", "us-east-1".into()),
            ("AWS_ACCESS_KEY_ID", "touchline".into()),
            ("AWS_SECRET_ACCESS_KEY", "touchline-secret".into()),
        ]
    }
}
