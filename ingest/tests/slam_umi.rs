//! SLAM-UMI: replay buffers written by zarr + numcodecs + imagecodecs and raw ORB-SLAM3
//! trajectories (fixtures/slam_umi/generate.py).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::path::{Path, PathBuf};

use touchline_ingest::{IngestConfig, IngestError, MemorySink, NoProgress, blosc, slam_umi, zarr};
use touchline_store::{StreamName, TrackingState};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/slam_umi")
        .join(name)
}

fn read_buffer(path: &Path) -> Result<MemorySink, IngestError> {
    let source = slam_umi::replay_buffer_source(path)?;
    let mut sink = MemorySink::default();
    slam_umi::read_replay_buffer(path, &source, &IngestConfig::default(), &mut sink, &NoProgress)?;
    Ok(sink)
}

fn check_buffer(sink: &MemorySink) {
    assert_eq!(
        sink.episodes.iter().map(|e| e.frame_count).collect::<Vec<_>>(),
        vec![12, 9]
    );
    assert!(
        sink.episodes.iter().all(|e| e.arms == 2),
        "robot0 and robot1 make a dual-arm episode"
    );
    let mut at = 0;
    for (e, episode) in sink.episodes.iter().enumerate() {
        for k in 0..episode.frame_count as usize {
            let frame = &sink.frames[at + k];
            assert_eq!(frame.episode, episode.id);
            for (r, arm) in frame.arms.iter().enumerate() {
                let [x, y, z] = arm.position().unwrap();
                assert!(
                    (x - (0.1 * k as f64 + r as f64)).abs() < 1e-6,
                    "robot {r} episode {e} frame {k}"
                );
                assert!((y - 0.01 * e as f64).abs() < 1e-6);
                assert!((z - 0.2).abs() < 1e-6);
                assert!((arm.base_from_ee.unwrap().rotation.angle() - 0.05 * k as f64).abs() < 1e-6);
                assert!((f64::from(arm.gripper_width) - (0.05 + 0.001 * k as f64)).abs() < 1e-6);
                assert_eq!(arm.tracking, TrackingState::Ok);
            }
            let image = &sink.media[&StreamName::new("camera0").unwrap()][at + k];
            assert_eq!(
                image.image.pixels()[0],
                ((10 * k + 50 * e) % 256) as u8,
                "lossless JPEG XL"
            );
            assert_eq!(image.encoding.as_deref(), Some("jxl"));
            assert_eq!((image.source_width, image.source_height), (32, 32));
        }
        at += episode.frame_count as usize;
    }
}

#[test]
fn replay_buffer_zip_and_directory_read_the_same() {
    let zip = read_buffer(&fixture("dataset.zarr.zip")).unwrap();
    check_buffer(&zip);
    let dir = read_buffer(&fixture("dataset.zarr")).unwrap();
    check_buffer(&dir);
    assert_eq!(
        zip.frames.iter().map(|f| f.arms.clone()).collect::<Vec<_>>(),
        dir.frames.iter().map(|f| f.arms.clone()).collect::<Vec<_>>()
    );
}

#[test]
fn blosc_lz4_and_zstd_shuffle_chunks_match_numcodecs() {
    // robot0 arrays are Blosc(lz4, NOSHUFFLE), robot1 Blosc(zstd, SHUFFLE): decode raw chunks.
    for name in ["robot0_eef_pos", "robot1_eef_pos"] {
        let raw = std::fs::read(fixture("dataset.zarr/data").join(name).join("0.0")).unwrap();
        let decoded = blosc::decompress(&raw).unwrap();
        assert_eq!(decoded.len(), 8 * 3 * 4);
        let x1 = f32::from_le_bytes(decoded[12..16].try_into().unwrap());
        let offset = if name.starts_with("robot1") { 1.0 } else { 0.0 };
        assert!((x1 - (0.1 + offset)).abs() < 1e-6, "{name}: {x1}");
    }
}

#[test]
fn zips_that_escape_the_archive_are_refused() {
    let err = zarr::ZarrStore::open(&fixture("evil.zarr.zip"), &touchline_ingest::Limits::default()).unwrap_err();
    assert!(
        matches!(&err, IngestError::UnsafeArchivePath { entry, .. } if entry.contains("..") || entry.starts_with('/')),
        "{err}"
    );
    let err = read_buffer(&fixture("evil.zarr.zip")).unwrap_err();
    assert!(
        touchline_store::error_line(&err).contains("escapes the archive"),
        "{err}"
    );
}

#[test]
fn raw_trajectory_keeps_lost_frames_as_lost_or_interpolated() {
    let (dir, source) = slam_umi::trajectory_source(&fixture("demo_lost")).unwrap();
    let mut sink = MemorySink::default();
    let config = IngestConfig::default().with_max_gap(0.2);
    let report = slam_umi::read_trajectory(&dir, &source, &config, &mut sink).unwrap();
    assert!(
        report.notes.iter().any(|n| n.contains("30 of 121 SLAM frames lost")),
        "{:?}",
        report.notes
    );
    assert_eq!(sink.episodes.len(), 1);
    let episode = &sink.episodes[0];
    assert_eq!(episode.frame_count, 61, "2 s at 30 Hz");
    assert!(!episode.valid, "a 0.5 s tracking loss exceeds the 0.2 s limit");
    let lost: Vec<u32> = sink
        .frames
        .iter()
        .filter(|f| f.arms[0].tracking == TrackingState::Lost)
        .map(|f| f.index.0)
        .collect();
    assert_eq!(lost, (20..35).collect::<Vec<_>>());
    // Frames around the gap are measured; lost frames carry the interpolated pose, not zeros.
    for f in &sink.frames {
        let t = f.timestamp_s;
        assert!(
            (f.arms[0].position().unwrap()[0] - (0.5 + 0.1 * t)).abs() < 1e-6,
            "frame {}",
            f.index
        );
        assert!((f64::from(f.arms[0].gripper_width) - (0.08 - 0.01 * t)).abs() < 1e-5);
    }

    // A looser limit: the same frames are interpolated and the episode is valid.
    let mut sink = MemorySink::default();
    slam_umi::read_trajectory(&dir, &source, &IngestConfig::default().with_max_gap(1.0), &mut sink).unwrap();
    assert!(sink.episodes[0].valid);
    // Frame 20 lies within half a frame period of the last measured sample: Ok, not interpolated.
    assert_eq!(
        sink.frames
            .iter()
            .filter(|f| f.arms[0].tracking == TrackingState::Interpolated)
            .count(),
        14
    );
}

#[test]
fn bad_trajectories_name_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let csv = "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n\
               0,0.0,OK,false,true,0,0,0,0,0,0,1\n\
               1,0.1,OK,false,false,0,0,0,0,0,0,1.5\n";
    std::fs::write(dir.path().join("camera_trajectory.csv"), csv).unwrap();
    let (d, source) = slam_umi::trajectory_source(dir.path()).unwrap();
    let err = slam_umi::read_trajectory(&d, &source, &IngestConfig::default(), &mut MemorySink::default()).unwrap_err();
    let err = touchline_store::error_line(&err);
    assert!(
        err.contains("camera_trajectory.csv") && err.contains("line 3 q_x..q_w") && err.contains("norm 1.5"),
        "{err}"
    );

    let csv = "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n\
               0,0.2,OK,false,true,0,0,0,0,0,0,1\n\
               1,0.1,OK,false,false,0,0,0,0,0,0,1\n";
    std::fs::write(dir.path().join("camera_trajectory.csv"), csv).unwrap();
    let (d, source) = slam_umi::trajectory_source(dir.path()).unwrap();
    let err = slam_umi::read_trajectory(&d, &source, &IngestConfig::default(), &mut MemorySink::default()).unwrap_err();
    let err = touchline_store::error_line(&err);
    assert!(err.contains("timestamps must increase"), "{err}");

    let csv =
        "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n0,0.0,OK,false,true,NaN,0,0,0,0,0,1\n";
    std::fs::write(dir.path().join("camera_trajectory.csv"), csv).unwrap();
    let (d, source) = slam_umi::trajectory_source(dir.path()).unwrap();
    let err = slam_umi::read_trajectory(&d, &source, &IngestConfig::default(), &mut MemorySink::default()).unwrap_err();
    let err = touchline_store::error_line(&err);
    assert!(err.contains("line 2 x,y,z") && err.contains("finite"), "{err}");

    let csv = "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n";
    std::fs::write(dir.path().join("camera_trajectory.csv"), csv).unwrap();
    let (d, source) = slam_umi::trajectory_source(dir.path()).unwrap();
    let err = slam_umi::read_trajectory(&d, &source, &IngestConfig::default(), &mut MemorySink::default()).unwrap_err();
    assert!(matches!(err, IngestError::EmptyEpisode { .. }), "{err}");
}
