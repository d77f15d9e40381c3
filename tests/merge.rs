//! `touchline merge` (docs/CURATION.md, "Merge"): another store's live episodes come in as one
//! commit with their rows as they were (a store of an earlier layout included), streams and
//! tasks renamed through the maps, tags carried; a merge twice adds nothing; maps that cannot
//! apply are refused by name and change nothing.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use support::{json_of, touchline};

use std::path::Path;

use touchline_store::{EditRequest, EpisodeEdit, EpisodeSelection, Store, Tag};

async fn edit(store: &Store, episodes: &[&str], edit: EpisodeEdit) {
    let request = EditRequest {
        selection: EpisodeSelection {
            episodes: episodes.iter().map(|e| (*e).to_owned()).collect(),
            ..EpisodeSelection::default()
        },
        edit,
        reason: Some("test".into()),
        author: Some("bo".into()),
        all: false,
        dry_run: false,
    };
    touchline_store::edit_episodes(store, &request).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[expect(
    clippy::too_many_lines,
    reason = "one merge, checked table by table, then merged again"
)]
async fn a_merge_brings_the_other_stores_live_episodes_in_once() {
    let dir = tempfile::tempdir().unwrap();
    let ours_dir = dir.path().join("ours");
    let ours = support::lerobot_store(&ours_dir).await;
    let before: Vec<_> = ours.snapshot(None).await.unwrap().episodes().await.unwrap();
    // The other store: a store of table layout 2 (bi_arx5 and a VR-teleop bag), curated.
    let other_dir = dir.path().join("other");
    support::copy_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_format_v2/store"),
        &other_dir,
    );
    let other = Store::builder(&other_dir).open().await.unwrap();
    let theirs = other.snapshot(None).await.unwrap().episodes().await.unwrap();
    let bag = theirs
        .iter()
        .find(|e| e.source_name.contains("gappy"))
        .unwrap()
        .id
        .to_string();
    let arms: Vec<_> = theirs.iter().filter(|e| !e.source_name.contains("gappy")).collect();
    assert_eq!(arms.len(), 2);
    let (kept, tagged) = (arms[0].clone(), arms[1].id.to_string());
    edit(&other, &[&bag], EpisodeEdit::Delete).await;
    edit(
        &other,
        &[&tagged],
        EpisodeEdit::Tag {
            add: vec![Tag::new("week-50").unwrap()],
            remove: vec![],
        },
    )
    .await;
    let stream = kept.media_streams[0].to_string();
    let task_map = dir.path().join("tasks.toml");
    std::fs::write(&task_map, format!("{:?} = \"folding\"\n", kept.task)).unwrap();
    let other_s = other_dir.to_str().unwrap();

    // Refused, naming what does not apply; nothing committed.
    let version = ours.latest_version().await.unwrap();
    for (args, says) in [
        (vec!["merge", other_s, "--map-stream", "nosuch=wrist"], "nosuch"),
        (vec!["merge", other_s, "--map-stream", "no-equals"], "OLD=NEW"),
        (
            vec![
                "merge",
                other_s,
                "--map-stream",
                &format!("{stream}={}", kept.media_streams[1]),
            ],
            "distinct stream names",
        ),
        (vec!["merge", ours_dir.to_str().unwrap()], "is this store"),
        (
            vec!["merge", other_s, "--episodes", "tacumi-ffffffffffff-000"],
            "tacumi-ffffffffffff-000",
        ),
    ] {
        let out = touchline(&ours_dir, &args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
    assert_eq!(ours.latest_version().await.unwrap(), version);

    let dry = json_of(&touchline(&ours_dir, &["--json", "merge", other_s, "--dry-run"]));
    assert_eq!(dry["episodes"].as_array().unwrap().len(), 2, "{dry}");
    assert!(dry["committed"].is_null());
    assert_eq!(ours.latest_version().await.unwrap(), version);

    let report = json_of(&touchline(
        &ours_dir,
        &[
            "--json",
            "merge",
            other_s,
            "--map-stream",
            &format!("{stream}=renamed_cam"),
            "--task-map",
            task_map.to_str().unwrap(),
        ],
    ));
    assert_eq!(report["committed"], version + 1, "{report}");
    assert_eq!(report["sources"], 1, "the deleted bag's source stays behind: {report}");
    let snapshot = ours.snapshot(None).await.unwrap();
    let now = snapshot.episodes().await.unwrap();
    assert_eq!(now.len(), before.len() + 2);
    assert!(!now.iter().any(|e| e.id.as_str() == bag));
    let merged = now.iter().find(|e| e.id == kept.id).unwrap();
    assert_eq!(merged.task, "folding");
    assert!(
        merged.media_streams.iter().any(|s| s.as_str() == "renamed_cam"),
        "{merged:?}"
    );
    assert!(!merged.media_streams.iter().any(|s| s.as_str() == stream));
    assert_eq!(
        (merged.frame_count, merged.system, &merged.source_sha256),
        (kept.frame_count, kept.system, &kept.source_sha256)
    );
    // Rows as they were: frames (the columns of later layouts null in both) and images.
    let theirs_now = other.snapshot(None).await.unwrap();
    assert_eq!(
        snapshot.frames(&kept.id).await.unwrap(),
        theirs_now.frames(&kept.id).await.unwrap()
    );
    let renamed = touchline_store::StreamName::new("renamed_cam").unwrap();
    let ours_media = snapshot.media(&renamed, &kept.id).await.unwrap();
    let their_media = theirs_now.media(&kept.media_streams[0], &kept.id).await.unwrap();
    assert_eq!(ours_media.len(), their_media.len());
    assert!(ours_media.iter().zip(&their_media).all(|(a, b)| a == b));
    let tags = snapshot
        .curation(&touchline_store::EpisodeId::new(tagged.as_str()).unwrap())
        .unwrap();
    assert!(tags.tags.iter().any(|t| t.as_str() == "week-50"), "{tags:?}");
    let verify = ours.verify(None).await.unwrap();
    assert!(verify.ok(), "{:?}", verify.problems);
    let source = snapshot.manifest().source(&kept.source_sha256).unwrap();
    assert_eq!(source.added_in, version + 1);

    // Twice adds nothing.
    let again = json_of(&touchline(&ours_dir, &["--json", "merge", other_s]));
    assert!(again["committed"].is_null(), "{again}");
    assert_eq!(again["already_present"].as_array().unwrap().len(), 2);
    assert_eq!(ours.latest_version().await.unwrap(), version + 1);
}
