//! A dual-arm dataset in joint space only, written by the real `lerobot` library as the
//! TouchGuide fork's `bi_arx5` robot records it (tests/fixtures/lerobot_bi_arx5, made by
//! bench/lerobot_bi_arx5.py): joints and grippers are stored, no pose is invented.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use std::path::{Path, PathBuf};

use touchline_ingest::{IngestConfig, MemorySink, NoProgress, lerobot};
use touchline_store::{CollectionSystem, StreamName};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_bi_arx5")
}

/// The generator's analytic state: 6 joints and a gripper per arm.
fn expected(e: usize, k: usize) -> (Vec<f64>, [f64; 2]) {
    let t = k as f64 / 30.0;
    let mut joints = Vec::new();
    let mut grippers = [0.0; 2];
    for (a, gripper) in grippers.iter_mut().enumerate() {
        for j in 1..=6 {
            let j = j as f64;
            joints.push(0.1 * j + 0.05 * a as f64 + 0.2 * (t + 0.3 * j).sin() + 0.01 * e as f64);
        }
        *gripper = 0.02 + 0.01 * a as f64 + 0.005 * (2.0 * t).sin();
    }
    (joints, grippers)
}

#[test]
fn a_bi_arx5_dataset_ingests_in_joint_space_without_poses() {
    let source = lerobot::dataset_source(&root()).unwrap();
    let mut sink = MemorySink::default();
    let report = lerobot::read_dataset(&root(), &source, &IngestConfig::default(), &mut sink, &NoProgress).unwrap();
    // The fork records bi_arx5 by hand guiding (TEACH_MODE, `--teleop.type=mock_teleop`).
    assert_eq!(report.system, CollectionSystem::Kinesthetic);
    assert_eq!(sink.episodes.len(), 2);
    let names: Vec<String> = ["left", "right"]
        .iter()
        .flat_map(|side| (1..=6).map(move |j| format!("{side}_joint_{j}")))
        .collect();
    for (e, episode) in sink.episodes.iter().enumerate() {
        assert_eq!(episode.system, CollectionSystem::Kinesthetic);
        assert_eq!(episode.arms, 2);
        assert_eq!(episode.joint_names, names);
        assert_eq!(episode.frame_count, 10);
        assert_eq!(
            episode.media_streams,
            vec![
                StreamName::new("left_wrist").unwrap(),
                StreamName::new("right_wrist").unwrap()
            ]
        );
        let frames: Vec<_> = sink.frames.iter().filter(|f| f.episode == episode.id).collect();
        for (k, frame) in frames.iter().enumerate() {
            let (joints, grippers) = expected(e, k);
            let stored = frame.joint_positions.as_ref().unwrap();
            assert_eq!(stored.len(), 12);
            for (got, want) in stored.iter().zip(&joints) {
                assert!(
                    (f64::from(*got) - want).abs() < 1e-6,
                    "episode {e} frame {k}: {got} vs {want}"
                );
            }
            assert_eq!(frame.arms.len(), 2);
            for (arm, want) in frame.arms.iter().zip(grippers) {
                assert!(arm.base_from_ee.is_none(), "no end-effector pose is invented");
                assert!((f64::from(arm.gripper_width) - want).abs() < 1e-6);
            }
        }
    }
    assert_eq!(sink.media[&StreamName::new("left_wrist").unwrap()].len(), 20);
}

fn x5_model(ee_link: &str) -> touchline_ingest::RobotModel {
    touchline_ingest::RobotModel {
        urdf: Path::new(env!("CARGO_MANIFEST_DIR")).join("../transforms/tests/fixtures/kinematics/X5.urdf"),
        base_link: "base_link".into(),
        ee_link: ee_link.into(),
    }
}

/// With `[[ingest.robot_model]]` (the ARX5 SDK's X5.urdf for both arms), each frame's
/// end-effector pose is the forward kinematics of that arm's recorded joints, and the pose
/// metrics apply.
#[test]
fn a_configured_robot_model_gives_poses_by_forward_kinematics() {
    let source = lerobot::dataset_source(&root()).unwrap();
    let config = IngestConfig {
        robot_model: vec![x5_model("eef_link")],
        ..IngestConfig::default()
    };
    let mut sink = MemorySink::default();
    lerobot::read_dataset(&root(), &source, &config, &mut sink, &NoProgress).unwrap();
    let urdf = std::fs::read_to_string(x5_model("eef_link").urdf).unwrap();
    let chain = touchline_transforms::SerialChain::from_urdf(&urdf, "base_link", "eef_link").unwrap();
    for (e, episode) in sink.episodes.iter().enumerate() {
        let frames: Vec<_> = sink.frames.iter().filter(|f| f.episode == episode.id).collect();
        for (k, frame) in frames.iter().enumerate() {
            let (joints, _) = expected(e, k);
            for (a, arm) in frame.arms.iter().enumerate() {
                let want = chain.base_from_ee(&joints[6 * a..6 * a + 6]).unwrap();
                let got = arm.base_from_ee.expect("a pose from the robot model");
                assert!(
                    (got.translation.vector - want.translation.vector).norm() < 1e-5,
                    "episode {e} frame {k} arm {a}: {got} vs {want}"
                );
                assert!(got.rotation.angle_to(&want.rotation) < 1e-5);
            }
        }
        let arms: Vec<Vec<_>> = frames.iter().map(|f| f.arms.clone()).collect();
        let quality = touchline_transforms::episode_quality(&arms, 30.0, &Default::default()).unwrap();
        assert!(
            quality.path_length_m > 0.0 && quality.jerk_rms.is_finite(),
            "{quality:?}"
        );
    }
}

#[test]
fn a_robot_model_that_does_not_fit_the_arm_is_refused_by_name() {
    let source = lerobot::dataset_source(&root()).unwrap();
    // base_link -> link4 moves four joints; the arms recorded six.
    let config = IngestConfig {
        robot_model: vec![x5_model("link4")],
        ..IngestConfig::default()
    };
    let error = lerobot::read_dataset(&root(), &source, &config, &mut MemorySink::default(), &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("X5.urdf") && error.contains("6 moving joints"),
        "{error}"
    );
    assert!(
        error.contains("left_joint_1") && error.contains("4 (joint1, joint2, joint3, joint4)"),
        "{error}"
    );
    let config = IngestConfig {
        robot_model: vec![x5_model("eef_link"), x5_model("eef_link"), x5_model("eef_link")],
        ..IngestConfig::default()
    };
    let error = lerobot::read_dataset(&root(), &source, &config, &mut MemorySink::default(), &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(error.contains("one per arm (2 arms recorded)"), "{error}");
}
