//! Seeing the data, end to end: `touchline viz` writes a recording that the Rerun SDK of the
//! same version verifies and reads back with the entities, timelines and row counts of the
//! store; the service streams the same recording within its bounds; the service's dashboard,
//! loaded in headless Chromium, shows the table and every chart, with the numbers of
//! `/v1/quality`, and its drill-down serves a recording. (The demo's recording opened in
//! Rerun's own web viewer is checked in tests/cli.rs.)

#![allow(
    clippy::too_many_lines,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    clippy::field_reassign_with_default
)] // tests may fail loudly

mod support;

use support::browser::{Browser, PAGE_ARGS, chromedriver, rerun_binary};

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::sync::Arc;

use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_sim::{SimulateOptions, Task, simulate};
use touchline_store::arrow::array::{ListArray, RecordBatch, StringArray, UInt32Array};
use touchline_store::arrow::datatypes::{Float32Type, Int32Type};
use touchline_store::{CollectionSystem, EpisodeId, EpisodeRecord, Store, TableName};

/// The rerun-sdk version `.ci/run` installs: the same as the crate's (Cargo.toml pins it).
const RERUN_VERSION: &str = "0.36.3";

/// A store of every system's simulated vase wiping (one demo each), with quality metrics and
/// feasibility scores for the TacUMI episode (0.5 + frame / 1000 against its own
/// observation, so the curve is known).
async fn viz_store(dir: &Path) -> Store {
    let options = SimulateOptions {
        demos_per_task: 1,
        tasks: vec![Task::VaseWiping],
        ..Default::default()
    };
    let store = support::new_store(&dir.join("store")).await;
    for w in simulate(&dir.join("rec"), &options).unwrap() {
        ingest_path(&store, &w.path, Some(w.system), &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
    }
    touchline_transforms::quality_metrics(&store, &Default::default())
        .await
        .unwrap();
    let snapshot = store.snapshot(None).await.unwrap();
    let tacumi = snapshot
        .episodes()
        .await
        .unwrap()
        .into_iter()
        .find(|e| e.system == CollectionSystem::TacUmi)
        .unwrap();
    let n = tacumi.frame_count as usize;
    let offsets = [-3, 0, 3];
    let batch = RecordBatch::try_new(
        touchline_store::scores_schema(),
        vec![
            Arc::new(StringArray::from(vec![tacumi.id.as_str(); n])),
            Arc::new(UInt32Array::from_iter_values(0..n as u32)),
            Arc::new(ListArray::from_iter_primitive::<Int32Type, _, _>(
                (0..n).map(|_| Some(offsets.iter().map(|&o| Some(o)).collect::<Vec<_>>())),
            )),
            Arc::new(ListArray::from_iter_primitive::<Float32Type, _, _>(
                (0..n).map(|k| Some(vec![Some(0.1), Some(0.5 + k as f32 / 1000.0), Some(0.2)])),
            )),
            Arc::new(StringArray::from(vec!["test"; n])),
        ],
    )
    .unwrap();
    let mut txn = store.begin().await.unwrap();
    txn.write_table(TableName::Scores, &[batch]).await.unwrap();
    txn.commit("scores for the viz test").await.unwrap();
    store
}

/// `python -m rerun_cli ARGS` of an interpreter with rerun-sdk, or a notice and `None`.
fn rerun_cli(test: &str) -> Option<String> {
    let python = support::python_with("rerun_cli", test)?;
    let out = Command::new(&python)
        .args(["-m", "rerun_cli", "--version"])
        .output()
        .unwrap();
    let version = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        version.starts_with(&format!("rerun-cli {RERUN_VERSION} ")),
        "the rerun-sdk of {python} is not {RERUN_VERSION} (the crate's version): {version}"
    );
    Some(python)
}

fn rrd(python: &str, args: &[&str]) -> String {
    let out = Command::new(python)
        .args(["-m", "rerun_cli", "rrd"])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "rerun rrd {args:?}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr)
}

/// `rerun rrd print`: rows per (entity, component) over all chunks, and the chunks' entities.
fn rows_by_component(print: &str) -> BTreeMap<(String, String), usize> {
    let mut rows = BTreeMap::new();
    for line in print.lines().filter(|l| l.starts_with("Chunk(")) {
        let n: usize = line
            .split(" with ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .unwrap()
            .parse()
            .unwrap();
        let entity = line.split(" - ").nth(1).unwrap().trim().to_owned();
        let columns = line.split("data columns: [").nth(1).unwrap_or("").trim_end_matches(']');
        for component in columns.split(' ').filter(|c| !c.is_empty()) {
            *rows.entry((entity.clone(), component.to_owned())).or_insert(0) += n;
        }
    }
    rows
}

/// `rerun rrd print -vv`: the timelines (index columns) of each entity's chunks.
fn timelines_by_entity(print: &str) -> BTreeMap<String, BTreeSet<String>> {
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut entity = String::new();
    for line in print.lines() {
        if let Some(rest) = line.split("* entity_path: ").nth(1) {
            entity = rest.trim_end_matches(['│', ' ']).trim().to_owned();
        }
        for part in line.split("index_name: ").skip(1) {
            let name: String = part
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            out.entry(entity.clone()).or_default().insert(name);
        }
    }
    out
}

#[test]
fn the_recording_verifies_with_the_sdk_and_reads_back_as_the_store_holds_it() {
    let Some(python) = rerun_cli("the_recording_verifies_with_the_sdk_and_reads_back_as_the_store_holds_it") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rt = touchline_testkit::runtime(2);
    let store = rt.block_on(viz_store(dir.path()));
    let out = dir.path().join("all.rrd");
    let run = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(dir.path().join("store"))
        .args(["viz", "--images", "1", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    rrd(&python, &["verify", out.to_str().unwrap()]);
    let print = rrd(&python, &["print", out.to_str().unwrap()]);
    let rows = rows_by_component(&print);
    let timelines = timelines_by_entity(&rrd(&python, &["print", "-vv", out.to_str().unwrap()]));
    let snapshot = rt.block_on(store.snapshot(None)).unwrap();
    let mut episodes = rt.block_on(snapshot.episodes()).unwrap();
    // The recording's order: by system, task and id.
    episodes.sort_by(|a, b| (a.system, &a.task, &a.id).cmp(&(b.system, &b.task, &b.id)));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains(&format!("{} episodes", episodes.len())), "{stdout}");
    for system in [
        CollectionSystem::TacUmi,
        CollectionSystem::SlamUmi,
        CollectionSystem::VrTeleop,
    ] {
        assert!(episodes.iter().any(|e| e.system == system), "{system}");
    }
    let count = |entity: &str, component: &str| {
        rows.get(&(entity.to_owned(), component.to_owned()))
            .copied()
            .unwrap_or(0)
    };
    for e in &episodes {
        let root = format!("/{}/vase_wiping/{}", e.system.as_str(), e.id.as_str());
        let frames = rt.block_on(snapshot.frames(&e.id)).unwrap();
        let posed = frames.iter().filter(|f| f.arms[0].base_from_ee.is_some()).count();
        assert_eq!(
            count(&format!("{root}/trajectory/gripper"), "Transform3D:translation"),
            posed,
            "{root}"
        );
        assert_eq!(
            count(&format!("{root}/trajectory/gripper"), "TransformAxes3D:axis_length"),
            1
        );
        assert_eq!(
            count(&format!("{root}/trajectory/path"), "LineStrips3D:strips"),
            1,
            "{root}"
        );
        assert_eq!(
            count(&format!("{root}/plots/gripper_width_mm"), "Scalars:scalars"),
            frames.len()
        );
        assert_eq!(count(&format!("{root}/plots/jump"), "Scalars:scalars"), frames.len());
        assert_eq!(
            count(
                &format!("/compare/vase_wiping/{}/{}", e.system.as_str(), e.id.as_str()),
                "LineStrips3D:strips"
            ),
            1
        );
        let t = &timelines[&format!("{root}/trajectory/gripper")];
        assert!(t.contains("frame") && t.contains("time"), "{t:?}");
        // `--images 1`: the first episode of each system with media has all its images, one
        // per media row; the others none.
        let first_with_media = episodes
            .iter()
            .find(|o| o.system == e.system && !o.media_streams.is_empty());
        for stream in &e.media_streams {
            let media = rt.block_on(snapshot.media(stream, &e.id)).unwrap();
            let expected = if first_with_media.is_some_and(|f| f.id == e.id) {
                media.len()
            } else {
                0
            };
            assert_eq!(
                count(&format!("{root}/camera/{}", stream.as_str()), "EncodedImage:blob"),
                expected,
                "{root} {stream}"
            );
        }
        for (i, sensor) in e.force_sensors.iter().enumerate() {
            let path = format!("{root}/force/{sensor}");
            assert_eq!(count(&path, "Arrows3D:vectors"), frames.len());
            assert_eq!(count(&path, "Arrows3D:origins"), 1, "the grid once, static");
            // The strongest contact of a pad that touched something, once, static.
            let touched = frames.iter().any(|f| {
                f.force_fields
                    .get(i)
                    .is_some_and(|field| field.values().iter().any(|v| *v != 0.0))
            });
            let strongest = format!("{path}/strongest_contact");
            assert_eq!(
                count(&strongest, "Arrows3D:vectors"),
                usize::from(touched),
                "{strongest}"
            );
        }
    }
    let tacumi = episodes.iter().find(|e| e.system == CollectionSystem::TacUmi).unwrap();
    let root = format!("/tacumi/vase_wiping/{}", tacumi.id.as_str());
    assert_eq!(
        count(&format!("{root}/plots/feasibility"), "Scalars:scalars"),
        tacumi.frame_count as usize
    );
    let around = format!("{root}/feasibility_around/frame_{}", tacumi.frame_count / 2);
    assert_eq!(count(&around, "Scalars:scalars"), 3, "one score per observation offset");
    assert!(timelines[&around].contains("observation_offset"));
    assert!(!tacumi.media_streams.is_empty() && !tacumi.force_sensors.is_empty());
    // The SLAM demo's lost frames are drawn apart from its path.
    let slam = episodes.iter().find(|e| e.system == CollectionSystem::SlamUmi).unwrap();
    let lost = rows
        .keys()
        .any(|(entity, _)| entity.starts_with(&format!("/slam-umi/vase_wiping/{}/trajectory/lost", slam.id.as_str())));
    assert!(lost, "no lost points for {}", slam.id.as_str());
    // The blueprint travels with the recording.
    assert!(print.contains("Blueprint"), "no blueprint store");
    assert!(
        rows.keys()
            .filter(|(_, c)| c == "ViewBlueprint:class_identifier")
            .count()
            >= 5
    );

    // `--connect`: the same recording streamed to a running Rerun server (which saves what it
    // receives), its gripper poses all arrived.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let received = dir.path().join("received.rrd");
    let mut viewer = Command::new(rerun_binary(&python))
        .args(["--port", &port.to_string(), "--save"])
        .arg(&received)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let listening = (0..100).any(|_| {
        std::thread::sleep(std::time::Duration::from_millis(100));
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    assert!(listening, "the rerun server did not listen on {port}");
    let teleop = episodes
        .iter()
        .find(|e| e.system == CollectionSystem::VrTeleop)
        .unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(dir.path().join("store"))
        .args([
            "viz",
            "--episodes",
            teleop.id.as_str(),
            "--connect",
            &format!("127.0.0.1:{port}"),
        ])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    std::thread::sleep(std::time::Duration::from_secs(2));
    let _ = viewer.kill();
    let _ = viewer.wait();
    // A server stopped by a signal leaves no footer; the chunks are all there.
    let streamed = rows_by_component(&rrd(
        &python,
        &["print", "--continue-on-error", "true", received.to_str().unwrap()],
    ));
    let gripper = format!("/vr-teleop/vase_wiping/{}/trajectory/gripper", teleop.id.as_str());
    let posed = rt.block_on(snapshot.frames(&teleop.id)).unwrap().len();
    assert_eq!(
        streamed.get(&(gripper, "Transform3D:translation".to_owned())).copied(),
        Some(posed)
    );

    // A selection that matches nothing is an error naming it, and writes no file.
    let none = dir.path().join("none.rrd");
    let run = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(dir.path().join("store"))
        .args(["viz", "--task", "lock openin", "-o"])
        .arg(&none)
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("no episode of version") && stderr.contains("tasks lock openin"),
        "{stderr}"
    );
    assert!(!none.exists());
}

/// `GET /v1/recording` with `query`, as the reader.
async fn get_recording(server: &support::Server, query: &[(&str, &str)]) -> reqwest::Response {
    reqwest::Client::new()
        .get(server.url("/v1/recording"))
        .query(query)
        .bearer_auth(&server.tokens.reader)
        .send()
        .await
        .unwrap()
}

/// An error answer's status and sentence.
async fn refusal(response: reqwest::Response) -> (u16, String) {
    let status = response.status().as_u16();
    let body: serde_json::Value = response.json().await.unwrap();
    (status, body["error"].as_str().unwrap_or_default().to_owned())
}

#[test]
fn the_service_streams_a_bounded_recording_that_reads_as_the_clis() {
    let test = "the_service_streams_a_bounded_recording_that_reads_as_the_clis";
    let dir = tempfile::tempdir().unwrap();
    let rt = touchline_testkit::runtime(2);
    let store = rt.block_on(viz_store(dir.path()));
    // The CLI's recording of the same selection, written whole (`rrd_bytes`' way, to a file).
    let cli = dir.path().join("cli.rrd");
    let run = Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(dir.path().join("store"))
        .args(["--json", "viz", "--images", "1", "-o"])
        .arg(&cli)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let entities: BTreeSet<String> = printed["summary"]["entities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| format!("/{}", e.as_str().unwrap()))
        .collect();
    assert!(!entities.is_empty());
    let streamed = dir.path().join("streamed.rrd");
    rt.block_on(async {
        let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
        // Images past the bound: refused before anything is read, naming the bound.
        let (status, error) = refusal(get_recording(&server, &[("images", "9")]).await).await;
        assert_eq!(status, 400, "{error}");
        assert!(error.contains("images=9") && error.contains("at most 8"), "{error}");
        // The recording streams: an answer of no stated length whose first piece (the .rrd
        // header) comes before the rest is written.
        let asked = std::time::Instant::now();
        let mut response = get_recording(&server, &[("images", "1")]).await;
        assert_eq!(response.status(), 200);
        assert!(
            response.headers().get("content-length").is_none(),
            "{:?}",
            response.headers()
        );
        let first = response.chunk().await.unwrap().unwrap();
        let first_at = asked.elapsed();
        assert!(first.starts_with(b"RRF2"), "{:?}", first.get(..8));
        let mut bytes = first.to_vec();
        while let Some(piece) = response.chunk().await.unwrap() {
            bytes.extend_from_slice(&piece);
        }
        eprintln!(
            "recording: first bytes after {:.3} s, all {} bytes after {:.3} s",
            first_at.as_secs_f64(),
            bytes.len(),
            asked.elapsed().as_secs_f64()
        );
        // Generous for a debug build on a busy machine; the header is sent before any
        // episode is read (docs/SERVICE.md).
        assert!(first_at.as_secs_f64() < 5.0, "first bytes after {first_at:?}");
        std::fs::write(&streamed, &bytes).unwrap();

        // Past the episode bound: 201 more episode rows (no frames: the bound is checked on
        // the episode table, before any frame is read).
        let snapshot = store.snapshot(None).await.unwrap();
        let mut stored = snapshot.episodes().await.unwrap();
        let before = stored.len();
        let template = stored.remove(0);
        let ghosts: Vec<EpisodeRecord> = (0..201)
            .map(|k| EpisodeRecord {
                id: EpisodeId::new(format!("ghost-{k:03}")).unwrap(),
                task: "ghost wiping".into(),
                source_sha256: format!("{k:064x}"),
                ..template.clone()
            })
            .collect();
        let mut txn = store.begin().await.unwrap();
        txn.write_episodes(&ghosts).await.unwrap();
        txn.commit("episode rows past the recording bound").await.unwrap();
        let (status, error) = refusal(get_recording(&server, &[("task", "ghost wiping")]).await).await;
        assert_eq!(status, 422, "{error}");
        assert!(
            error.contains("matches 201 episodes") && error.contains("at most 200"),
            "{error}"
        );
        let (status, error) = refusal(get_recording(&server, &[]).await).await;
        assert_eq!(status, 422, "{error}");
        assert!(error.contains(&format!("matches {} episodes", before + 201)), "{error}");
        server.stop().await;
    });

    let Some(python) = rerun_cli(test) else {
        return;
    };
    rrd(&python, &["verify", streamed.to_str().unwrap()]);
    let from_service = rows_by_component(&rrd(&python, &["print", streamed.to_str().unwrap()]));
    let from_cli = rows_by_component(&rrd(&python, &["print", cli.to_str().unwrap()]));
    // The recording's entities row for row (the blueprint's entities are named by ids of
    // their own: compared by count).
    let recorded = |rows: &BTreeMap<(String, String), usize>| -> BTreeMap<(String, String), usize> {
        rows.iter()
            .filter(|((entity, _), _)| entities.contains(entity))
            .map(|(key, n)| (key.clone(), *n))
            .collect()
    };
    let service_rows = recorded(&from_service);
    assert!(
        service_rows.keys().any(|(e, _)| e.contains("/camera/")),
        "{service_rows:?}"
    );
    assert_eq!(service_rows, recorded(&from_cli));
    let views = |rows: &BTreeMap<(String, String), usize>| {
        rows.keys()
            .filter(|(_, c)| c == "ViewBlueprint:class_identifier")
            .count()
    };
    assert!(views(&from_service) >= 5);
    assert_eq!(views(&from_service), views(&from_cli));
}

#[test]
fn the_dashboard_in_a_browser_shows_the_apis_numbers_every_chart_and_a_drill_down() {
    let test = "the_dashboard_in_a_browser_shows_the_apis_numbers_every_chart_and_a_drill_down";
    let Some((driver, chromium)) = chromedriver(test) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    touchline_testkit::runtime(2).block_on(async {
        let store = viz_store(dir.path()).await;
        let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
        let browser = Browser::start(&driver, &chromium, &PAGE_ARGS).await;
        browser.go(&server.url("/dashboard")).await;
        let page = browser
            .script(
                "const cells = [...document.querySelectorAll('#systems tbody tr')].map(r => [r.dataset.system, \
                 [...r.querySelectorAll('td[data-key]')].map(td => [td.dataset.key, td.dataset.value, td.textContent])]); \
                 const heads = [...document.querySelectorAll('#systems th[data-key]')].map(th => [th.dataset.key, th.title]); \
                 return { cells, heads, svgs: [...document.querySelectorAll('svg')].map(s => s.id), \
                   points: document.querySelectorAll('#dist-jerk_rms circle.point').length, \
                   paths: [...document.querySelectorAll('#trajectory-vase_wiping-1 polyline.path')].map(p => p.dataset.system), \
                   curves: document.querySelectorAll('#feasibility polyline.scores').length, \
                   drills: [...document.querySelectorAll('a.drill')].map(a => a.href), \
                   requests: performance.getEntriesByType('resource').map(e => e.name) };",
            )
            .await;
        // The numbers equal the API's, system by system and metric by metric.
        let quality: serde_json::Value = reqwest::Client::new()
            .get(server.url("/v1/quality?by=system"))
            .bearer_auth(&server.tokens.reader)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let groups = quality["groups"].as_array().unwrap();
        let rows = page["cells"].as_array().unwrap();
        assert_eq!(rows.len(), groups.len());
        assert_eq!(rows.len(), 3, "one row per system");
        for row in rows {
            let system = row[0].as_str().unwrap();
            let group = groups.iter().find(|g| g["system"] == system).unwrap();
            for cell in row[1].as_array().unwrap() {
                let (key, value) = (cell[0].as_str().unwrap(), cell[1].as_str().unwrap());
                let api = &group[key];
                match api.as_f64() {
                    Some(expected) => assert_eq!(value.parse::<f64>().unwrap(), expected, "{system} {key}"),
                    None => assert_eq!(value, "null", "{system} {key}: API {api}"),
                }
            }
        }
        // Every column has its definition as a tooltip.
        let heads = page["heads"].as_array().unwrap();
        assert_eq!(heads.len(), touchline_viz::MetricRow::ALL.len());
        assert!(heads.iter().all(|h| h[1].as_str().unwrap().len() > 20), "{heads:?}");
        // Every chart: a distribution per per-episode metric, top and side views, scores.
        let svgs: Vec<&str> = page["svgs"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
        for m in touchline_viz::MetricRow::ALL.iter().filter(|m| m.episode.is_some()) {
            assert!(svgs.contains(&format!("dist-{}", m.key).as_str()), "{} in {svgs:?}", m.key);
        }
        for id in ["trajectory-vase_wiping-1", "trajectory-vase_wiping-2", "feasibility"] {
            assert!(svgs.contains(&id), "{id} in {svgs:?}");
        }
        let snapshot = store.snapshot(None).await.unwrap();
        let with_jerk = snapshot
            .episodes()
            .await
            .unwrap()
            .iter()
            .filter(|e| e.quality.as_ref().is_some_and(|q| q.jerk_rms.is_finite()))
            .count();
        assert_eq!(page["points"].as_u64().unwrap() as usize, with_jerk, "one jerk point per episode");
        let paths: BTreeSet<&str> = page["paths"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
        assert_eq!(paths, BTreeSet::from(["slam-umi", "tacumi", "vr-teleop"]), "every system's paths overlaid");
        assert_eq!(page["curves"], 1, "the scored TacUMI episode");
        let base = server.url("/");
        let requests = page["requests"].as_array().unwrap();
        assert!(requests.iter().all(|r| r.as_str().unwrap().starts_with(&base)), "the page fetched {requests:?}");
        // The drill-down: the episode's page, its charts, and its recording from the service.
        let drill = page["drills"][0].as_str().unwrap().to_owned();
        let link = browser
            .call(reqwest::Method::POST, "/element", serde_json::json!({"using": "css selector", "value": "a.drill"}))
            .await;
        let element = link.as_object().and_then(|o| o.values().next()).and_then(|v| v.as_str()).unwrap().to_owned();
        browser
            .call(reqwest::Method::POST, &format!("/element/{element}/click"), serde_json::json!({}))
            .await;
        let episode = browser
            .script(
                "return { url: location.href, section: document.querySelector('section.episode')?.id, \
                 svgs: [...document.querySelectorAll('svg')].map(s => s.id), \
                 recording: document.querySelector('a.recording')?.href, \
                 metrics: document.querySelectorAll('table.metrics td[data-key]').length };",
            )
            .await;
        assert!(episode["url"].as_str().unwrap().contains("/dashboard/episodes/"));
        let id = episode["section"].as_str().unwrap().trim_start_matches("episode-").to_owned();
        assert!(drill.ends_with(&id), "{drill} vs {id}");
        assert!(episode["svgs"].as_array().unwrap().iter().any(|s| s.as_str().unwrap().ends_with("-top")));
        assert!(episode["metrics"].as_u64().unwrap() >= 6);
        let recording = reqwest::get(episode["recording"].as_str().unwrap()).await.unwrap();
        assert_eq!(recording.status(), 200);
        assert!(recording.headers()["content-disposition"].to_str().unwrap().contains(".rrd"));
        let bytes = recording.bytes().await.unwrap();
        assert!(bytes.starts_with(b"RRF2"), "{:?}", bytes.get(..8));
        // A screenshot for people, kept under the target directory.
        browser.go(&server.url("/dashboard")).await;
        let shot = browser.call(reqwest::Method::GET, "/screenshot", serde_json::Value::Null).await;
        use base64::Engine as _;
        let png = base64::engine::general_purpose::STANDARD.decode(shot.as_str().unwrap()).unwrap();
        assert!(png.starts_with(b"\x89PNG"));
        let kept = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
        std::fs::write(&kept, png).unwrap();
        eprintln!("dashboard screenshot: {}", kept.display());
        browser.stop().await;
        server.stop().await;
    });
}

/// What `script` returns once it is a string other than `""` and `"sending..."` (the edit
/// form's answer arrives asynchronously).
async fn settled_text(browser: &Browser, script: &str) -> String {
    for _ in 0..200 {
        let value = browser.script(script).await;
        let text = value.as_str().unwrap_or_default().to_owned();
        if !text.is_empty() && text != "sending..." {
            return text;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("{script}: no answer");
}

/// The drill-down as the curation front end (docs/CURATION.md): the page asks for the token
/// once and keeps it in session storage, marks the episode invalid through the API's own
/// route, and the edit is in `/v1/episodes/{id}`, the next version and the page's history.
#[test]
fn the_drill_down_marks_an_episode_invalid_through_the_api_with_the_token_asked_once() {
    let test = "the_drill_down_marks_an_episode_invalid_through_the_api_with_the_token_asked_once";
    let Some((driver, chromium)) = chromedriver(test) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    touchline_testkit::runtime(2).block_on(async {
        let store = viz_store(dir.path()).await;
        let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
        let before = store.latest_version().await.unwrap();
        let snapshot = store.snapshot(None).await.unwrap();
        let target = snapshot
            .episodes()
            .await
            .unwrap()
            .into_iter()
            .find(|e| e.valid)
            .unwrap()
            .id
            .to_string();
        let browser = Browser::start(&driver, &chromium, &PAGE_ARGS).await;
        let page = server.url(&format!("/dashboard/episodes/{target}"));
        browser.go(&page).await;
        let result = "return document.getElementById('curate-result').textContent";
        // Without a reason nothing is sent; the token is kept and its field hidden.
        browser
            .script(&format!(
                "document.getElementById('curate-token').value = {:?}; \
                 document.querySelector('button[data-op=invalid]').click(); return 0;",
                server.tokens.admin
            ))
            .await;
        assert_eq!(settled_text(&browser, result).await, "give a reason");
        assert_eq!(store.latest_version().await.unwrap(), before);
        let kept = browser
            .script("return [sessionStorage.getItem('touchline-token'), document.getElementById('token-field').hidden, document.cookie]")
            .await;
        assert_eq!(kept, serde_json::json!([server.tokens.admin, true, ""]));
        // With one, the edit goes through the API and commits the next version.
        browser
            .script(
                "document.getElementById('curate-reason').value = 'gripper slipped'; \
                 document.querySelector('button[data-op=invalid]').click(); return 0;",
            )
            .await;
        let said = settled_text(&browser, result).await;
        assert_eq!(said, format!("committed as version {}", before + 1));
        let detail = server
            .get_json(&format!("/v1/episodes/{target}"), &server.tokens.reader)
            .await;
        assert_eq!(detail["valid"], false, "{detail}");
        assert_eq!(detail["version"], before + 1);
        let record = store
            .snapshot(Some(before + 1))
            .await
            .unwrap()
            .episode(&touchline_store::EpisodeId::new(target.as_str()).unwrap())
            .await
            .unwrap();
        assert_eq!(record.invalid_reason.as_deref(), Some("gripper slipped"));
        // The page of the new version shows the edit, by the token's name.
        browser.go(&page).await;
        let history = browser
            .script("return [...document.querySelectorAll('#history tbody td')].map(td => td.textContent)")
            .await;
        let cells: Vec<&str> = history.as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
        assert_eq!(cells.first().copied(), Some((before + 1).to_string().as_str()), "{cells:?}");
        assert!(cells.contains(&"admin") && cells.contains(&"gripper slipped"), "{cells:?}");
        let audit = server.get_json("/v1/audit", &server.tokens.admin).await.to_string();
        assert!(audit.contains("episodes.set_valid"), "{audit}");
        browser.stop().await;
        server.stop().await;
    });
}
