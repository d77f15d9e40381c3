//! VR-teleop bags written by mcap-ros2-support (fixtures/vr_teleop/generate.py).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::path::{Path, PathBuf};

use touchline_ingest::{IngestConfig, IngestError, MemorySink, NoProgress, vr_teleop};
use touchline_store::{StreamName, TrackingState};
use touchline_transforms::GapPolicy;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vr_teleop")
        .join(name)
}

#[test]
fn a_split_bag_becomes_one_episode_on_the_30_hz_clock() {
    let mut sink = MemorySink::default();
    let (source, report) =
        vr_teleop::read_bag(&fixture("clean"), &IngestConfig::default(), &mut sink, &NoProgress).unwrap();
    assert_eq!(source.files.len(), 2);
    assert_eq!(sink.episodes.len(), 1);
    let episode = &sink.episodes[0];
    assert_eq!(episode.frame_count, 61);
    assert_eq!(episode.task, "vase wiping");
    assert_eq!(episode.operator.as_deref(), Some("fixture"));
    assert_eq!(episode.success, Some(true));
    assert!(episode.valid);
    assert_eq!(episode.joint_names.len(), 7);
    assert!(
        report.notes.iter().any(|n| n.contains("/robot/ee_pose")),
        "{:?}",
        report.notes
    );
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.contains("/wrist_camera/image/compressed"))
    );

    assert_eq!(sink.frames.len(), 61);
    for frame in &sink.frames {
        let t = frame.timestamp_s;
        let arm = &frame.arms[0];
        assert_eq!(arm.tracking, TrackingState::Ok, "frame {}", frame.index);
        let [x, y, z] = arm.position().unwrap();
        assert!((x - (0.4 + 0.1 * t)).abs() < 1e-9, "x at {t}");
        assert!((y - 0.05 * t.sin()).abs() < 2e-6, "y at {t}");
        assert!((z - 0.2).abs() < 1e-12);
        assert!(
            (arm.base_from_ee.unwrap().rotation.angle() - 0.3 * t).abs() < 1e-6,
            "yaw at {t}"
        );
        assert!((f64::from(arm.gripper_width) - (0.08 - 0.02 * t)).abs() < 1e-6);
        let wrench = frame.wrench[0];
        assert!(
            (f64::from(wrench[2]) - (-2.0 - t)).abs() < 1e-5 && (f64::from(wrench[3]) - 0.1 * t).abs() < 1e-5,
            "wrench at {t}: {wrench:?}"
        );
        let joints = frame.joint_positions.as_ref().unwrap();
        assert!((f64::from(joints[2]) - (0.2 + 0.01 * t)).abs() < 1e-5);
    }

    let media = &sink.media[&StreamName::new("wrist_cam").unwrap()];
    assert_eq!(media.len(), 61);
    for (k, row) in media.iter().enumerate() {
        assert_eq!(row.index.0 as usize, k);
        let t = k as f64 / 30.0;
        // The nearest image; on a tie the earlier one (never a frame from the future).
        let position = t * 15.0;
        let candidates: Vec<i32> = if (position.fract() - 0.5).abs() < 1e-6 {
            vec![position.floor() as i32, position.ceil() as i32]
        } else {
            vec![position.round() as i32]
        };
        let grey = i32::from(row.image.pixels()[0]);
        assert!(
            candidates.iter().any(|c| (grey - c * 10 % 256).abs() <= 3),
            "frame {k}: grey {grey}, expected image {candidates:?}"
        );
        assert_eq!(row.encoding.as_deref(), Some("jpeg"));
        assert_eq!((row.source_width, row.source_height), (64, 48));
        assert_eq!(row.image.width(), 224);
    }
}

#[test]
fn a_tracking_gap_invalidates_or_splits_the_episode() {
    let mut sink = MemorySink::default();
    vr_teleop::read_bag(
        &fixture("gappy.mcap"),
        &IngestConfig::default().with_max_gap(0.25),
        &mut sink,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(sink.episodes.len(), 1);
    let episode = &sink.episodes[0];
    assert!(!episode.valid);
    assert!(
        episode.invalid_reason.as_deref().unwrap().contains("tracking lost"),
        "{:?}",
        episode.invalid_reason
    );
    let lost: Vec<u32> = sink
        .frames
        .iter()
        .filter(|f| f.arms[0].tracking == TrackingState::Lost)
        .map(|f| f.index.0)
        .collect();
    assert_eq!(lost.first(), Some(&31));
    assert_eq!(lost.last(), Some(&41));

    let mut config = IngestConfig::default().with_max_gap(0.25);
    config.gap_policy = GapPolicy::Split;
    config.min_frames = 10;
    let mut split = MemorySink::default();
    vr_teleop::read_bag(&fixture("gappy.mcap"), &config, &mut split, &NoProgress).unwrap();
    assert_eq!(split.episodes.len(), 2);
    assert!(split.episodes.iter().all(|e| e.valid));
    assert_eq!(
        split.episodes.iter().map(|e| e.frame_count).sum::<u32>() as usize,
        split.frames.len()
    );
    let media = &split.media[&StreamName::new("wrist_cam").unwrap()];
    assert_eq!(media.len(), split.frames.len());
    assert_eq!(
        media.iter().filter(|m| m.index.0 == 0).count(),
        2,
        "each piece numbers its frames from 0"
    );
}

#[test]
fn bad_bags_give_one_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture("gappy.mcap")).unwrap();
    let truncated = dir.path().join("cut.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let err = vr_teleop::read_bag(
        &truncated,
        &IngestConfig::default(),
        &mut MemorySink::default(),
        &NoProgress,
    )
    .unwrap_err();
    assert!(matches!(err, IngestError::Mcap { .. }), "{err}");
    assert!(touchline_store::error_line(&err).contains("cut.mcap"));

    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = vr_teleop::read_bag(
        &empty,
        &IngestConfig::default(),
        &mut MemorySink::default(),
        &NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(
            &err,
            IngestError::WrongSystem { expected, .. } if expected == "vr-teleop"
        ),
        "{err}"
    );

    // A bag without any pose topic: the talker sample.
    let talker = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/third_party/mcap/rosbag2_talker");
    let err = vr_teleop::read_bag(
        &talker,
        &IngestConfig::default(),
        &mut MemorySink::default(),
        &NoProgress,
    )
    .unwrap_err();
    let message = err.to_string();
    assert!(
        message.contains("no end-effector pose topic") && message.contains("/topic (String)"),
        "{message}"
    );

    // A configured topic whose encoding we cannot read is an error for that channel.
    let wrong = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/third_party/mcap/rosbag2_wrong_rmw_test");
    let mut config = IngestConfig::default();
    config.vr_teleop.topics.ee_pose = vec!["/test_topic".into()];
    let err = vr_teleop::read_bag(&wrong, &config, &mut MemorySink::default(), &NoProgress).unwrap_err();
    assert!(
        matches!(&err, IngestError::UnsupportedEncoding { topic, encoding, .. } if topic == "/test_topic" && encoding == "wrong_format"),
        "{err}"
    );
}

#[test]
fn real_sample_bags_with_poses_images_and_undecodable_channels() {
    // rosbags-rs' bag: 94 topics including PoseStamped, Image (rgb8) and CompressedImage.
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/third_party/mcap/rosbags-rs_test_bag_mcap");
    let mut config = IngestConfig::default();
    config.min_frames = 1;
    config.vr_teleop.topics.ee_pose = vec!["/test/geometry_msgs/pose_stamped".into()];
    config.vr_teleop.topics.wrist_image = Some("/test/sensor_msgs/image".into());
    // Its Image payloads are 30-byte placeholders: a clear error naming topic and sizes.
    let err = vr_teleop::read_bag(&bag, &config, &mut MemorySink::default(), &NoProgress).unwrap_err();
    let message = err.to_string();
    assert!(
        message.contains("/test/sensor_msgs/image message 0") && message.contains("needs 921600 bytes, message has 30"),
        "{message}"
    );

    config.vr_teleop.topics.wrist_image = Some(String::new()); // no camera
    config.vr_teleop.topics.joint_states = Some("/test/sensor_msgs/joint_state".into());
    let mut sink = MemorySink::default();
    let (_, report) = vr_teleop::read_bag(&bag, &config, &mut sink, &NoProgress).unwrap();
    assert_eq!(sink.episodes.len(), 1);
    assert_eq!(sink.frames.len() as u32, sink.episodes[0].frame_count);
    assert!(sink.frames.iter().all(|f| f.arms.len() == 1));
    assert!(
        sink.frames.iter().all(|f| f.wrench.len() == 1),
        "WrenchStamped detected and stored per arm"
    );
    assert!(!sink.media.contains_key(&StreamName::new("wrist_cam").unwrap()));
    assert!(
        !report.notes.iter().any(|n| n.contains("wrist image")),
        "{:?}",
        report.notes
    );
}

/// A bag whose only pose channel is in an encoding touchline does not read: the error names
/// that topic, its encoding and the encodings touchline reads (not "no pose topic found").
#[test]
fn a_pose_topic_in_an_unread_encoding_is_named_with_its_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("bag");
    std::fs::create_dir(&bag).unwrap();
    let file = std::fs::File::create(bag.join("bag_0.mcap")).unwrap();
    let mut writer = mcap::WriteOptions::new().profile("ros2").create(file).unwrap();
    let schema = writer
        .add_schema(
            "geometry_msgs/msg/PoseStamped",
            "ros2msg",
            b"std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        )
        .unwrap();
    let channel = writer
        .add_channel(schema, "/vr/ee_pose", "cbor", &std::collections::BTreeMap::new())
        .unwrap();
    for k in 0..3u64 {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: k as u32,
            log_time: 1_000_000_000 + k * 10_000_000,
            publish_time: 1_000_000_000 + k * 10_000_000,
        };
        writer.write_to_known_channel(&header, &[0xa0]).unwrap();
    }
    writer.finish().unwrap();
    drop(writer);

    let err = vr_teleop::read_bag(&bag, &IngestConfig::default(), &mut MemorySink::default(), &NoProgress).unwrap_err();
    assert!(
        matches!(&err, IngestError::UnsupportedEncoding { topic, encoding, .. } if topic == "/vr/ee_pose" && encoding == "cbor"),
        "{err}"
    );
    let line = touchline_store::error_line(&err);
    assert!(
        line.contains("/vr/ee_pose") && line.contains("`cbor`") && line.contains("cdr") && line.contains("json"),
        "{line}"
    );
}
