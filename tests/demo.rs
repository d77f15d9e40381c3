//! The simulator's recordings of all three systems ingest into one store, deterministically
//! and idempotently; wrong-system and broken sources change nothing.

#![allow(
    clippy::too_many_lines,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use touchline_ingest::{IngestConfig, IngestError, NoProgress, ingest_path};
use touchline_sim::{SimulateOptions, Task, simulate};
use touchline_store::{CollectionSystem, Store, TrackingState};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_recordings_of_every_system_ingest_and_converge() {
    let dir = tempfile::tempdir().unwrap();
    let options = SimulateOptions {
        demos_per_task: 1,
        tasks: vec![Task::VaseWiping],
        ..Default::default()
    };
    let written = simulate(&dir.path().join("rec"), &options).unwrap();
    // TacUMI dataset, raw SLAM demo, replay buffer, VR bag.
    assert_eq!(written.len(), 4);
    let store = Store::builder(dir.path().join("store"))
        .init_if_missing()
        .open()
        .await
        .unwrap();
    for w in &written {
        let report = ingest_path(&store, &w.path, Some(w.system), &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
        assert!(!report.already_present);
        assert!(
            report.frames() > 100,
            "{}: {} frames",
            w.path.display(),
            report.frames()
        );
    }
    let snapshot = store.snapshot(None).await.unwrap();
    let episodes = snapshot.episodes().await.unwrap();
    for system in [
        CollectionSystem::TacUmi,
        CollectionSystem::SlamUmi,
        CollectionSystem::VrTeleop,
    ] {
        assert!(episodes.iter().any(|e| e.system == system), "{system} missing");
    }
    assert!(episodes.iter().all(|e| e.task == "vase wiping"));
    let tacumi = episodes.iter().find(|e| e.system == CollectionSystem::TacUmi).unwrap();
    assert_eq!(tacumi.force_sensors.len(), 2);
    assert_eq!(tacumi.media_streams.len(), 3, "wrist camera and two tactile images");
    // The raw SLAM demo keeps its lost frames; TacUMI has none.
    let raw = episodes
        .iter()
        .find(|e| e.system == CollectionSystem::SlamUmi && e.source_name.starts_with("vase_wiping_"))
        .unwrap();
    let frames = snapshot.frames(&raw.id).await.unwrap();
    assert!(frames.iter().any(|f| f.arms[0].tracking != TrackingState::Ok));
    let frames = snapshot.frames(&tacumi.id).await.unwrap();
    assert!(frames.iter().all(|f| f.arms[0].tracking == TrackingState::Ok));
    // Tactile force responds to contact: zero before contact, pressing in the middle.
    let normal = |k: usize| {
        frames[k].force_fields[0]
            .values()
            .iter()
            .skip(2)
            .step_by(3)
            .copied()
            .fold(0.0f32, f32::max)
    };
    assert!(
        normal(2) < 1e-3 && normal(frames.len() / 2) > 0.5,
        "{} {}",
        normal(2),
        normal(frames.len() / 2)
    );
    assert!(store.verify(None).await.unwrap().ok());
    let version = store.latest_version().await.unwrap();

    // Same seed, same bytes: re-simulating and re-ingesting is a no-op.
    let again = simulate(&dir.path().join("rec2"), &options).unwrap();
    for w in again.iter().filter(|w| w.system != CollectionSystem::TacUmi) {
        let report = ingest_path(&store, &w.path, None, &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
        assert!(report.already_present, "{} was not recognised", w.path.display());
    }
    assert_eq!(store.latest_version().await.unwrap(), version);

    // A recording declared as the wrong system: one clear error, store unchanged.
    let bag = &written
        .iter()
        .find(|w| w.system == CollectionSystem::VrTeleop)
        .unwrap()
        .path;
    let err = ingest_path(
        &store,
        bag,
        Some(CollectionSystem::TacUmi),
        &IngestConfig::default(),
        &NoProgress,
    )
    .await
    .unwrap_err();
    assert!(
        matches!(&err, IngestError::WrongSystem { expected, .. } if expected == "tacumi"),
        "{err}"
    );
    assert!(
        err.to_string().contains("a bag recording (vr-teleop's format)")
            && err.to_string().contains("it records lerobot"),
        "{err}"
    );

    // A source that fails half-way (a truncated bag) commits nothing.
    let broken = dir.path().join("broken");
    std::fs::create_dir(&broken).unwrap();
    let mcap = std::fs::read_dir(bag).unwrap().next().unwrap().unwrap().path();
    let bytes = std::fs::read(&mcap).unwrap();
    std::fs::write(broken.join("cut.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    let err = ingest_path(&store, &broken, None, &IngestConfig::default(), &NoProgress)
        .await
        .unwrap_err();
    assert!(matches!(err, IngestError::Mcap { .. }), "{err}");
    assert_eq!(store.latest_version().await.unwrap(), version);
    assert!(store.verify(None).await.unwrap().ok());
}
