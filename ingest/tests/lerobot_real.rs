//! A TacUMI dataset written by the real `lerobot` library (tests/fixtures/lerobot_real, made by
//! bench/lerobot_tacumi.py): three AV1 streams decoded in process, nested-list force fields,
//! poses as the fork records them.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::path::{Path, PathBuf};

use touchline_ingest::{IngestConfig, MemorySink, NoProgress, StateFrame, lerobot};
use touchline_store::StreamName;
use touchline_store::nalgebra::UnitQuaternion;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_real")
}

fn read(config: &IngestConfig) -> MemorySink {
    let source = lerobot::dataset_source(&root()).unwrap();
    let mut sink = MemorySink::default();
    lerobot::read_dataset(&root(), &source, config, &mut sink, &NoProgress).unwrap();
    sink
}

/// FFmpeg's rgb24 frames of one stream (video/tests/fixtures/ffmpeg), resized like ingest.
fn ffmpeg_training_copies(stream: &str, side: u32) -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../video/tests/fixtures/ffmpeg");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{stream}.json"))).unwrap()).unwrap();
    let (w, h) = (
        json["width"].as_u64().unwrap() as u32,
        json["height"].as_u64().unwrap() as u32,
    );
    let png = image::open(dir.join(format!("{stream}.rgb.png"))).unwrap().to_rgb8();
    let frame = (w * h * 3) as usize;
    png.as_raw()
        .chunks_exact(frame)
        .map(|rgb| touchline_video::resize_rgb(&mut touchline_video::Resizer::new(), w, h, rgb, side, side).unwrap())
        .collect()
}

fn mean_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from((i32::from(*x) - i32::from(*y)).abs()))
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn lerobot_written_tacumi_dataset_ingests_without_ffmpeg() {
    let mut config = IngestConfig::default();
    config.tacumi.ffmpeg = "/nonexistent/ffmpeg".into(); // AV1 needs none
    config.tacumi.state_frame = StateFrame::BaseFromEe; // the fork records base_from_ee
    let sink = read(&config);
    assert_eq!(sink.episodes.len(), 2);
    assert_eq!(
        sink.episodes
            .iter()
            .map(|e| (e.task.as_str(), e.frame_count))
            .collect::<Vec<_>>(),
        vec![("lock opening", 12), ("chip handover", 12)]
    );
    assert_eq!(sink.episodes[0].force_sensors, vec!["left", "right"]);

    for (e, episode) in sink.episodes.iter().enumerate() {
        let frames: Vec<_> = sink.frames.iter().filter(|f| f.episode == episode.id).collect();
        assert_eq!(frames.len(), 12);
        for (k, frame) in frames.iter().enumerate() {
            let t = k as f64 / 30.0;
            let arm = &frame.arms[0];
            let p = arm.base_from_ee.translation.vector;
            let expected = [0.3 + 0.05 * t, 0.1 + 0.01 * e as f64, 0.25];
            for i in 0..3 {
                assert!((p[i] - expected[i]).abs() < 1e-6, "episode {e} frame {k}: {p:?}");
            }
            let yaw = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2 * t);
            assert!(arm.base_from_ee.rotation.angle_to(&yaw) < 1e-5);
            // Nested-list (Array3D) force fields: left = grid + 0.01 k, right = its negative.
            let (left, right) = (frame.force_fields[0].values(), frame.force_fields[1].values());
            assert!((f64::from(left[7]) - (0.007 + 0.01 * k as f64)).abs() < 1e-6);
            assert!((f64::from(right[2099]) + (2.099 + 0.01 * k as f64)).abs() < 1e-5);
        }
    }

    let side = config.image_side;
    for (stream, size) in [
        ("wrist_cam", (64, 48)),
        ("left_tactile", (40, 70)),
        ("right_tactile", (40, 70)),
    ] {
        let rows = &sink.media[&StreamName::new(stream).unwrap()];
        assert_eq!(rows.len(), 24, "{stream}");
        let reference = ffmpeg_training_copies(stream, side);
        for (i, row) in rows.iter().enumerate() {
            assert_eq!((row.source_width, row.source_height), size);
            assert_eq!(row.index.0 as usize, i % 12);
            // Episode 1's frames are the file's frames 12..24 (from_timestamp 0.4 s).
            let own = mean_diff(row.image.pixels(), &reference[i]);
            assert!(own < 3.0, "{stream} row {i}: mean diff {own} from FFmpeg's frame");
            let neighbour = if i + 1 < reference.len() { i + 1 } else { i - 1 };
            let other = mean_diff(row.image.pixels(), &reference[neighbour]);
            assert!(
                other > own,
                "{stream} row {i}: closer to frame {neighbour} ({other}) than its own ({own})"
            );
        }
    }
}
