//! The `touchline` binary as a newcomer or a script uses it.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests and benches may fail loudly

mod support;

use std::path::Path;
use std::process::{Command, Output};

fn touchline(store: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(store)
        .args(args)
        .env_remove("TOUCHLINE_CONFIG")
        .env_remove("RUST_LOG")
        .output()
        .expect("run touchline")
}

fn stdout_json(output: &Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).expect("one JSON document on stdout")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn store_commands_report_json_and_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");

    let missing = touchline(&store, &["store", "info"]);
    assert!(!missing.status.success());
    let message = stderr(&missing);
    assert_eq!(message.lines().count(), 1, "{message}");
    assert!(
        message.starts_with("error: ") && message.contains("not a touchline store"),
        "{message}"
    );

    let init = stdout_json(&touchline(&store, &["--json", "store", "init"]));
    assert_eq!(init["version"], 0);
    let again = touchline(&store, &["store", "init"]);
    assert!(!again.status.success());
    assert!(stderr(&again).contains("already exists"));

    let info = stdout_json(&touchline(&store, &["store", "info", "--json"]));
    assert_eq!(info["version"], 0);
    assert_eq!(info["episodes"], 0);
    assert_eq!(info["frames"], 0);
    for system in ["tacumi", "slam-umi", "vr-teleop"] {
        assert_eq!(info["systems"][system], 0, "{info}");
    }

    let verify = stdout_json(&touchline(&store, &["store", "verify", "--json"]));
    assert_eq!(verify["ok"], true);
    let log = stdout_json(&touchline(&store, &["store", "log", "--json"]));
    assert_eq!(log.as_array().map(Vec::len), Some(1));
    let gc = stdout_json(&touchline(&store, &["store", "gc", "--grace", "0", "--json"]));
    assert_eq!(gc["removed"].as_array().map(Vec::len), Some(0));

    let old = touchline(&store, &["store", "info", "--version", "7"]);
    assert!(!old.status.success());
    assert!(
        stderr(&old).contains("version 7 does not exist (latest is 0)"),
        "{}",
        stderr(&old)
    );
}

#[test]
fn config_file_chooses_the_store_and_bad_config_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("touchline.toml");
    std::fs::write(
        &config,
        format!("[store]\npath = {:?}\n", dir.path().join("from-config")),
    )
    .unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .args(["--config", config.to_str().unwrap(), "--json", "store", "init"])
        .env_remove("TOUCHLINE_STORE")
        .output()
        .unwrap();
    let init = stdout_json(&output);
    assert!(init["location"].as_str().unwrap().ends_with("from-config"), "{init}");

    std::fs::write(&config, "[store]\npth = 3\n").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .args(["--config", config.to_str().unwrap(), "store", "info"])
        .env_remove("TOUCHLINE_STORE")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let message = stderr(&output);
    assert!(
        message.contains("touchline.toml") && message.contains("unknown field `pth`"),
        "{message}"
    );
}

#[test]
fn the_demo_runs_every_stage_and_a_second_run_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let demo = || {
        Command::new(env!("CARGO_BIN_EXE_touchline"))
            .args(["--json", "demo", "--demos", "1", "--out"])
            .arg(&out)
            .env_remove("TOUCHLINE_CONFIG")
            .env_remove("TOUCHLINE_STORE")
            .current_dir(dir.path())
            .output()
            .expect("run touchline demo")
    };
    let first = stdout_json(&demo());
    assert_eq!(first["verify_ok"], true);
    assert!(first["errors"].as_array().unwrap().is_empty(), "{}", first["errors"]);
    let systems: Vec<&str> = first["quality"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g["system"].as_str().unwrap())
        .collect();
    assert_eq!(systems.len(), 3, "{systems:?}");
    let pairs = &first["pairs"];
    assert!(pairs["samples"].as_u64().unwrap() > 0);
    assert!(pairs["samples"].as_u64().unwrap() <= pairs["epoch_samples"].as_u64().unwrap());
    assert!(pairs["bytes"].as_u64().unwrap() > 0);
    assert!(out.join("dashboard.html").is_file());
    assert!(first["stats"]["tacumi"]["action.relative/1arm"].is_object());
    let version = first["store"]["version"].as_u64().unwrap();
    // The small CPM: trained, validated on held-out episodes, its scores the last version.
    let validation = &first["cpm"]["validation"];
    assert!(validation["accuracy_o_to_a"].as_f64().unwrap() >= 0.0, "{validation}");
    assert!(validation["chance"].as_f64().unwrap() > 0.0);
    assert_eq!(first["cpm"]["scores"]["version"].as_u64(), Some(version));
    assert!(first["cpm"]["checkpoint"].as_str().unwrap().contains("step-"));

    // The demo's recording opened in Rerun's own web viewer of the pinned version draws
    // something in every view of its blueprint on first load.
    let test = "the_demo_runs_every_stage_and_a_second_run_changes_nothing";
    let recorded = &first["recorded"];
    let views: Vec<touchline_viz::ViewSpec> = serde_json::from_value(recorded["views"].clone()).unwrap();
    let names: Vec<&str> = views.iter().map(|v| v.name.as_str()).collect();
    for wanted in [
        "trajectories",
        "aligned",
        "force fields",
        "gripper",
        "speed",
        "jumps",
        "feasibility (",
        "by observation offset",
    ] {
        assert!(names.iter().any(|n| n.contains(wanted)), "{wanted} in {names:?}");
    }
    if let (Some((driver, chromium)), Some(python)) = (
        support::browser::chromedriver(test),
        support::python_with("rerun_cli", test),
    ) {
        let entities: Vec<String> = recorded["entities"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e.as_str().unwrap().to_owned())
            .collect();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(support::browser::assert_every_view_draws(
            &python,
            (&driver, &chromium),
            &out.join("comparison.rrd"),
            &entities,
            &views,
            "demo-recording",
        ));
    }

    let second = stdout_json(&demo());
    assert!(
        second["ingested"]
            .as_array()
            .unwrap()
            .iter()
            .all(|r| r["already_present"] == true),
        "every source recognised by its sha256"
    );
    assert_eq!(
        second["store"]["version"].as_u64(),
        Some(version),
        "nothing new: no new version"
    );
}

/// No cause is printed twice: no `": "`-separated part of the line repeats the one before.
fn assert_said_once(message: &str) {
    assert_eq!(message.lines().count(), 1, "one line: {message}");
    let parts: Vec<&str> = message.trim_end().split(": ").collect();
    for pair in parts.windows(2) {
        assert_ne!(pair[0].trim(), pair[1].trim(), "said twice: {message}");
    }
}

#[test]
fn errors_are_one_line_and_say_each_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    stdout_json(&touchline(&store, &["--json", "store", "init"]));

    // A LeRobot dataset whose meta/info.json cannot be read (a directory): what failed (the
    // file) and why (the io error), once.
    let unreadable = dir.path().join("unreadable");
    std::fs::create_dir_all(unreadable.join("meta/info.json")).unwrap();
    let broken = touchline(&store, &["ingest", unreadable.to_str().unwrap()]);
    assert!(!broken.status.success());
    let message = stderr(&broken);
    assert!(
        message.starts_with("error: ") && message.contains("info.json") && message.contains("directory"),
        "{message}"
    );
    assert_said_once(&message);

    // A source that does not exist: the error, and no summary header without rows.
    let missing = dir.path().join("no-such-recording");
    let ingest = touchline(&store, &["ingest", missing.to_str().unwrap()]);
    assert!(!ingest.status.success());
    assert!(
        ingest.stdout.is_empty(),
        "no table: {}",
        String::from_utf8_lossy(&ingest.stdout)
    );
    let message = stderr(&ingest);
    assert!(message.contains("no-such-recording"), "{message}");
    assert_said_once(&message);

    // A recording that is not one: named with what was expected.
    let junk = dir.path().join("junk");
    std::fs::create_dir_all(&junk).unwrap();
    std::fs::write(junk.join("notes.txt"), "not a recording").unwrap();
    let message = stderr(&touchline(&store, &["ingest", junk.to_str().unwrap()]));
    assert!(message.contains("cannot tell which collection system"), "{message}");
    assert_said_once(&message);
}

/// `touchline token create/list/revoke` against the service's default SQLite database, and
/// `touchline serve` answering with the token made (a real process on a loopback port).
#[test]
fn tokens_are_made_listed_revoked_and_served_with() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    stdout_json(&touchline(&store, &["--json", "store", "init"]));
    let made = stdout_json(&touchline(
        &store,
        &["--json", "token", "create", "--name", "trainer", "--role", "reader"],
    ));
    assert_eq!(
        (made["name"].as_str(), made["role"].as_str()),
        (Some("trainer"), Some("reader"))
    );
    let token = made["token"].as_str().unwrap().to_owned();
    assert!(token.starts_with("tl_") && token.len() == 67, "{token}");
    let db = std::fs::read(dir.path().join("store.service/touchline.db")).unwrap();
    assert!(
        !db.windows(token.len()).any(|w| w == token.as_bytes()),
        "only the token's hash is stored"
    );
    let twice = touchline(&store, &["token", "create", "--name", "trainer", "--role", "admin"]);
    assert!(!twice.status.success());
    assert!(
        stderr(&twice).contains("a token named \"trainer\" exists already"),
        "{}",
        stderr(&twice)
    );
    let bad = touchline(&store, &["token", "create", "--name", "x", "--role", "root"]);
    assert!(!bad.status.success());
    assert!(
        stderr(&bad).contains("expected reader, uploader or admin"),
        "{}",
        stderr(&bad)
    );

    // A real server process.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr = format!("127.0.0.1:{port}");
    let mut server = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(&store)
        .args(["serve", "--addr", &addr])
        .env_remove("TOUCHLINE_CONFIG")
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let get = |path: &str, token: &str| -> String {
        use std::io::{Read, Write};
        for _ in 0..100 {
            if let Ok(mut stream) = std::net::TcpStream::connect(&addr) {
                write!(
                    stream,
                    "GET {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\nConnection: close\r\n\r\n"
                )
                .unwrap();
                let mut response = String::new();
                stream.read_to_string(&mut response).unwrap();
                return response;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        panic!("the server did not come up on {addr}");
    };
    let answer = get("/v1/info", &token);
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    let revoked = touchline(&store, &["token", "revoke", "trainer"]);
    assert!(revoked.status.success(), "{}", stderr(&revoked));
    let answer = get("/v1/info", &token);
    assert!(
        answer.starts_with("HTTP/1.1 401"),
        "a revoked token is refused at once: {answer}"
    );
    server.kill().unwrap();
    let _ = server.wait();
    let listed = stdout_json(&touchline(&store, &["--json", "token", "list"]));
    assert_eq!(listed[0]["name"], "trainer");
    assert!(listed[0]["revoked_ms"].is_number(), "{listed}");
    let again = touchline(&store, &["token", "revoke", "trainer"]);
    assert!(!again.status.success() && stderr(&again).contains("no live token named"));
}

#[test]
fn episodes_are_listed_and_selected_with_where() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let fixtures = support::fixtures();
    assert!(touchline(&store, &["store", "init"]).status.success());
    for source in ["lerobot/v30", "vr_teleop/clean"] {
        let path = fixtures.join(source);
        let ingest = touchline(&store, &["ingest", path.to_str().unwrap()]);
        assert!(ingest.status.success(), "{}", stderr(&ingest));
    }
    let all = stdout_json(&touchline(&store, &["--json", "episodes"]));
    let total = all["episodes_in_version"].as_u64().unwrap();
    assert_eq!(all["selected"].as_u64(), Some(total));
    let systems: std::collections::BTreeSet<String> = all["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["system"].as_str().unwrap().to_owned())
        .collect();
    assert_eq!(systems.len(), 2, "{systems:?}");

    let tacumi = stdout_json(&touchline(
        &store,
        &[
            "--json",
            "episodes",
            "--where",
            "system = 'tacumi' and frame_count > 15",
        ],
    ));
    // The fixture's two TacUMI episodes have 20 and 15 frames.
    let picked = tacumi["episodes"].as_array().unwrap();
    assert_eq!(picked.len(), 1, "{tacumi}");
    assert_eq!(
        (picked[0]["system"].as_str(), picked[0]["frame_count"].as_u64()),
        (Some("tacumi"), Some(20))
    );
    assert_eq!(tacumi["where"], "system = 'tacumi' and frame_count > 15");

    // A selection that does not parse names the character; one that selects nothing says so.
    let bad = touchline(&store, &["episodes", "--where", "fps = 'thirty'"]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("character 7"), "{}", stderr(&bad));
    let none = touchline(&store, &["episodes", "--where", "task = 'no such task'"]);
    assert!(!none.status.success());
    let message = stderr(&none);
    assert!(
        message.contains("selects none of the") && message.contains("no such task"),
        "{message}"
    );
    assert_said_once(&message);
}

/// `touchline export cpm` of a checkpoint an earlier build wrote (no store needed): the
/// report counts the state dict's tensors, `cpm.json` names the checkpoint's hash, and a
/// second export into the same folder is refused with the folder named.
#[test]
fn export_cpm_writes_a_state_dict_and_its_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cpm_checkpoint_ef929fd");
    let out = dir.path().join("cpm");
    let args = [
        "--json",
        "export",
        "cpm",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let output = touchline(&dir.path().join("no-store"), &args);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(report["tensors"].as_u64().unwrap() > 10, "{report}");
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cpm.json")).unwrap()).unwrap();
    assert_eq!(doc["checkpoint"]["sha256"], report["checkpoint_sha256"]);
    assert!(out.join("model.safetensors").is_file());
    let again = touchline(&dir.path().join("no-store"), &args);
    assert!(!again.status.success());
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(stderr.contains("not empty") && stderr.contains("cpm"), "{stderr}");

    // And back: `touchline import cpm` writes a checkpoint of the same step, which exports the
    // same tensors again.
    let checkpoints = dir.path().join("imported");
    let imported = touchline(
        &dir.path().join("no-store"),
        &[
            "--json",
            "import",
            "cpm",
            "--export",
            out.to_str().unwrap(),
            "--out",
            checkpoints.to_str().unwrap(),
        ],
    );
    let answer = stdout_json(&imported);
    let step = doc["checkpoint"]["step"].as_u64().unwrap();
    let folder = std::path::PathBuf::from(answer["checkpoint"].as_str().unwrap());
    assert!(folder.ends_with(format!("step-{step:08}")), "{answer}");
    let round = dir.path().join("round");
    let exported = touchline(
        &dir.path().join("no-store"),
        &[
            "export",
            "cpm",
            "--checkpoint",
            folder.to_str().unwrap(),
            "--out",
            round.to_str().unwrap(),
        ],
    );
    assert!(
        exported.status.success(),
        "{}",
        String::from_utf8_lossy(&exported.stderr)
    );
    assert_eq!(
        std::fs::read(round.join("model.safetensors")).unwrap(),
        std::fs::read(out.join("model.safetensors")).unwrap()
    );
}
