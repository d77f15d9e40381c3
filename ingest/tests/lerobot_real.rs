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

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use touchline_ingest::{IngestConfig, MemorySink, NoProgress, lerobot};
use touchline_store::StreamName;
use touchline_store::arrow::array::{Array, AsArray};
use touchline_store::arrow::datatypes::{Float32Type, Int64Type};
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
            let p = arm.base_from_ee.unwrap().translation.vector;
            let expected = [0.3 + 0.05 * t, 0.1 + 0.01 * e as f64, 0.25];
            for i in 0..3 {
                assert!((p[i] - expected[i]).abs() < 1e-6, "episode {e} frame {k}: {p:?}");
            }
            let yaw = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2 * t);
            assert!(arm.base_from_ee.unwrap().rotation.angle_to(&yaw) < 1e-5);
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

/// `observation.state` rows of the fixture's data file as lerobot wrote them:
/// (episode_index, frame_index, 10 values).
fn recorded_states() -> Vec<(i64, i64, Vec<f64>)> {
    let file = std::fs::File::open(root().join("data/chunk-000/file-000.parquet")).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.unwrap();
        let episode = batch
            .column_by_name("episode_index")
            .unwrap()
            .as_primitive::<Int64Type>()
            .clone();
        let frame = batch
            .column_by_name("frame_index")
            .unwrap()
            .as_primitive::<Int64Type>()
            .clone();
        let column = batch.column_by_name("observation.state").unwrap();
        let state: Vec<Vec<f64>> = (0..column.len())
            .map(|r| {
                let row = match (column.as_fixed_size_list_opt(), column.as_list_opt::<i32>()) {
                    (Some(list), _) => list.value(r),
                    (None, Some(list)) => list.value(r),
                    (None, None) => column.as_list::<i64>().value(r),
                };
                row.as_primitive::<Float32Type>()
                    .values()
                    .iter()
                    .map(|v| f64::from(*v))
                    .collect()
            })
            .collect();
        for (r, values) in state.into_iter().enumerate() {
            rows.push((episode.value(r), frame.value(r), values));
        }
    }
    rows
}

#[test]
fn every_stored_pose_is_the_recorded_tcp_pose() {
    // The fork's tcp.* is base_from_ee already: stored exactly (rot6d columns re-orthonormalised,
    // float32 in the file), gripper.pos (normalised) times the Flare's full opening.
    let config = IngestConfig::default();
    let sink = read(&config);
    let recorded = recorded_states();
    assert_eq!(recorded.len(), sink.frames.len());
    for (e, episode) in sink.episodes.iter().enumerate() {
        let frames: Vec<_> = sink.frames.iter().filter(|f| f.episode == episode.id).collect();
        for (k, frame) in frames.iter().enumerate() {
            let (_, _, values) = recorded
                .iter()
                .find(|(re, rk, _)| *re == e as i64 && *rk == k as i64)
                .unwrap();
            let pose = frame.arms[0].base_from_ee.unwrap();
            let r = pose.rotation.to_rotation_matrix();
            let got = [
                pose.translation.x,
                pose.translation.y,
                pose.translation.z,
                r[(0, 0)],
                r[(1, 0)],
                r[(2, 0)],
                r[(0, 1)],
                r[(1, 1)],
                r[(2, 1)],
            ];
            for (i, (g, v)) in got.iter().zip(values).enumerate() {
                assert!(
                    (g - v).abs() < 1e-6,
                    "episode {e} frame {k} value {i}: stored {g}, recorded {v}"
                );
            }
            let width = f64::from(frame.arms[0].gripper_width);
            assert!((width - values[9] * config.tacumi.gripper_full_opening_m).abs() < 1e-6);
        }
    }
}
