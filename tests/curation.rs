//! Curation as versioned data (docs/CURATION.md): edits of episodes are commits that rewrite
//! no data file, every reader honours them, earlier versions read as they were, and bad or
//! dangerous edits are refused without touching the store.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use support::{failure, json_of, touchline};

use std::path::Path;

use touchline_store::{
    CollectionSystem, EditRequest, EpisodeEdit, EpisodeId, EpisodeSelection, FrameIndex, Store, StoreError, Tag,
};
use touchline_transforms::{ChunkSpec, EpisodeFilter, NoiseSpec, PairSampler, PairSpec};

/// The TacUMI LeRobot fixture (two episodes) and the SLAM-UMI replay buffer.
fn store(dir: &Path) -> Store {
    let store = touchline_testkit::local_store(dir);
    touchline_testkit::runtime(2).block_on(async {
        store.init().await.unwrap();
        for source in ["lerobot/v30", "slam_umi/dataset.zarr.zip"] {
            support::ingest(
                &store,
                &Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("ingest/tests/fixtures")
                    .join(source),
            )
            .await;
        }
    });
    store
}

fn ids_of(listing: &serde_json::Value) -> Vec<String> {
    listing["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["episode_id"].as_str().unwrap().to_owned())
        .collect()
}

fn tacumi_spec(filter: EpisodeFilter) -> PairSpec {
    PairSpec {
        seed: 5,
        chunk: ChunkSpec {
            horizon: 4,
            n_obs_steps: 2,
            obs_stride: 2,
            ..ChunkSpec::default()
        },
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..filter
        },
        batch_size: 4,
        group_size: 2,
        min_dt: 2,
        max_dt: 4,
        noise: NoiseSpec {
            max_fraction: 0.6,
            epochs: 0,
            ..NoiseSpec::default()
        },
        ..PairSpec::default()
    }
}

/// The episode ids a sampler resolved its filter to, as the batches' metadata records them.
async fn sampled(store: &Store, filter: EpisodeFilter) -> Vec<String> {
    let sampler = PairSampler::new(store.snapshot(None).await.unwrap(), tacumi_spec(filter))
        .await
        .unwrap();
    let schema = sampler.schema();
    let description: serde_json::Value = serde_json::from_str(&schema.metadata()["touchline.pairs"]).unwrap();
    description["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap().to_owned())
        .collect()
}

#[test]
#[expect(
    clippy::too_many_lines,
    reason = "one delete followed through every reader, then restored"
)]
fn a_deleted_episode_is_left_out_by_every_reader_and_a_restore_brings_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let store = store(&root);
    let rt = touchline_testkit::runtime(2);
    let all = json_of(&touchline(&root, &["--json", "episodes"]));
    let tacumi: Vec<String> = ids_of(&json_of(&touchline(
        &root,
        &["--json", "episodes", "--system", "tacumi"],
    )));
    assert_eq!(tacumi.len(), 2, "{all}");
    let victim = tacumi[0].clone();
    let before = rt.block_on(store.latest_version()).unwrap();

    // A dry run says what would change and commits nothing.
    let dry = json_of(&touchline(
        &root,
        &[
            "--json",
            "episodes",
            "delete",
            "--episodes",
            &victim,
            "--reason",
            "tracker flew away",
            "--dry-run",
        ],
    ));
    assert_eq!(dry["changed"][0]["episode"], victim.as_str());
    assert_eq!(dry["changed"][0]["changes"][0], "deleted");
    assert!(dry["committed"].is_null());
    assert_eq!(rt.block_on(store.latest_version()).unwrap(), before);

    let files_before: Vec<String> = rt
        .block_on(store.manifest(before))
        .unwrap()
        .all_files()
        .map(|(_, f)| f.path.clone())
        .collect();
    let deleted = json_of(&touchline(
        &root,
        &[
            "--json",
            "episodes",
            "delete",
            "--episodes",
            &victim,
            "--reason",
            "tracker flew away",
        ],
    ));
    let version = deleted["committed"].as_u64().unwrap();
    assert_eq!(version, before + 1);
    // No data file rewritten: the version's files are the previous version's.
    let manifest = rt.block_on(store.manifest(version)).unwrap();
    assert_eq!(
        manifest.all_files().map(|(_, f)| f.path.clone()).collect::<Vec<_>>(),
        files_before
    );
    assert_eq!(manifest.operation.kind, touchline_store::OperationKind::Edit);

    // The listing, the snapshot's reads, the service-facing errors.
    let listed = ids_of(&json_of(&touchline(&root, &["--json", "episodes"])));
    assert!(
        !listed.contains(&victim) && listed.len() + 1 == ids_of(&all).len(),
        "{listed:?}"
    );
    let tombstones = ids_of(&json_of(&touchline(
        &root,
        &["--json", "episodes", "list", "--deleted"],
    )));
    assert_eq!(tombstones, vec![victim.clone()]);
    let id = EpisodeId::new(victim.as_str()).unwrap();
    rt.block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        for err in [
            snapshot.frames(&id).await.map(|_| ()).unwrap_err(),
            snapshot.episode(&id).await.map(|_| ()).unwrap_err(),
            snapshot
                .take(&[(id.clone(), FrameIndex(0))], &[])
                .await
                .map(|_| ())
                .unwrap_err(),
        ] {
            match &err {
                StoreError::EpisodeDeleted { deleted_in, reason, .. } => {
                    assert_eq!(*deleted_in, version);
                    assert_eq!(reason.as_deref(), Some("tracker flew away"));
                }
                other => panic!("expected EpisodeDeleted, got {other:?}"),
            }
        }
        // A whole-table scan leaves its rows out too.
        let frames: usize = snapshot
            .scan_table(&touchline_store::TableName::Frames)
            .await
            .unwrap()
            .iter()
            .map(|b| b.num_rows())
            .sum();
        let recorded: usize = snapshot
            .as_recorded()
            .scan_table(&touchline_store::TableName::Frames)
            .await
            .unwrap()
            .iter()
            .map(|b| b.num_rows())
            .sum();
        let victim_frames = snapshot.as_recorded().frames(&id).await.unwrap().len();
        assert_eq!(frames + victim_frames, recorded);
        // The version before reads as it was.
        assert_eq!(
            store
                .snapshot(Some(before))
                .await
                .unwrap()
                .frames(&id)
                .await
                .unwrap()
                .len(),
            victim_frames
        );
    });
    let earlier = ids_of(&json_of(&touchline(
        &root,
        &["--json", "episodes", "--version", &before.to_string()],
    )));
    assert!(earlier.contains(&victim));

    // The pair sampler, the quality table, the export, the dashboard, SQL views.
    let survivors: Vec<String> = tacumi.iter().filter(|e| **e != victim).cloned().collect();
    assert_eq!(rt.block_on(sampled(&store, EpisodeFilter::default())), survivors);
    let quality = json_of(&touchline(&root, &["--json", "quality", "--by", "system"]));
    let tacumi_row = quality["groups"]
        .as_array()
        .or_else(|| quality.as_array())
        .unwrap()
        .iter()
        .find(|g| g["system"] == "tacumi")
        .unwrap()
        .clone();
    assert_eq!(tacumi_row["attempts"], 1, "{tacumi_row}");
    let out = dir.path().join("export");
    let exported = json_of(&touchline(
        &root,
        &[
            "--json",
            "export",
            "lerobot",
            "--out",
            out.to_str().unwrap(),
            "--system",
            "tacumi",
        ],
    ));
    assert_eq!(exported["episodes"], 1, "{exported}");
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 1);
    let page = dir.path().join("dashboard.html");
    let drawn = touchline(&root, &["dashboard", "--out", page.to_str().unwrap()]);
    assert!(drawn.status.success(), "{}", String::from_utf8_lossy(&drawn.stderr));
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.contains(&survivors[0]) && !html.contains(&victim));
    let sql = String::from_utf8(touchline(&root, &["store", "files", "--sql", "duckdb"]).stdout).unwrap();
    assert!(sql.contains(&format!("NOT IN ('{victim}')")), "{sql}");

    // The log names the edit; verify passes; the metrics' rewrite of the episodes table
    // keeps the tombstoned row (a restore finds it).
    let log = String::from_utf8(touchline(&root, &["store", "log"]).stdout).unwrap();
    assert!(
        log.contains("episodes delete: 1 episode")
            && log.contains("tracker flew away")
            && log.contains("1 episodes edited"),
        "{log}"
    );
    let quality_rewrite = touchline(&root, &["quality"]);
    assert!(quality_rewrite.status.success());
    let verify = json_of(&touchline(&root, &["--json", "store", "verify"]));
    assert_eq!(verify["problems"].as_array().unwrap().len(), 0, "{verify}");
    let restored = json_of(&touchline(
        &root,
        &["--json", "episodes", "restore", "--episodes", &victim],
    ));
    assert_eq!(restored["changed"][0]["changes"][0], "restored");
    let listed = ids_of(&json_of(&touchline(&root, &["--json", "episodes"])));
    assert_eq!(listed.len(), ids_of(&all).len());
    let shown = json_of(&touchline(&root, &["--json", "episodes", "show", &victim]));
    assert!(
        shown["quality"].is_object(),
        "the metrics run covered the deleted episode too: {shown}"
    );
    let history: Vec<&str> = shown["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["edit"]["op"].as_str().unwrap())
        .collect();
    assert_eq!(history, vec!["delete", "restore"]);
    assert_eq!(shown["history"][0]["author"], "ana");
    assert_eq!(rt.block_on(sampled(&store, EpisodeFilter::default())), tacumi);
}

#[test]
#[expect(
    clippy::too_many_lines,
    reason = "each edit, its reads, then each refusal against one store"
)]
fn edits_relabel_and_tag_episodes_and_selections_see_them() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let store = store(&root);
    let rt = touchline_testkit::runtime(2);
    let tacumi: Vec<String> = ids_of(&json_of(&touchline(
        &root,
        &["--json", "episodes", "--system", "tacumi"],
    )));
    let (first, second) = (&tacumi[0], &tacumi[1]);
    let ingested = rt.block_on(store.latest_version()).unwrap();

    let tagged = json_of(&touchline(
        &root,
        &[
            "--json",
            "episodes",
            "tag",
            "--episodes",
            first,
            "--add",
            "week-50,keep",
        ],
    ));
    assert_eq!(tagged["changed"].as_array().unwrap().len(), 1);
    let set = json_of(&touchline(
        &root,
        &[
            "--json",
            "episodes",
            "set",
            "valid",
            "false",
            "--episodes",
            second,
            "--reason",
            "gripper slipped",
        ],
    ));
    assert!(set["message"].as_str().unwrap().contains("gripper slipped"), "{set}");
    json_of(&touchline(
        &root,
        &["--json", "episodes", "set", "task", "relabelled", "--episodes", first],
    ));
    json_of(&touchline(
        &root,
        &["--json", "episodes", "set", "operator", "ben", "--episodes", first],
    ));

    // The `where` language sees tags and the edited fields.
    let picked = ids_of(&json_of(&touchline(
        &root,
        &["--json", "episodes", "--where", "tags contains 'week-50'"],
    )));
    assert_eq!(picked, vec![first.clone()]);
    let invalid = json_of(&touchline(&root, &["--json", "episodes", "--where", "not valid"]));
    assert_eq!(ids_of(&invalid), vec![second.clone()]);
    assert_eq!(invalid["episodes"][0]["invalid_reason"], "gripper slipped");
    let relabelled = json_of(&touchline(&root, &["--json", "episodes", "--task", "relabelled"]));
    assert_eq!(relabelled["episodes"][0]["operator"], "ben");
    // Operator grouping counts the edited operator.
    let by_operator = json_of(&touchline(&root, &["--json", "quality", "--by", "operator"]));
    assert!(by_operator.to_string().contains("\"ben\""), "{by_operator}");

    // The pair spec takes the same selection and tags; invalid episodes stay out by default.
    let by_tag = EpisodeFilter {
        tags: vec!["keep".into()],
        include_invalid: true,
        ..EpisodeFilter::default()
    };
    assert_eq!(rt.block_on(sampled(&store, by_tag)), vec![first.clone()]);
    let by_where = EpisodeFilter {
        selection: Some("task = 'relabelled' or not valid".into()),
        include_invalid: true,
        ..EpisodeFilter::default()
    };
    assert_eq!(rt.block_on(sampled(&store, by_where)), tacumi);
    assert_eq!(
        rt.block_on(sampled(&store, EpisodeFilter::default())),
        vec![first.clone()]
    );

    // The state before the edits reads as ingested.
    let latest = rt.block_on(store.latest_version()).unwrap();
    let before = json_of(&touchline(
        &root,
        &["--json", "episodes", "show", first, "--version", &ingested.to_string()],
    ));
    assert_eq!(before["tags"].as_array().unwrap().len(), 0);
    assert_ne!(before["task"], "relabelled");
    let now = json_of(&touchline(&root, &["--json", "episodes", "show", first]));
    assert_eq!(now["task"], "relabelled");
    assert_eq!(now["tags"], serde_json::json!(["keep", "week-50"]));
    assert_eq!(now["history"].as_array().unwrap().len(), 3);

    // Refusals: each names what is wrong, none commits.
    for (args, says) in [
        (vec!["episodes", "set", "valid", "false", "--episodes", first], "reason"),
        (vec!["episodes", "delete", "--episodes", first], "--reason"),
        (
            vec!["episodes", "delete", "--system", "tacumi,slam-umi", "--reason", "x"],
            "--all",
        ),
        (vec!["episodes", "tag", "--add", "x"], "no filter"),
        (vec!["episodes", "tag", "--episodes", "nope-1", "--add", "x"], "nope-1"),
        (
            vec!["episodes", "tag", "--where", "tag contains 'x'", "--add", "x"],
            "tag",
        ),
        (
            vec!["episodes", "tag", "--episodes", first, "--add", "not a tag"],
            "tag",
        ),
        (vec!["episodes", "restore", "--episodes", first], "deleted"),
    ] {
        let err = failure(&touchline(&root, &args));
        assert!(err.contains(says), "{args:?}: {err}");
    }
    assert_eq!(rt.block_on(store.latest_version()).unwrap(), latest);
    // The same edit again changes nothing and commits nothing.
    let again = json_of(&touchline(
        &root,
        &["--json", "episodes", "tag", "--episodes", first, "--add", "keep"],
    ));
    assert!(again["committed"].is_null() && again["changed"].as_array().unwrap().is_empty());
    assert_eq!(rt.block_on(store.latest_version()).unwrap(), latest);
}

#[test]
fn two_editors_at_once_never_lose_an_edit() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    let rt = touchline_testkit::runtime(4);
    let (base, target) = rt.block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        (snapshot.version(), snapshot.episodes().await.unwrap()[0].id.clone())
    });
    // Eight editors, each its own store handle, all starting from the same version.
    let editors = 8;
    let handles: Vec<Store> = (0..editors)
        .map(|_| touchline_testkit::local_store(dir.path()))
        .collect();
    rt.block_on(async {
        let mut tasks = Vec::new();
        for (k, handle) in handles.into_iter().enumerate() {
            let target = target.to_string();
            tasks.push(tokio::spawn(async move {
                let request = EditRequest {
                    selection: EpisodeSelection {
                        episodes: vec![target],
                        ..EpisodeSelection::default()
                    },
                    edit: EpisodeEdit::Tag {
                        add: vec![Tag::new(&format!("editor-{k}")).unwrap()],
                        remove: vec![],
                    },
                    reason: None,
                    author: Some(format!("editor {k}")),
                    all: false,
                    dry_run: false,
                };
                touchline_store::edit_episodes(&handle, &request).await.unwrap()
            }));
        }
        let mut committed = Vec::new();
        for task in tasks {
            committed.push(task.await.unwrap().committed.unwrap());
        }
        committed.sort_unstable();
        assert_eq!(committed, (base + 1..=base + editors).collect::<Vec<_>>());
    });
    let snapshot = rt.block_on(store.snapshot(None)).unwrap();
    let curation = snapshot.curation(&target).unwrap();
    assert_eq!(curation.tags.len() as u64, editors, "{curation:?}");
    assert_eq!(curation.history.len() as u64, editors);
    let record = rt.block_on(snapshot.episode(&target)).unwrap();
    assert_eq!(record.tags.len() as u64, editors);
}

/// The service's edit routes: an uploader edits the episodes of their own uploads and no
/// other, an admin any; reads of the new version show the edit; each edit is audited.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_service_edits_for_admins_and_for_the_uploader_of_the_episode() {
    for kind in support::database_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let store = support::new_store(&dir.path().join("store")).await;
        support::ingest(&store, &support::fixtures().join("slam_umi/dataset.zarr.zip")).await;
        let (_, server) = support::serve_fresh(&store, dir.path(), kind, touchline_api::ServiceConfig::default()).await;
        let zip = dir.path().join("pick_and_place.zip");
        support::zip_folder(&support::fixtures().join("lerobot/v30"), "pick_and_place", &zip);
        let uploader = server.client(&server.tokens.uploader);
        let accepted = uploader.upload(&zip, None).await.unwrap();
        uploader
            .wait_job(&accepted.job.id, std::time::Duration::from_secs(120))
            .await
            .unwrap();
        let episodes = store.snapshot(None).await.unwrap().episodes().await.unwrap();
        let own = episodes
            .iter()
            .find(|e| e.system == CollectionSystem::TacUmi)
            .unwrap()
            .id
            .to_string();
        let foreign = episodes
            .iter()
            .find(|e| e.system == CollectionSystem::SlamUmi)
            .unwrap()
            .id
            .to_string();
        let http = reqwest::Client::new();
        let send = |method: reqwest::Method, path: String, token: String, body: serde_json::Value| {
            let request = http.request(method, server.url(&path)).bearer_auth(token).json(&body);
            async move {
                let response = request.send().await.unwrap();
                let status = response.status().as_u16();
                (status, response.json::<serde_json::Value>().await.unwrap())
            }
        };
        let invalid = serde_json::json!({"edit": {"op": "set_valid", "valid": false, "reason": "gripper slipped"}});
        let (status, report) = send(
            reqwest::Method::PATCH,
            format!("/v1/episodes/{own}"),
            server.tokens.uploader.clone(),
            invalid.clone(),
        )
        .await;
        assert_eq!(status, 200, "{kind}: {report}");
        assert!(report["committed"].is_u64(), "{report}");
        let (status, body) = send(
            reqwest::Method::PATCH,
            format!("/v1/episodes/{foreign}"),
            server.tokens.uploader.clone(),
            invalid.clone(),
        )
        .await;
        assert_eq!(status, 403, "{kind}: {body}");
        assert!(body["error"].as_str().unwrap().contains(&foreign), "{body}");
        let (status, _) = send(
            reqwest::Method::PATCH,
            format!("/v1/episodes/{own}"),
            server.tokens.reader.clone(),
            invalid.clone(),
        )
        .await;
        assert_eq!(status, 403, "{kind}: a reader may not edit");
        let (status, report) = send(
            reqwest::Method::POST,
            "/v1/episodes/edit".into(),
            server.tokens.admin.clone(),
            serde_json::json!({"systems": ["slam-umi"], "edit": {"op": "delete"}, "reason": "drift"}),
        )
        .await;
        assert_eq!(status, 200, "{kind}: {report}");
        assert_eq!(report["changed"][0]["episode"], foreign.as_str());
        let (status, body) = send(
            reqwest::Method::POST,
            "/v1/episodes/edit".into(),
            server.tokens.admin.clone(),
            serde_json::json!({"edit": {"op": "tag", "add": ["x"]}}),
        )
        .await;
        assert_eq!(status, 422, "{kind}: an edit without a filter needs all: {body}");

        // Reads of the latest version show both edits.
        let gone = http
            .get(server.url(&format!("/v1/episodes/{foreign}")))
            .bearer_auth(&server.tokens.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(gone.status().as_u16(), 404);
        let detail = server
            .get_json(&format!("/v1/episodes/{own}"), &server.tokens.reader)
            .await;
        assert_eq!(detail["valid"], false, "{detail}");
        let audit = server.get_json("/v1/audit", &server.tokens.admin).await.to_string();
        for action in ["episodes.set_valid", "episodes.delete", "episodes.tag"] {
            assert!(audit.contains(action), "{kind}: {action} not audited: {audit}");
        }
        assert_operator_precedence(&store, &server, dir.path(), &own, kind).await;
        server.stop().await;
    }
}

/// Who collected an upload's episodes: the recording's own operator field, else the one the
/// upload named, else the uploading token's name (docs/CURATION.md).
async fn assert_operator_precedence(store: &Store, server: &support::Server, dir: &Path, by_token: &str, kind: &str) {
    let operators = || async {
        let episodes = store.snapshot(None).await.unwrap().episodes().await.unwrap();
        episodes
            .into_iter()
            .map(|e| (e.id.to_string(), e.operator))
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let before = operators().await;
    assert_eq!(
        before[by_token].as_deref(),
        Some("uploader"),
        "{kind}: the token's name"
    );
    // The episode's lineage names its upload and uploader; the upload is the service's own.
    let lineage = server
        .get_json(&format!("/v1/episodes/{by_token}/lineage"), &server.tokens.reader)
        .await;
    assert_eq!(lineage["source"]["upload"]["uploader"], "uploader", "{kind}: {lineage}");
    assert_eq!(lineage["history"][0]["edit"]["op"], "set_valid", "{kind}: {lineage}");
    let upload_id = lineage["source"]["upload"]["id"].as_str().unwrap();
    let upload = server
        .get_json(&format!("/v1/uploads/{upload_id}"), &server.tokens.admin)
        .await;
    assert_eq!(upload["created_by"], "uploader", "{upload}");
    assert!(lineage["used_by"].as_array().unwrap().is_empty());
    let uploader = server.client(&server.tokens.uploader);
    let bi_arx5 = dir.join("bi_arx5.zip");
    support::zip_folder(&support::fixtures().join("lerobot_bi_arx5"), "bi_arx5", &bi_arx5);
    let named = touchline_client::UploadOptions {
        system: None,
        operator: Some(" Ada L. ".into()),
    };
    // The LeRobot dataset names no operator; the bag's `touchline` metadata names its own.
    for (path, expected) in [
        (bi_arx5, "Ada L."),
        (support::fixtures().join("vr_teleop/clean/vr_demo_0.mcap"), "fixture"),
    ] {
        let before = operators().await;
        let accepted = uploader.upload_with(&path, &named).await.unwrap();
        let job = uploader
            .wait_job(&accepted.job.id, std::time::Duration::from_secs(120))
            .await
            .unwrap();
        assert_eq!(job.state, touchline_client::JobState::Succeeded, "{kind}: {job:?}");
        let after = operators().await;
        let new: Vec<_> = after.iter().filter(|(id, _)| !before.contains_key(*id)).collect();
        assert!(!new.is_empty(), "{kind}: {path:?} added no episode");
        for (id, operator) in new {
            assert_eq!(operator.as_deref(), Some(expected), "{kind}: {path:?}: episode {id}");
        }
    }
    let bad = reqwest::Client::new()
        .post(server.url("/v1/uploads?filename=x.mcap&operator=%0Aline"))
        .bearer_auth(&server.tokens.uploader)
        .header("content-type", "application/octet-stream")
        .body("x")
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status().as_u16(), 422, "{kind}: an operator with a line break");
    assert!(bad.text().await.unwrap().contains("operator="));
}

/// The user study's satisfaction: recorded per operator per system as commits that never
/// lose each other's rating, and shown beside the operator's attempts and valid rate.
#[test]
fn operators_rate_the_systems_and_quality_shows_it_beside_their_attempts() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    let root = dir.path();
    let rt = touchline_testkit::runtime(4);
    let first = rt
        .block_on(async { store.snapshot(None).await.unwrap().episodes().await.unwrap() })
        .into_iter()
        .find(|e| e.system == CollectionSystem::TacUmi)
        .unwrap()
        .id
        .to_string();
    json_of(&touchline(
        root,
        &["--json", "episodes", "set", "operator", "Ada", "--episodes", &first],
    ));
    // Two raters at once, each from the same version: both ratings stay.
    let (a, b) = (
        touchline_testkit::local_store(root),
        touchline_testkit::local_store(root),
    );
    rt.block_on(async {
        let (ra, rb) = tokio::join!(
            touchline_store::rate_operator(&a, "Ada", CollectionSystem::TacUmi, 9.6, Some("ana".into()), None),
            touchline_store::rate_operator(&b, "Bo", CollectionSystem::SlamUmi, 7.0, Some("ana".into()), None),
        );
        assert_ne!(ra.unwrap(), rb.unwrap());
    });
    let latest = rt.block_on(store.latest_version()).unwrap();
    for (args, says) in [
        (
            vec!["operators", "rate", "Ada", "--system", "tacumi", "--satisfaction", "11"],
            "satisfaction",
        ),
        (
            vec!["operators", "rate", " ", "--system", "tacumi", "--satisfaction", "5"],
            "operator",
        ),
    ] {
        let err = failure(&touchline(root, &args));
        assert!(err.contains(says), "{args:?}: {err}");
    }
    assert_eq!(rt.block_on(store.latest_version()).unwrap(), latest);
    let listed = json_of(&touchline(root, &["--json", "operators", "list"]));
    assert_eq!(listed["Ada"]["tacumi"]["satisfaction"], 9.6, "{listed}");
    assert_eq!(listed["Bo"]["slam-umi"]["satisfaction"], 7.0, "{listed}");
    let quality = json_of(&touchline(
        root,
        &[
            "--json",
            "quality",
            "--by",
            "system-and-operator",
            "--version",
            &latest.to_string(),
        ],
    ));
    let groups = quality["groups"].as_array().unwrap();
    let ada = groups.iter().find(|g| g["operator"] == "Ada").unwrap();
    assert_eq!(
        (ada["system"].as_str(), ada["satisfaction"].as_f64()),
        (Some("tacumi"), Some(9.6))
    );
    assert_eq!(ada["attempts"], 1, "{ada}");
    let unrated = groups.iter().find(|g| g["operator"].is_null()).unwrap();
    assert!(unrated["satisfaction"].is_null(), "{unrated}");
}
