//! The dataset service against a real server on a loopback port, over SQLite and (where
//! `TOUCHLINE_TEST_POSTGRES` names one) PostgreSQL: uploads of every system become jobs and
//! episodes, batches equal the sampler's bytes and resume from a cursor, the auth matrix,
//! bad uploads change nothing, interrupted uploads resume, replicas agree, restarts lose no
//! job.

#![allow(
    clippy::too_many_lines,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

mod support;

use std::path::Path;
use std::time::Duration;

use futures::StreamExt as _;
use touchline_api::{BatchRequest, Cursor, JobState, ServiceConfig};
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_store::Store;
use touchline_store::arrow::record_batch::RecordBatch;
use touchline_transforms::{DrawOptions, PairSpec, draw_pairs};

use support::{
    Server, database_kinds, decode, fixtures, fresh_database, lerobot_store, new_store, serve_fresh, tar_folder,
    zip_folder,
};

const WAIT: Duration = Duration::from_secs(120);

fn small_spec() -> PairSpec {
    PairSpec {
        batch_size: 8,
        image_side: Some(32),
        ..Default::default()
    }
}

async fn post_batches(server: &Server, token: &str, request: &BatchRequest) -> Vec<u8> {
    let response = server.client(token).batch_bytes(request).await.unwrap();
    assert_eq!(
        response.headers()["content-type"],
        touchline_api::ARROW_STREAM,
        "the batch stream's media type"
    );
    response.bytes().await.unwrap().to_vec()
}

/// Each system's fixture uploaded as its users send it, followed to the end of its job,
/// read back, and streamed as batches that equal the sampler's own bytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn uploads_of_every_system_become_episodes_and_batches_equal_the_sampler() {
    for kind in database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = new_store(&dir.path().join("store")).await;
        let (_, server) = serve_fresh(&store, dir.path(), kind, ServiceConfig::default()).await;
        let uploader = server.client(&server.tokens.uploader);

        let lerobot_zip = dir.path().join("pick_and_place.zip");
        zip_folder(&fixtures().join("lerobot/v30"), "pick_and_place", &lerobot_zip);
        let bag_tar = dir.path().join("vr_bag.tar");
        tar_folder(&fixtures().join("vr_teleop/clean"), "vr_bag", &bag_tar);
        let uploads = [
            (lerobot_zip.clone(), "tacumi"),
            (fixtures().join("slam_umi/dataset.zarr.zip"), "slam-umi"),
            (bag_tar, "vr-teleop"),
            (fixtures().join("vr_teleop/gappy.mcap"), "vr-teleop"),
        ];
        let mut versions = Vec::new();
        for (path, system) in &uploads {
            let accepted = uploader.upload(path, None).await.unwrap();
            assert!(!accepted.duplicate, "{kind}: {}", path.display());
            assert_eq!(accepted.job.state, JobState::Queued);
            let job = uploader.wait_job(&accepted.job.id, WAIT).await.unwrap();
            assert_eq!(
                job.state,
                JobState::Succeeded,
                "{kind}: {} failed: {:?}",
                path.display(),
                job.error
            );
            let report = job.report.as_ref().unwrap();
            assert_eq!(report["system"], *system, "{kind}: {}", path.display());
            assert!(report["episodes"].as_array().is_some_and(|e| !e.is_empty()), "{report}");
            versions.push(job.version.unwrap());
        }
        assert_eq!(versions, vec![1, 2, 3, 4], "{kind}: one version per upload");

        // The same bytes again: the first job, nothing ingested.
        let again = uploader.upload(&lerobot_zip, None).await.unwrap();
        assert!(again.duplicate);
        assert_eq!(again.job.version, Some(1));
        assert_eq!(store.latest_version().await.unwrap(), 4);

        // Reads.
        let http = reqwest::Client::new();
        let reader = &server.tokens.reader;
        let page: serde_json::Value = http
            .get(server.url("/v1/episodes?system=tacumi&limit=1"))
            .bearer_auth(reader)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let tacumi = store
            .snapshot(None)
            .await
            .unwrap()
            .episodes()
            .await
            .unwrap()
            .into_iter()
            .filter(|e| e.system == touchline_store::CollectionSystem::TacUmi)
            .collect::<Vec<_>>();
        assert_eq!(page["total"], tacumi.len());
        assert_eq!(page["episodes"].as_array().unwrap().len(), 1);
        let first = &tacumi[0];
        assert_eq!(page["episodes"][0]["id"], first.id.to_string());
        assert_eq!(page["episodes"][0]["task"], first.task);
        let detail: serde_json::Value = http
            .get(server.url(&format!("/v1/episodes/{}?version=1", first.id)))
            .bearer_auth(reader)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(detail["version"], 1);
        assert_eq!(detail["frames"], first.frame_count);
        assert_eq!(detail["source_sha256"], first.source_sha256);
        let frames: serde_json::Value = http
            .get(server.url(&format!("/v1/episodes/{}/frames?start=2&end=5", first.id)))
            .bearer_auth(reader)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let stored = store.snapshot(None).await.unwrap().frames(&first.id).await.unwrap();
        let json_frames = frames["frames"].as_array().unwrap();
        assert_eq!(json_frames.len(), 3);
        let p = stored[2].arms[0].base_from_ee.unwrap().translation;
        assert_eq!(json_frames[0]["index"], 2);
        assert!((json_frames[0]["arms"][0]["position"][0].as_f64().unwrap() - p.x).abs() < 1e-12);
        let arrow = http
            .get(server.url(&format!("/v1/episodes/{}/frames?format=arrow", first.id)))
            .bearer_auth(reader)
            .send()
            .await
            .unwrap()
            .bytes()
            .await
            .unwrap();
        let rows: usize = decode(&arrow).iter().map(RecordBatch::num_rows).sum();
        assert_eq!(rows, first.frame_count as usize);
        let stream = &first.media_streams[0];
        let png = http
            .get(server.url(&format!("/v1/episodes/{}/media/{stream}/0", first.id)))
            .bearer_auth(reader)
            .send()
            .await
            .unwrap();
        assert_eq!(png.headers()["content-type"], "image/png");
        let png = png.bytes().await.unwrap();
        assert!(png.starts_with(b"\x89PNG"), "a PNG");

        // Batches: the server's bytes are the sampler's bytes (episodes of one layout: the
        // single-arm TacUMI ones).
        let mut spec = small_spec();
        spec.episodes.systems = vec![touchline_store::CollectionSystem::TacUmi];
        let request = BatchRequest {
            spec: spec.clone(),
            cursor: Cursor {
                version: Some(4),
                ..Cursor::default()
            },
        };
        let served = post_batches(&server, reader, &request).await;
        let mut direct = Vec::new();
        draw_pairs(
            store.snapshot(Some(4)).await.unwrap(),
            spec.clone(),
            &DrawOptions::default(),
            Some(&mut direct),
        )
        .await
        .unwrap();
        assert!(
            served == direct,
            "{kind}: served {} bytes, the sampler {}",
            served.len(),
            direct.len()
        );
        let all = decode(&served);
        assert!(all.len() >= 3, "enough batches to resume inside: {}", all.len());

        // Resumption from a cursor: exactly the batches from k on.
        let k = 2;
        let resumed = decode(
            &post_batches(
                &server,
                reader,
                &BatchRequest {
                    spec: spec.clone(),
                    cursor: Cursor {
                        version: Some(4),
                        start_batch: k,
                        ..Cursor::default()
                    },
                },
            )
            .await,
        );
        assert_eq!(resumed.len(), all.len() - k);
        assert!(
            resumed.iter().zip(&all[k..]).all(|(a, b)| a == b),
            "the batches from {k} on"
        );

        // Sharding: ranks 0 and 1 of 2 interleave into the whole epoch.
        let mut shards = Vec::new();
        for rank in 0..2 {
            shards.push(decode(
                &post_batches(
                    &server,
                    reader,
                    &BatchRequest {
                        spec: spec.clone(),
                        cursor: Cursor {
                            version: Some(4),
                            rank,
                            world_size: 2,
                            ..Cursor::default()
                        },
                    },
                )
                .await,
            ));
        }
        for (b, batch) in all.iter().enumerate() {
            assert!(
                shards[b % 2][b / 2] == *batch,
                "batch {b} is rank {}'s {}",
                b % 2,
                b / 2
            );
        }
        // The Rust client decodes the same batches as they arrive.
        let streamed: Vec<RecordBatch> = server
            .client(reader)
            .batches(&request)
            .await
            .unwrap()
            .map(|b| b.unwrap())
            .collect()
            .await;
        assert!(streamed == all);

        // With negatives and noise off, the same endpoint feeds base-policy training: one
        // observation window and clean action chunk per sample.
        let mut base_policy = spec.clone();
        base_policy.group_size = 1;
        base_policy.noise.mode = touchline_transforms::NoiseMode::None;
        let plain = decode(
            &post_batches(
                &server,
                reader,
                &BatchRequest {
                    spec: base_policy,
                    cursor: Cursor {
                        version: Some(4),
                        limit: Some(2),
                        ..Cursor::default()
                    },
                },
            )
            .await,
        );
        assert_eq!(plain.len(), 2);
        for batch in &plain {
            assert_eq!(batch.column_by_name("action"), batch.column_by_name("noised_action"));
            assert_eq!(batch.column_by_name("noise").unwrap().null_count(), batch.num_rows());
        }

        // A client that goes away stops the work for it.
        let metric = |text: &str, name: &str| -> f64 {
            text.lines()
                .find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok()))
                .unwrap_or(f64::NAN)
        };
        let response = server.client(reader).batch_bytes(&request).await.unwrap();
        let mut body = response.bytes_stream();
        body.next().await.unwrap().unwrap();
        drop(body);
        let mut open = f64::NAN;
        for _ in 0..50 {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let text = http
                .get(server.url("/metrics"))
                .send()
                .await
                .unwrap()
                .text()
                .await
                .unwrap();
            open = metric(&text, "touchline_batch_streams_open ");
            if open == 0.0 {
                break;
            }
        }
        assert_eq!(open, 0.0, "the stream's task ended when its client left");

        // Metrics count what happened.
        let metrics = http
            .get(server.url("/metrics"))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        assert!(metrics.contains("touchline_jobs{state=\"succeeded\"} 4"), "{metrics}");
        assert!(metrics.contains("touchline_batches_total"), "{metrics}");
        server.stop().await;
    }
}

/// Every route of the OpenAPI document, with no token, a bad token and each role: 401 without
/// a valid token on /v1, 403 below the route's role, neither at or above it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_auth_matrix_holds_on_every_route() {
    for kind in database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = new_store(&dir.path().join("store")).await;
        let (_, server) = serve_fresh(&store, dir.path(), kind, ServiceConfig::default()).await;
        let openapi = touchline_api::openapi();
        let doc = serde_json::to_value(&openapi).unwrap();
        let http = reqwest::Client::new();
        let tokens = [
            ("reader", server.tokens.reader.clone()),
            ("uploader", server.tokens.uploader.clone()),
            ("admin", server.tokens.admin.clone()),
        ];
        let mut checked = 0;
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, _) in item.as_object().unwrap() {
                let needs = if !path.starts_with("/v1/") {
                    None
                } else if path.starts_with("/v1/tokens") || path == "/v1/audit" {
                    Some(2)
                } else if (path.starts_with("/v1/uploads") && method != "get")
                    || path == "/v1/episodes/edit"
                    || (path == "/v1/episodes/{id}" && method == "patch")
                {
                    // Uploads and edits (an uploader edits only the episodes of their uploads).
                    Some(1)
                } else {
                    Some(0)
                };
                let url = server.url(
                    &path
                        .replace("{id}", "00000000-0000-0000-0000-000000000000")
                        .replace("{name}", "nobody")
                        .replace("{stream}", "wrist")
                        .replace("{frame}", "0"),
                );
                let send = |token: Option<&str>| {
                    let mut request = http.request(method.to_uppercase().parse().unwrap(), &url);
                    if let Some(token) = token {
                        request = request.bearer_auth(token);
                    }
                    async move { request.send().await.unwrap().status().as_u16() }
                };
                let anonymous = send(None).await;
                let forged = send(Some("tl_0000")).await;
                match needs {
                    None => assert!(
                        anonymous != 401 && anonymous != 403,
                        "{method} {path}: {anonymous} without a token"
                    ),
                    Some(_) => {
                        assert_eq!(anonymous, 401, "{method} {path} without a token");
                        assert_eq!(forged, 401, "{method} {path} with an unknown token");
                    }
                }
                for (level, (role, token)) in tokens.iter().enumerate() {
                    let status = send(Some(token)).await;
                    match needs {
                        Some(needed) if level < needed => assert_eq!(status, 403, "{method} {path} as {role}"),
                        _ => assert!(status != 401 && status != 403, "{method} {path} as {role}: {status}"),
                    }
                }
                checked += 1;
            }
        }
        assert!(checked >= 20, "every route: {checked}");
        // A revoked token is refused from then on.
        let admin = &server.tokens.admin;
        let made: serde_json::Value = http
            .post(server.url("/v1/tokens"))
            .bearer_auth(admin)
            .json(&serde_json::json!({"name": "temp", "role": "reader"}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let temp = made["token"].as_str().unwrap().to_owned();
        let status = |token: String| {
            let http = http.clone();
            let url = server.url("/v1/info");
            async move { http.get(url).bearer_auth(token).send().await.unwrap().status().as_u16() }
        };
        assert_eq!(status(temp.clone()).await, 200);
        let revoked = http
            .delete(server.url("/v1/tokens/temp"))
            .bearer_auth(admin)
            .send()
            .await
            .unwrap();
        assert_eq!(revoked.status().as_u16(), 204);
        assert_eq!(status(temp).await, 401);
        let audit = server.service.db().audit_log(100).await.unwrap();
        assert!(
            audit
                .iter()
                .any(|a| a.actor == "admin" && a.action == "token.revoke" && a.target == "temp" && a.result == "ok"),
            "{audit:?}"
        );
        server.stop().await;
    }
}

async fn status_and_error(response: reqwest::Response) -> (u16, String) {
    let status = response.status().as_u16();
    let body: serde_json::Value = response.json().await.unwrap_or_default();
    (status, body["error"].as_str().unwrap_or("").to_owned())
}

/// Truncated, garbage, wrong-system, zip-slip and oversize uploads: a 4xx whose sentence
/// says what was wrong, no job, and the store unchanged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_get_a_clear_4xx_and_change_nothing() {
    for kind in database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = new_store(&dir.path().join("store")).await;
        let database = fresh_database(kind, dir.path()).await;
        let mut config = ServiceConfig::default();
        config.max_upload_bytes = 200_000;
        let server = Server::start(&store, &dir.path().join("service"), &database, config, None).await;
        let http = reqwest::Client::new();
        let upload = |query: &'static str, body: Vec<u8>| {
            let request = http
                .post(server.url(&format!("/v1/uploads?{query}")))
                .bearer_auth(&server.tokens.uploader)
                .body(body);
            async move { status_and_error(request.send().await.unwrap()).await }
        };
        let mcap = std::fs::read(fixtures().join("vr_teleop/gappy.mcap")).unwrap();
        let (status, error) = upload("filename=cut.mcap", mcap[..mcap.len() / 2].to_vec()).await;
        assert_eq!(status, 422, "{error}");
        assert!(error.contains("truncated"), "{error}");
        let (status, error) = upload("filename=x.bin", b"not a recording at all".to_vec()).await;
        assert_eq!(status, 415, "{error}");
        assert!(error.contains("not an MCAP file, a zip or a tar"), "{error}");
        let lerobot_zip = dir.path().join("ds.zip");
        zip_folder(&fixtures().join("lerobot/v30"), "ds", &lerobot_zip);
        let (status, error) = upload("filename=ds.zip&system=vr-teleop", std::fs::read(&lerobot_zip).unwrap()).await;
        assert_eq!(status, 422, "{error}");
        assert!(
            error.contains("system=vr-teleop") && error.contains("tacumi"),
            "{error}"
        );
        let (status, error) = upload("system=lab-arm", b"x".to_vec()).await;
        assert_eq!(status, 422, "{error}");
        assert!(error.contains("lab-arm"), "{error}");
        let slip = {
            use std::io::Write as _;
            let mut out = std::io::Cursor::new(Vec::new());
            let mut zip = zip::ZipWriter::new(&mut out);
            zip.start_file("ds/meta/info.json", zip::write::SimpleFileOptions::default())
                .unwrap();
            zip.write_all(b"{}").unwrap();
            zip.start_file("../../etc/cron.d/evil", zip::write::SimpleFileOptions::default())
                .unwrap();
            zip.write_all(b"* * * * * root sh").unwrap();
            zip.finish().unwrap();
            out.into_inner()
        };
        let (status, error) = upload("filename=slip.zip", slip).await;
        assert_eq!(status, 422, "{error}");
        assert!(
            error.contains("../../etc/cron.d/evil") && error.contains("outside the archive"),
            "{error}"
        );
        let (status, error) = upload("filename=big.mcap", vec![0u8; 300_000]).await;
        assert_eq!(status, 413, "{error}");
        assert!(error.contains("max_upload_bytes"), "{error}");

        assert_eq!(store.latest_version().await.unwrap(), 0, "nothing was committed");
        assert!(
            server.service.db().jobs(None, 100).await.unwrap().is_empty(),
            "no job was made"
        );
        let leftovers: Vec<_> = walk(&dir.path().join("service/uploads"));
        assert!(leftovers.is_empty(), "refused bytes are deleted: {leftovers:?}");
        assert!(!dir.path().join("etc").exists());

        // Accepted as a LeRobot dataset by its layout, refused by ingest: the job fails with
        // one sentence naming the file inside the archive, and the store is unchanged.
        let broken = {
            use std::io::Write as _;
            let mut out = std::io::Cursor::new(Vec::new());
            let mut zip = zip::ZipWriter::new(&mut out);
            zip.start_file("broken/meta/info.json", zip::write::SimpleFileOptions::default())
                .unwrap();
            zip.write_all(br#"{"codebase_version": "v3.0", "fps": "thirty"}"#)
                .unwrap();
            zip.finish().unwrap();
            out.into_inner()
        };
        let broken_path = dir.path().join("broken.zip");
        std::fs::write(&broken_path, &broken).unwrap();
        let client = server.client(&server.tokens.uploader);
        let accepted = client.upload(&broken_path, None).await.unwrap();
        let job = client.wait_job(&accepted.job.id, WAIT).await.unwrap();
        assert_eq!(job.state, JobState::Failed);
        let why = job.error.unwrap();
        assert!(why.contains("broken/meta/info.json"), "{why}");
        assert!(!why.contains("/jobs/"), "paths as the uploader knows them: {why}");
        assert_eq!(why.lines().count(), 1, "{why}");
        // After a failure the same bytes may come again (a fixed configuration): a new job.
        let again = client.upload(&broken_path, None).await.unwrap();
        assert!(!again.duplicate && again.job.id != accepted.job.id);
        client.wait_job(&again.job.id, WAIT).await.unwrap();
        assert_eq!(store.latest_version().await.unwrap(), 0, "nothing was committed");
        server.stop().await;
    }
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.path().is_dir() {
                stack.push(e.path());
            } else {
                files.push(e.path());
            }
        }
    }
    files
}

/// A connection cut in the middle of a piece keeps what arrived; the client continues from
/// the server's offset and the recording lands once, with the sha256 of all its bytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_upload_resumes_from_the_last_byte_the_server_has() {
    use sha2::Digest as _;
    use tokio::io::AsyncWriteExt as _;
    for kind in database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = new_store(&dir.path().join("store")).await;
        let (_, server) = serve_fresh(&store, dir.path(), kind, ServiceConfig::default()).await;
        let path = fixtures().join("slam_umi/dataset.zarr.zip");
        let bytes = std::fs::read(&path).unwrap();
        let http = reqwest::Client::new();
        let created: serde_json::Value = http
            .post(server.url(&format!(
                "/v1/uploads/resumable?filename=dataset.zarr.zip&size={}",
                bytes.len()
            )))
            .bearer_auth(&server.tokens.uploader)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let id = created["id"].as_str().unwrap().to_owned();
        // A PATCH that announces every byte but dies after 6000 of them.
        let mut socket = tokio::net::TcpStream::connect(server.addr).await.unwrap();
        let head = format!(
            "PATCH /v1/uploads/{id} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\nUpload-Offset: 0\r\n\
             Content-Type: application/offset+octet-stream\r\nContent-Length: {}\r\n\r\n",
            server.tokens.uploader,
            bytes.len()
        );
        socket.write_all(head.as_bytes()).await.unwrap();
        socket.write_all(&bytes[..6000]).await.unwrap();
        socket.flush().await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        drop(socket);
        let client = server.client(&server.tokens.uploader);
        let mut offset = 0;
        for _ in 0..50 {
            offset = client.upload_offset(&id).await.unwrap();
            if offset == 6000 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert_eq!(offset, 6000, "the server kept the bytes that arrived");
        // A PATCH from the wrong offset is refused with the right one.
        let wrong = http
            .patch(server.url(&format!("/v1/uploads/{id}")))
            .bearer_auth(&server.tokens.uploader)
            .header("upload-offset", "0")
            .body(bytes.clone())
            .send()
            .await
            .unwrap();
        let (status, error) = status_and_error(wrong).await;
        assert_eq!(status, 409);
        assert!(error.contains("Upload-Offset: 6000"), "{error}");
        let accepted = client.resume(&path, &id, 4096, 3).await.unwrap();
        assert_eq!(
            accepted.upload.sha256.as_deref(),
            Some(hex::encode(sha2::Sha256::digest(&bytes)).as_str())
        );
        let job = client.wait_job(&accepted.job.id, WAIT).await.unwrap();
        assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
        assert_eq!(store.latest_version().await.unwrap(), 1);
        // The whole file through the resumable path in pieces is a duplicate now.
        let again = client.upload_resumable(&path, None, 5000, 0).await.unwrap();
        assert!(again.duplicate && again.job.id == accepted.job.id);
        server.stop().await;
    }
}

/// Two servers over the same store and the same database answer the same batch request
/// with the same bytes, and either reads the jobs the other made.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_servers_over_one_store_and_database_serve_identical_batches() {
    for kind in database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = new_store(&dir.path().join("store")).await;
        let database = fresh_database(kind, dir.path()).await;
        let one = Server::start(
            &store,
            &dir.path().join("service"),
            &database,
            ServiceConfig::default(),
            None,
        )
        .await;
        let two = Server::start(
            &Store::builder(dir.path().join("store")).open().await.unwrap(),
            &dir.path().join("service"),
            &database,
            ServiceConfig::default(),
            Some(one.tokens.clone()),
        )
        .await;
        let path = fixtures().join("vr_teleop/gappy.mcap");
        let accepted = one
            .client(&one.tokens.uploader)
            .upload(&path, Some("vr-teleop"))
            .await
            .unwrap();
        // The job is visible from the other replica, whichever runs it.
        let job = two
            .client(&two.tokens.reader)
            .wait_job(&accepted.job.id, WAIT)
            .await
            .unwrap();
        assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
        // The same bytes at the other replica: its first job.
        let again = two.client(&two.tokens.uploader).upload(&path, None).await.unwrap();
        assert!(again.duplicate && again.job.id == accepted.job.id);
        let request = BatchRequest {
            spec: PairSpec {
                seed: 11,
                ..small_spec()
            },
            cursor: Cursor::default(),
        };
        let a = post_batches(&one, &one.tokens.reader, &request).await;
        let b = post_batches(&two, &two.tokens.reader, &request).await;
        assert!(!decode(&a).is_empty());
        assert!(a == b, "{kind}: replicas differ ({} vs {} bytes)", a.len(), b.len());
        one.stop().await;
        two.stop().await;
    }
}

/// A server that dies during a job (no shutdown, its lease left to lapse) loses nothing: the
/// next server takes the job and the recording lands once. A graceful stop parks the job.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restart_during_a_job_resumes_it_and_it_lands_once() {
    for kind in database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = new_store(&dir.path().join("store")).await;
        let database = fresh_database(kind, dir.path()).await;
        // A recording long enough that the job is still running when the server dies.
        let recordings = dir.path().join("recordings");
        let options = touchline_sim::SimulateOptions {
            demos_per_task: 2,
            tasks: vec![touchline_sim::Task::VaseWiping],
            duration_scale: 3.0,
            ..Default::default()
        };
        let written = {
            let recordings = recordings.clone();
            tokio::task::spawn_blocking(move || touchline_sim::simulate(&recordings, &options).unwrap())
                .await
                .unwrap()
        };
        let lerobot = written
            .iter()
            .find(|w| w.system == touchline_store::CollectionSystem::TacUmi)
            .unwrap();
        let archive = dir.path().join("long.zip");
        zip_folder(&lerobot.path, "long", &archive);
        let mut config = ServiceConfig::default();
        config.job_lease_s = 1;
        config.shutdown_grace_s = 0;
        let service_dir = dir.path().join("service");
        let first = Server::start(&store, &service_dir, &database, config.clone(), None).await;
        let tokens = first.tokens.clone();
        let accepted = first.client(&tokens.uploader).upload(&archive, None).await.unwrap();
        let db = first.service.db().clone();
        loop {
            let job = db.job(&accepted.job.id).await.unwrap().unwrap();
            assert!(
                !job.state.is_final(),
                "the job ended before the server died: make the recording longer"
            );
            if job.state == JobState::Running && job.stage != "queued" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        first.kill().await;
        let job = db.job(&accepted.job.id).await.unwrap().unwrap();
        assert_eq!(job.state, JobState::Running, "a dead server's job still looks running");
        let second = Server::start(&store, &service_dir, &database, config.clone(), Some(tokens.clone())).await;
        let job = second
            .client(&tokens.reader)
            .wait_job(&accepted.job.id, WAIT)
            .await
            .unwrap();
        assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
        assert_eq!(job.attempts, 2, "taken over after the lease lapsed");
        assert_eq!(store.latest_version().await.unwrap(), 1, "landed once");
        let episodes = store.snapshot(None).await.unwrap().episodes().await.unwrap().len();
        assert_eq!(
            Some(episodes),
            job.report.as_ref().and_then(|r| r["episodes"].as_array()).map(Vec::len)
        );

        // A graceful stop with no grace parks a running job; the next start finishes it.
        let mcap = fixtures().join("vr_teleop/gappy.mcap");
        let tar = dir.path().join("again.tar");
        tar_folder(&lerobot.path, "again", &tar);
        // Different bytes (a tar of the same folder): a new job.
        let parked = second.client(&tokens.uploader).upload(&tar, None).await.unwrap();
        assert!(!parked.duplicate);
        loop {
            let job = db.job(&parked.job.id).await.unwrap().unwrap();
            if job.state == JobState::Running || job.state.is_final() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        second.stop().await;
        let job = db.job(&parked.job.id).await.unwrap().unwrap();
        assert!(
            job.state == JobState::Queued || job.state.is_final(),
            "a graceful stop parks or finishes its job: {:?}",
            job.state
        );
        let third = Server::start(&store, &service_dir, &database, config, Some(tokens.clone())).await;
        let job = third
            .client(&tokens.reader)
            .wait_job(&parked.job.id, WAIT)
            .await
            .unwrap();
        assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
        let report = job.report.unwrap();
        assert_eq!(
            report["already_present"], true,
            "the same episodes are not stored twice: {report}"
        );
        let _ = mcap;
        third.stop().await;
    }
}

/// Job progress as server-sent events, ending with `done`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_events_stream_progress_until_done() {
    let dir = tempfile::tempdir().unwrap();
    let store = new_store(&dir.path().join("store")).await;
    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", ServiceConfig::default()).await;
    let zip = dir.path().join("ds.zip");
    zip_folder(&fixtures().join("lerobot/v30"), "ds", &zip);
    let accepted = server.client(&server.tokens.uploader).upload(&zip, None).await.unwrap();
    let response = reqwest::Client::new()
        .get(server.url(&format!("/v1/jobs/{}/events", accepted.job.id)))
        .bearer_auth(&server.tokens.reader)
        .send()
        .await
        .unwrap();
    assert_eq!(response.headers()["content-type"], "text/event-stream");
    let text = tokio::time::timeout(WAIT, response.text()).await.unwrap().unwrap();
    let events: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("event: ")).collect();
    assert_eq!(events.last(), Some(&"done"), "{text}");
    assert!(events.len() >= 2, "progress before done: {text}");
    let last_data = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .next_back()
        .unwrap();
    let job: serde_json::Value = serde_json::from_str(last_data).unwrap();
    assert_eq!(job["state"], "succeeded");
    server.stop().await;
}

async fn get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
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
async fn info_versions_and_dashboard_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let store = new_store(&dir.path().join("store")).await;
    let bag = fixtures().join("vr_teleop/clean");
    let report = ingest_path(&store, &bag, None, &IngestConfig::default(), &NoProgress)
        .await
        .unwrap();
    assert_eq!(report.version, Some(1));
    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", ServiceConfig::default()).await;
    let http = reqwest::Client::new();
    let (status, body) = get(server.addr, "/healthz").await;
    assert_eq!((status, body.as_str()), (200, "ok"));
    let info = server.get_json("/v1/info", &server.tokens.reader).await;
    assert_eq!(info["episodes"], 1);
    assert_eq!(info["frames"], 61);
    assert_eq!(info["systems"]["vr-teleop"], 1);
    let old = http
        .get(server.url("/v1/info?version=0"))
        .bearer_auth(&server.tokens.reader)
        .send()
        .await
        .unwrap();
    assert_eq!(old.status().as_u16(), 200);
    assert!(old.text().await.unwrap().contains("\"episodes\":0"));
    let (status, error) = status_and_error(
        http.get(server.url("/v1/info?version=9"))
            .bearer_auth(&server.tokens.reader)
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 404);
    assert!(error.contains("version 9 does not exist"), "{error}");
    let (status, body) = get(server.addr, "/dashboard").await;
    assert_eq!(status, 200);
    // The per-task row of the VR bag: one attempt, valid.
    let row = body
        .split("<tr data-system=\"vr-teleop\" data-task=\"vase wiping\">")
        .nth(1)
        .and_then(|r| r.split("</tr>").next())
        .unwrap_or_else(|| panic!("{body}"));
    assert!(row.contains("data-key=\"attempts\" data-value=\"1\">1</td>"), "{row}");
    assert!(row.contains("data-key=\"valid\" data-value=\"1\">1</td>"), "{row}");
    let response = http.get(server.url("/healthz")).send().await.unwrap();
    assert!(
        response.headers().contains_key("x-request-id"),
        "every answer carries a request id"
    );
    server.stop().await;
}

/// The dashboard's page is computed once per store version (`touchline_dashboard_renders_total`
/// counts the computations) and again, without a viewer asking, once a version lands; with
/// `dashboard_needs_token` it needs a reader's token, which a browser sends as the password
/// of HTTP Basic authentication (the 401 asks for it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_is_computed_once_per_version_and_may_need_a_readers_token() {
    let dir = tempfile::tempdir().unwrap();
    let store = new_store(&dir.path().join("store")).await;
    let bag = fixtures().join("vr_teleop/clean");
    support::ingest(&store, &bag).await;
    let config = ServiceConfig {
        dashboard_needs_token: true,
        dashboard_refresh_s: 1,
        ..Default::default()
    };
    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", config).await;
    let http = reqwest::Client::new();
    let renders = || async {
        let text = http
            .get(server.url("/metrics"))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        text.lines()
            .find_map(|l| l.strip_prefix("touchline_dashboard_renders_total "))
            .and_then(|v| v.trim().parse::<u64>().ok())
            .unwrap_or_else(|| panic!("no dashboard counter in {text}"))
    };
    // No token: refused, and asked for in a form a browser prompts for.
    let refused = http.get(server.url("/dashboard")).send().await.unwrap();
    assert_eq!(refused.status().as_u16(), 401);
    let challenges: Vec<String> = refused
        .headers()
        .get_all("www-authenticate")
        .iter()
        .map(|v| v.to_str().unwrap().to_owned())
        .collect();
    assert!(
        challenges.iter().any(|c| c.starts_with("Basic realm=")),
        "{challenges:?}"
    );
    // The /v1 routes take no Basic credentials (a browser would resend them cross-site).
    let basic_v1 = http
        .get(server.url("/v1/info"))
        .basic_auth("lab", Some(&server.tokens.reader))
        .send()
        .await
        .unwrap();
    assert_eq!(basic_v1.status().as_u16(), 401);
    let wrong = http
        .get(server.url("/dashboard"))
        .basic_auth("lab", Some("not-a-token"))
        .send()
        .await
        .unwrap();
    assert_eq!(wrong.status().as_u16(), 401);
    assert_eq!(renders().await, 0, "a refused viewer computes nothing");
    let page = |auth: &'static str| {
        let (http, url, token) = (http.clone(), server.url("/dashboard"), server.tokens.reader.clone());
        async move {
            let request = http.get(url);
            let request = match auth {
                "basic" => request.basic_auth("lab", Some(token)),
                _ => request.bearer_auth(token),
            };
            let response = request.send().await.unwrap();
            assert_eq!(response.status().as_u16(), 200);
            assert!(
                response.headers()["content-type"]
                    .to_str()
                    .unwrap()
                    .starts_with("text/html")
            );
            response.text().await.unwrap()
        }
    };
    let first = page("basic").await;
    assert!(first.contains("data-system=\"vr-teleop\""), "{first}");
    let rows = |page: &str| page.matches("<tr data-system=").count();
    for _ in 0..4 {
        assert_eq!(page("bearer").await, first);
    }
    assert_eq!(renders().await, 1, "five views of one version, one computation");
    // A version lands from another writer of the store: the viewed dashboard is computed
    // again before anyone asks.
    support::ingest(&store, &fixtures().join("lerobot/v30")).await;
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while renders().await < 2 {
        assert!(
            std::time::Instant::now() < deadline,
            "the dashboard was not computed again"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let second = page("bearer").await;
    assert!(
        rows(&second) > rows(&first),
        "the LeRobot dataset's system has its rows: {second}"
    );
    assert_eq!(renders().await, 2, "the new version's page was the one computed ahead");
    // The episode pages come from the same computation.
    let id = second
        .split("/dashboard/episodes/")
        .nth(1)
        .and_then(|rest| rest.split('"').next())
        .unwrap()
        .to_owned();
    let episode = http
        .get(server.url(&format!("/dashboard/episodes/{id}")))
        .bearer_auth(&server.tokens.reader)
        .send()
        .await
        .unwrap();
    assert_eq!(episode.status().as_u16(), 200);
    assert_eq!(renders().await, 2);
    server.stop().await;
}

/// A selection of episodes that cannot share a batch is the client's to narrow (422 with the
/// sentence naming the episode and field); a server error's answer names the request, not
/// the server's paths or cause chain, which go to the log.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_errors_name_the_request_and_unbatchable_selections_get_422() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = lerobot_store(&store_dir).await;
    ingest_path(
        &store,
        &fixtures().join("lerobot_bi_arx5"),
        None,
        &IngestConfig::default(),
        &NoProgress,
    )
    .await
    .unwrap();
    let (_, server) = serve_fresh(&store, dir.path(), "sqlite", ServiceConfig::default()).await;
    let http = reqwest::Client::new();
    // The one-arm TacUMI fixture beside bi_arx5's two arms, with the default spec.
    let response = http
        .post(server.url("/v1/batches"))
        .bearer_auth(&server.tokens.reader)
        .json(&serde_json::json!({}))
        .send()
        .await
        .unwrap();
    let (status, error) = status_and_error(response).await;
    assert_eq!(status, 422, "{error}");
    assert!(
        error.contains("arms: expected 2") && error.contains("select episodes by system or task"),
        "{error}"
    );
    // A server error: the store's frames files gone under the running server.
    let episodes = server.get_json("/v1/episodes", &server.tokens.reader).await;
    let id = episodes["episodes"][0]["id"].as_str().unwrap().to_owned();
    for file in walk(&store_dir) {
        if file.to_string_lossy().contains("frames") && file.extension().is_some_and(|e| e == "parquet") {
            std::fs::remove_file(&file).unwrap();
        }
    }
    let response = http
        .get(server.url(&format!("/v1/episodes/{id}/frames")))
        .bearer_auth(&server.tokens.reader)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 500);
    let header = response.headers()["x-request-id"].to_str().unwrap().to_owned();
    let body: serde_json::Value = response.json().await.unwrap();
    let error = body["error"].as_str().unwrap();
    assert_eq!(body["request_id"], header.as_str(), "{body}");
    assert!(error.contains(&header), "{error}");
    let root = dir.path().to_string_lossy().into_owned();
    assert!(
        !error.contains(&root) && !error.contains("frames") && !error.contains('/'),
        "{error}"
    );
    server.stop().await;
}
