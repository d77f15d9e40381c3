//! VR teleoperation recordings: ROS 2 bags in MCAP (one bag = one demonstration, possibly
//! split over several files, with or without rosbag2's metadata.yaml).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use touchline_store::{CollectionSystem, EpisodeId, MediaRecord, StreamName};
use touchline_transforms::{FrameClock, PoseSample, Rig, Segment, nearest_indices};

use crate::assemble::{ArmTrack, EpisodeMeta, JointTrack, resample_tracks, segments, write_segment_frames};
use crate::config::{IngestConfig, TopicMap};
use crate::error::{IngestError, Result};
use crate::mcap_file::{ChannelInfo, Decoder, McapEvent, read_mcap};
use crate::media::{DecodedFrame, decode_encoded, raw_to_rgb, training_copy};
use crate::report::{IngestReport, Progress};
use crate::ros2::Value;
use crate::sink::{EpisodeSink, SourceInfo, files_under};

/// The media stream of a bag's wrist camera.
pub(crate) const WRIST_STREAM: &str = "wrist_cam";

/// The .mcap files of a bag (a folder or one file), in recording order: metadata.yaml's
/// `relative_file_paths` when present, else by the numeric suffix rosbag2 gives splits.
/// Returns the .mcap files and the files of the source's identity (.mcap and .yaml).
pub(crate) fn bag_files(path: &Path) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    if path.is_file() {
        return Ok((vec![path.to_owned()], vec![path.to_owned()]));
    }
    let all = files_under(path)?;
    let metadata = path.join("metadata.yaml");
    let mut mcaps: Vec<PathBuf> = all
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .cloned()
        .collect();
    if metadata.exists() {
        let text = crate::sink::read_regular_text(&metadata, crate::sink::METADATA_BYTES)?;
        let listed = relative_file_paths(&text);
        if !listed.is_empty() {
            let mut ordered = Vec::new();
            for name in listed {
                let file = path.join(&name);
                if !file.exists() {
                    return Err(IngestError::Missing {
                        path: metadata.clone(),
                        what: "bag file",
                        expected: name,
                        available: mcaps
                            .iter()
                            .map(|p| p.display().to_string())
                            .collect::<Vec<_>>()
                            .join(", "),
                    });
                }
                ordered.push(file);
            }
            mcaps = ordered;
        }
    } else {
        mcaps.sort_by_key(|p| {
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let suffix: u64 = stem.rsplit('_').next().and_then(|s| s.parse().ok()).unwrap_or(0);
            (suffix, stem)
        });
    }
    if mcaps.is_empty() {
        return Err(IngestError::WrongSystem {
            path: path.to_owned(),
            expected: "vr-teleop".into(),
            reason: "no .mcap files".into(),
        });
    }
    let hashed: Vec<PathBuf> = all
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "mcap" || e == "yaml"))
        .collect();
    Ok((mcaps, hashed))
}

/// The `relative_file_paths` list of a rosbag2 metadata.yaml (a flat YAML list).
fn relative_file_paths(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_list = false;
    let mut indent = 0;
    for line in text.lines() {
        let trimmed = line.trim_start();
        if trimmed.starts_with("relative_file_paths:") {
            in_list = true;
            indent = line.len() - trimmed.len();
            continue;
        }
        if in_list {
            let this_indent = line.len() - trimmed.len();
            match trimmed.strip_prefix("- ") {
                Some(item) if this_indent >= indent => out.push(item.trim().trim_matches(['"', '\'']).to_owned()),
                _ => break,
            }
        }
    }
    out
}

#[derive(Debug, Default)]
struct TopicSamples {
    schema: String,
    /// (time, sample) of low-dimensional messages, reduced to their numbers at read time so
    /// that a long bag costs a few dozen bytes per message.
    values: Vec<(f64, Compact)>,
    /// Times of image messages (payloads are read in the second pass).
    image_times: Vec<f64>,
}

/// A message's time in seconds since `origin_ns`: the header stamp where set, else the log
/// time. Differences are taken in integer nanoseconds, as epoch seconds in f64 keep only
/// ~0.2 us and would blur the 30 Hz clock.
fn stamp(value: &Value, log_time_ns: u64, origin_ns: u64) -> f64 {
    let header_ns = value.get("header.stamp").and_then(|s| {
        let sec = s.get("sec")?.as_f64()? as i64;
        let nanosec = s.get("nanosec")?.as_f64()? as i64;
        sec.checked_mul(1_000_000_000)?.checked_add(nanosec)
    });
    let ns = match header_ns {
        Some(ns) if ns > 0 => ns,
        _ => log_time_ns as i64,
    };
    (ns - origin_ns as i64) as f64 * 1e-9
}

fn is_image(type_name: &str) -> bool {
    matches!(type_name, "Image" | "CompressedImage")
}

fn is_lowdim(type_name: &str) -> bool {
    matches!(
        type_name,
        "PoseStamped"
            | "TransformStamped"
            | "TFMessage"
            | "JointState"
            | "Float32"
            | "Float64"
            | "WrenchStamped"
            | "Wrench"
    )
}

/// What pass 1 keeps of a low-dimensional message.
#[derive(Debug, Clone)]
enum Compact {
    /// x, y, z, qx, qy, qz, qw (NaN where a field was missing).
    Pose([f64; 7]),
    /// TF transforms: (child frame, pose).
    Transforms(Vec<(String, [f64; 7])>),
    /// Joint names (shared between messages while they do not change) and positions.
    Joints(std::sync::Arc<Vec<String>>, Vec<f64>),
    Scalar(f64),
    /// fx, fy, fz, tx, ty, tz.
    Wrench([f64; 6]),
}

fn pose_fields(value: &Value, position: &str, orientation: &str) -> [f64; 7] {
    let number = |path: &str, key: &str| {
        value
            .get(path)
            .and_then(|v| v.get(key))
            .and_then(Value::as_f64)
            .unwrap_or(f64::NAN)
    };
    [
        number(position, "x"),
        number(position, "y"),
        number(position, "z"),
        number(orientation, "x"),
        number(orientation, "y"),
        number(orientation, "z"),
        number(orientation, "w"),
    ]
}

fn compact(type_name: &str, value: &Value, previous_names: Option<&std::sync::Arc<Vec<String>>>) -> Option<Compact> {
    match type_name {
        "PoseStamped" => Some(Compact::Pose(pose_fields(value, "pose.position", "pose.orientation"))),
        "TransformStamped" => Some(Compact::Transforms(vec![(
            value
                .get("child_frame_id")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
            pose_fields(value, "transform.translation", "transform.rotation"),
        )])),
        "TFMessage" => Some(Compact::Transforms(
            value
                .get("transforms")
                .and_then(Value::as_array)
                .unwrap_or(&[])
                .iter()
                .map(|t| {
                    (
                        t.get("child_frame_id").and_then(Value::as_str).unwrap_or("").to_owned(),
                        pose_fields(t, "transform.translation", "transform.rotation"),
                    )
                })
                .collect(),
        )),
        "JointState" => {
            let names: Vec<String> = value
                .get("name")
                .and_then(Value::as_array)
                .unwrap_or(&[])
                .iter()
                .filter_map(|n| n.as_str().map(str::to_owned))
                .collect();
            let positions = value
                .get("position")
                .and_then(Value::as_array)
                .unwrap_or(&[])
                .iter()
                .filter_map(Value::as_f64)
                .collect();
            let names = match previous_names {
                Some(previous) if **previous == names => previous.clone(),
                _ => std::sync::Arc::new(names),
            };
            Some(Compact::Joints(names, positions))
        }
        "Float32" | "Float64" => value.get("data").and_then(Value::as_f64).map(Compact::Scalar),
        "WrenchStamped" | "Wrench" => {
            let root = if type_name == "WrenchStamped" { "wrench." } else { "" };
            let number = |path: String| value.get(&path).and_then(Value::as_f64).unwrap_or(f64::NAN);
            Some(Compact::Wrench([
                number(format!("{root}force.x")),
                number(format!("{root}force.y")),
                number(format!("{root}force.z")),
                number(format!("{root}torque.x")),
                number(format!("{root}torque.y")),
                number(format!("{root}torque.z")),
            ]))
        }
        _ => None,
    }
}

fn pose_from(fields: &[f64; 7]) -> Option<Isometry3<f64>> {
    let [x, y, z, qx, qy, qz, qw] = *fields;
    let quaternion = Quaternion::new(qw, qx, qy, qz);
    let norm = quaternion.norm();
    if ![x, y, z].iter().all(|v| v.is_finite())
        || !norm.is_finite()
        || (norm - 1.0).abs() > touchline_store::QUATERNION_NORM_TOLERANCE
    {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::new_normalize(quaternion),
    ))
}

/// Poses of one topic, following `child_frame` on TF topics (whose transforms take their
/// message's time).
fn pose_samples(
    path: &Path,
    topic: &str,
    samples: &TopicSamples,
    child_frame: Option<&str>,
    rig: &Rig,
) -> Result<Vec<PoseSample>> {
    let mut out = Vec::new();
    for (index, (time_s, sample)) in samples.values.iter().enumerate() {
        let poses: Vec<&[f64; 7]> = match sample {
            Compact::Pose(fields) => vec![fields],
            Compact::Transforms(transforms) => transforms
                .iter()
                .filter(|(child, _)| child_frame.is_none_or(|c| c == child))
                .map(|(_, f)| f)
                .collect(),
            _ => Vec::new(),
        };
        for fields in poses {
            let Some(pose) = pose_from(fields) else {
                return Err(IngestError::field(
                    path,
                    format!("{topic} message {index} pose"),
                    "finite position and a unit quaternion",
                    format!("{fields:?}"),
                ));
            };
            out.push(PoseSample {
                time_s: *time_s,
                pose: rig.base_from_ee(&pose),
                measured: true,
            });
        }
    }
    Ok(out)
}

/// Gripper widths of a Float32/Float64 or JointState topic (its first joint named *gripper*).
fn gripper_samples(samples: &TopicSamples) -> (Vec<f64>, Vec<f64>) {
    let mut times = Vec::new();
    let mut widths = Vec::new();
    for (t, sample) in &samples.values {
        let width = match sample {
            Compact::Joints(names, positions) => {
                let index = names.iter().position(|n| n.contains("gripper")).unwrap_or(0);
                positions.get(index).copied()
            }
            Compact::Scalar(v) => Some(*v),
            _ => None,
        };
        if let Some(w) = width {
            times.push(*t);
            widths.push(w);
        }
    }
    (times, widths)
}

fn joint_track(samples: &TopicSamples, exclude_gripper: bool) -> JointTrack {
    let mut track = JointTrack::default();
    for (t, sample) in &samples.values {
        let Compact::Joints(names, positions) = sample else {
            continue;
        };
        let kept: Vec<(&String, f64)> = names
            .iter()
            .zip(positions.iter().copied())
            .filter(|(name, _)| !(exclude_gripper && name.contains("gripper")))
            .collect();
        if track.names.is_empty() {
            track.names = kept.iter().map(|(name, _)| (*name).clone()).collect();
        }
        if kept.len() != track.names.len() {
            continue;
        }
        track.times.push(*t);
        track.values.push(kept.iter().map(|&(_, p)| p).collect());
    }
    track
}

/// Wrench samples of a WrenchStamped topic; non-finite values are an error naming the message.
fn wrench_samples(path: &Path, topic: &str, samples: &TopicSamples) -> Result<(Vec<f64>, Vec<[f64; 6]>)> {
    let mut times = Vec::new();
    let mut values = Vec::new();
    for (index, (t, sample)) in samples.values.iter().enumerate() {
        if let Compact::Wrench(w) = sample {
            if w.iter().any(|v| !v.is_finite()) {
                return Err(IngestError::field(
                    path,
                    format!("{topic} message {index} wrench"),
                    "finite force and torque",
                    format!("{w:?}"),
                ));
            }
            times.push(*t);
            values.push(*w);
        }
    }
    Ok((times, values))
}

/// The resolved topic map, with a sentence per automatic choice.
#[derive(Debug, Clone, Default)]
struct Resolved {
    ee_pose: Vec<String>,
    ee_child_frame: Vec<Option<String>>,
    gripper: Vec<Option<String>>,
    joint_states: Option<String>,
    wrist_image: Option<String>,
    wrench: Vec<Option<String>>,
}

#[expect(
    clippy::too_many_lines,
    reason = "one block per topic role, each a few lines of the same shape"
)]
fn resolve(
    path: &Path,
    map: &TopicMap,
    topics: &BTreeMap<String, TopicSamples>,
    unsupported: &BTreeMap<String, String>,
    report: &mut IngestReport,
) -> Result<Resolved> {
    let by_type = |types: &[&str]| -> Vec<String> {
        topics
            .iter()
            .filter(|(_, s)| types.contains(&s.schema.as_str()) && (!s.values.is_empty() || !s.image_times.is_empty()))
            .map(|(t, _)| t.clone())
            .collect()
    };
    let require = |topic: &String| -> Result<()> {
        if topics.contains_key(topic) {
            Ok(())
        } else {
            Err(IngestError::Missing {
                path: path.to_owned(),
                what: "topic",
                expected: topic.clone(),
                available: topics.keys().cloned().collect::<Vec<_>>().join(", "),
            })
        }
    };
    let mut resolved = Resolved::default();
    if map.ee_pose.is_empty() {
        let candidates = by_type(&["PoseStamped", "TransformStamped", "TFMessage"]);
        let preferred = candidates
            .iter()
            .find(|t| t.contains("ee") || t.contains("tcp") || t.contains("end_effector"))
            .or(candidates.first());
        let Some(topic) = preferred else {
            // A pose topic that is there but in an encoding we do not read: say that.
            let pose_types = ["PoseStamped", "TransformStamped", "TFMessage"];
            if let Some((topic, encoding)) = unsupported
                .iter()
                .find(|(t, _)| topics.get(*t).is_some_and(|s| pose_types.contains(&s.schema.as_str())))
            {
                return Err(IngestError::UnsupportedEncoding {
                    path: path.to_owned(),
                    topic: topic.clone(),
                    encoding: encoding.clone(),
                });
            }
            return Err(IngestError::Missing {
                path: path.to_owned(),
                what: "end-effector pose topic",
                expected: "a PoseStamped, TransformStamped or TFMessage topic (or set vr_teleop.topics.ee_pose)".into(),
                available: topics
                    .iter()
                    .map(|(t, s)| format!("{t} ({})", s.schema))
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        };
        report.notes.push(format!(
            "end-effector pose: {topic} (detected by schema {})",
            topics[topic].schema
        ));
        resolved.ee_pose.push(topic.clone());
    } else {
        for topic in &map.ee_pose {
            require(topic)?;
        }
        resolved.ee_pose = map.ee_pose.clone();
    }
    resolved.ee_child_frame = (0..resolved.ee_pose.len())
        .map(|i| map.ee_child_frame.get(i).cloned())
        .collect();
    if map.gripper.is_empty() {
        let candidates: Vec<String> = topics
            .iter()
            .filter(|(t, s)| t.contains("gripper") && matches!(s.schema.as_str(), "Float32" | "Float64" | "JointState"))
            .map(|(t, _)| t.clone())
            .collect();
        resolved.gripper = (0..resolved.ee_pose.len())
            .map(|i| candidates.get(i).cloned())
            .collect();
        for topic in resolved.gripper.iter().flatten() {
            report.notes.push(format!("gripper: {topic} (detected by name)"));
        }
    } else {
        for topic in &map.gripper {
            require(topic)?;
        }
        resolved.gripper = map.gripper.iter().cloned().map(Some).collect();
    }
    if map.wrench.is_empty() {
        let candidates = by_type(&["WrenchStamped"]);
        resolved.wrench = (0..resolved.ee_pose.len())
            .map(|i| candidates.get(i).cloned())
            .collect();
        for topic in resolved.wrench.iter().flatten() {
            report
                .notes
                .push(format!("wrench: {topic} (detected by schema WrenchStamped)"));
        }
    } else {
        for topic in &map.wrench {
            require(topic)?;
        }
        resolved.wrench = map.wrench.iter().cloned().map(Some).collect();
    }
    resolved.joint_states = match &map.joint_states {
        Some(topic) => {
            require(topic)?;
            Some(topic.clone())
        }
        None => {
            let found = by_type(&["JointState"])
                .into_iter()
                .find(|t| !resolved.gripper.contains(&Some(t.clone())));
            if let Some(topic) = &found {
                report
                    .notes
                    .push(format!("joint states: {topic} (detected by schema JointState)"));
            }
            found
        }
    };
    resolved.wrist_image = match &map.wrist_image {
        Some(topic) if topic.is_empty() => None,
        Some(topic) => {
            require(topic)?;
            Some(topic.clone())
        }
        None => {
            let candidates = by_type(&["CompressedImage", "Image"]);
            let found = candidates
                .iter()
                .find(|t| t.contains("wrist"))
                .or(candidates.first())
                .cloned();
            if let Some(topic) = &found {
                report.notes.push(format!(
                    "wrist image: {topic} (detected by schema {})",
                    topics[topic].schema
                ));
            }
            found
        }
    };
    Ok(resolved)
}

/// Reads one bag into `sink`: one episode (or several, if the gap policy splits it).
pub fn read_bag(
    input: &Path,
    config: &IngestConfig,
    sink: &mut dyn EpisodeSink,
    progress: &dyn Progress,
) -> Result<(SourceInfo, IngestReport)> {
    let (mcaps, source) = bag_source(input)?;
    read_bag_source(input, &mcaps, &source, config, sink, progress).map(|report| (source, report))
}

/// The bag's .mcap files in order and its source identity: the hash of the folder's files
/// (relative paths and contents), or of a single file's bytes alone, so that the same bag
/// under another name is the same source.
pub fn bag_source(input: &Path) -> Result<(Vec<PathBuf>, SourceInfo)> {
    let (mcaps, hashed) = bag_files(input)?;
    let source = SourceInfo::hash(input, hashed)?;
    Ok((mcaps, source))
}

/// [`read_bag`] for a source already listed and hashed.
pub fn read_bag_source(
    input: &Path,
    mcaps: &[PathBuf],
    source: &SourceInfo,
    config: &IngestConfig,
    sink: &mut dyn EpisodeSink,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    let mut report = IngestReport::new(source, config.system.unwrap_or(CollectionSystem::VrTeleop));
    let rig = Rig::new(&config.vr_teleop.calibration.clone()).map_err(|e| IngestError::transform(input, e))?;

    let BagScan {
        topics,
        metadata,
        undecodable,
        unsupported,
        mut decode_failures,
    } = scan_bag(mcaps, source, &config.limits, progress)?;
    report_skipped(&mut report, &undecodable, &unsupported);

    let resolved = resolve(input, &config.vr_teleop.topics, &topics, &unsupported, &mut report)?;
    // A topic we need that could not be decoded is an error for that topic, not a skip.
    for topic in resolved
        .ee_pose
        .iter()
        .chain(resolved.gripper.iter().flatten())
        .chain(resolved.wrench.iter().flatten())
        .chain(&resolved.joint_states)
        .chain(&resolved.wrist_image)
    {
        if let Some(encoding) = unsupported.get(topic) {
            return Err(IngestError::UnsupportedEncoding {
                path: input.to_owned(),
                topic: topic.clone(),
                encoding: encoding.clone(),
            });
        }
        if let Some((count, source)) = decode_failures.remove(topic) {
            return Err(IngestError::Decode {
                path: input.to_owned(),
                topic: topic.clone(),
                index: count,
                source,
            });
        }
    }

    let empty = TopicSamples::default();
    let (arms, joints) = arm_tracks(input, &topics, &resolved, &rig)?;

    let first = arms
        .iter()
        .filter_map(|a| a.poses.first())
        .map(|p| p.time_s)
        .fold(f64::NEG_INFINITY, f64::max);
    let last = arms
        .iter()
        .filter_map(|a| a.poses.last())
        .map(|p| p.time_s)
        .fold(f64::INFINITY, f64::min);
    if arms.iter().any(|a| a.poses.is_empty()) || last < first || !last.is_finite() {
        return Err(IngestError::EmptyEpisode {
            path: input.to_owned(),
            episode: resolved.ee_pose.join(", "),
        });
    }
    let clock = FrameClock::covering(first, last, config.fps).map_err(|e| IngestError::transform(input, e))?;
    let table = resample_tracks(input, &arms, joints.as_ref(), clock, config.max_gap_s)?;
    let pieces = segments(&table, config);
    let stream = StreamName::new(WRIST_STREAM)?;
    let meta = EpisodeMeta {
        system: config.system.unwrap_or(CollectionSystem::VrTeleop),
        task: metadata
            .get("task")
            .cloned()
            .or_else(|| config.task.clone())
            .unwrap_or_else(|| "unspecified".into()),
        operator: metadata.get("operator").cloned().or_else(|| config.operator.clone()),
        success: metadata.get("success").and_then(|s| s.parse().ok()),
        joint_names: joints.as_ref().map(|j| j.names.clone()).unwrap_or_default(),
        force_sensors: Vec::new(),
        media_streams: if resolved.wrist_image.is_some() {
            vec![stream.clone()]
        } else {
            Vec::new()
        },
    };
    let mut records = Vec::new();
    let mut ids = Vec::new();
    for (k, piece) in pieces.iter().enumerate() {
        let id = source.episode_id(CollectionSystem::VrTeleop, k)?;
        records.push(write_segment_frames(sink, source, &id, &table, piece, &meta)?);
        ids.push(id);
    }

    // Pass 2: images for the frames that were kept.
    if let Some(topic) = &resolved.wrist_image {
        let images = WristImages {
            input,
            mcaps,
            topic,
            clock: &clock,
            pieces: &pieces,
            ids: &ids,
            stream: &stream,
            side: config.image_side,
            limits: &config.limits,
        };
        images.write(&topics.get(topic).unwrap_or(&empty).image_times, sink, progress)?;
    }
    for record in records {
        report.add_episode(&record);
        sink.episode(record)?;
    }
    Ok(report)
}

/// What a first pass over a bag's files finds: every channel with its low-dimensional
/// samples and image times, the `touchline` metadata, and the channels that cannot be read.
struct BagScan {
    topics: BTreeMap<String, TopicSamples>,
    metadata: BTreeMap<String, String>,
    undecodable: BTreeMap<String, String>,
    unsupported: BTreeMap<String, String>,
    /// Per topic: messages that failed to decode, and the first failure.
    decode_failures: BTreeMap<String, (usize, crate::mcap_file::DecodeError)>,
}

fn scan_bag(
    mcaps: &[PathBuf],
    source: &SourceInfo,
    limits: &crate::config::Limits,
    progress: &dyn Progress,
) -> Result<BagScan> {
    let mut topics: BTreeMap<String, TopicSamples> = BTreeMap::new();
    let mut metadata: BTreeMap<String, String> = BTreeMap::new();
    let mut undecodable: BTreeMap<String, String> = BTreeMap::new();
    let mut unsupported: BTreeMap<String, String> = BTreeMap::new();
    let mut decode_failures: BTreeMap<String, (usize, crate::mcap_file::DecodeError)> = BTreeMap::new();
    let mut origin_ns: Option<u64> = None;
    progress.start("reading bag", source.bytes);
    for file in mcaps {
        read_mcap(file, limits, |event| {
            match event {
                McapEvent::Channel(channel) => note_channel(channel, &mut topics, &mut undecodable, &mut unsupported),
                McapEvent::Metadata {
                    name: "touchline",
                    values,
                } => metadata.extend(values.clone()),
                McapEvent::Metadata { .. } => {}
                McapEvent::Message {
                    channel,
                    log_time_ns,
                    data,
                } => {
                    let type_name = channel.type_name();
                    if !(is_lowdim(type_name) || is_image(type_name))
                        || !matches!(channel.decoder, Decoder::Cdr(_) | Decoder::Json)
                    {
                        return Ok(());
                    }
                    let entry = topics.entry(channel.topic.clone()).or_default();
                    match channel.decode(data) {
                        Ok(value) => {
                            let origin = *origin_ns.get_or_insert(log_time_ns);
                            let t = stamp(&value, log_time_ns, origin);
                            if is_image(type_name) {
                                entry.image_times.push(t);
                            } else {
                                let previous_names = match entry.values.last() {
                                    Some((_, Compact::Joints(names, _))) => Some(names),
                                    _ => None,
                                };
                                if let Some(sample) = compact(type_name, &value, previous_names) {
                                    entry.values.push((t, sample));
                                }
                            }
                        }
                        Err(reason) => {
                            let failure = decode_failures.entry(channel.topic.clone()).or_insert((0, reason));
                            failure.0 += 1;
                        }
                    }
                }
            }
            Ok(())
        })?;
        progress.advance(std::fs::metadata(file).map(|m| m.len()).unwrap_or(0));
    }
    progress.finish();
    Ok(BagScan {
        topics,
        metadata,
        undecodable,
        unsupported,
        decode_failures,
    })
}

/// The pose, gripper and wrench samples of every arm, and the joint track, of the resolved
/// topics.
fn arm_tracks(
    input: &Path,
    topics: &BTreeMap<String, TopicSamples>,
    resolved: &Resolved,
    rig: &Rig,
) -> Result<(Vec<ArmTrack>, Option<JointTrack>)> {
    let empty = TopicSamples::default();
    let mut arms = Vec::new();
    for (k, topic) in resolved.ee_pose.iter().enumerate() {
        let samples = topics.get(topic).unwrap_or(&empty);
        let child_frame = resolved.ee_child_frame.get(k).cloned().flatten();
        let mut poses = pose_samples(input, topic, samples, child_frame.as_deref(), rig)?;
        // Out-of-order stamps across split files are sorted; equal or decreasing stamps within
        // one topic are an error (reported by the resampler with the index).
        poses.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        let (gripper_times, gripper) = match resolved.gripper.get(k).cloned().flatten() {
            Some(g) => gripper_samples(topics.get(&g).unwrap_or(&empty)),
            None => (Vec::new(), Vec::new()),
        };
        let (wrench_times, wrench) = match resolved.wrench.get(k).cloned().flatten() {
            Some(w) => wrench_samples(input, &w, topics.get(&w).unwrap_or(&empty))?,
            None => (Vec::new(), Vec::new()),
        };
        arms.push(ArmTrack {
            poses,
            gripper_times,
            gripper,
            wrench_times,
            wrench,
        });
    }
    let joints = resolved
        .joint_states
        .as_ref()
        .map(|t| joint_track(topics.get(t).unwrap_or(&empty), true));

    Ok((arms, joints))
}

/// The wrist camera's images of the kept frames, one pass over the bag's files.
struct WristImages<'a> {
    input: &'a Path,
    mcaps: &'a [PathBuf],
    topic: &'a String,
    clock: &'a FrameClock,
    pieces: &'a [Segment],
    ids: &'a [EpisodeId],
    stream: &'a StreamName,
    side: u32,
    limits: &'a crate::config::Limits,
}

impl WristImages<'_> {
    /// Decodes the image nearest each kept frame (`times`: the topic's image stamps) and
    /// writes its media rows.
    fn write(&self, times: &[f64], sink: &mut dyn EpisodeSink, progress: &dyn Progress) -> Result<()> {
        let WristImages {
            input,
            mcaps,
            topic: image_topic,
            clock,
            pieces,
            ids,
            stream,
            side,
            limits,
        } = *self;
        let picks =
            nearest_indices("wrist image timestamps", times, clock).map_err(|e| IngestError::transform(input, e))?;
        // image index -> [(episode position, frame within episode)], in frame order.
        let mut wanted: BTreeMap<usize, Vec<(usize, u32, f64)>> = BTreeMap::new();
        for (e, piece) in pieces.iter().enumerate() {
            for (k, frame) in piece.frames.clone().enumerate() {
                let Some(&pick) = picks.get(frame) else { continue };
                wanted
                    .entry(pick)
                    .or_default()
                    .push((e, k as u32, clock.time(frame) - clock.time(piece.frames.start)));
            }
        }
        let last_needed = wanted.keys().next_back().copied().unwrap_or(0);
        let mut index = 0usize;
        let mut pending: Vec<MediaRecord> = Vec::new();
        let mut pending_episode = None;
        let needed: BTreeSet<usize> = wanted.keys().copied().collect();
        progress.start("decoding wrist images", needed.len() as u64);
        for file in mcaps {
            if index > last_needed {
                break;
            }
            read_mcap(file, limits, |event| {
                let McapEvent::Message { channel, data, .. } = event else {
                    return Ok(());
                };
                if &channel.topic != image_topic {
                    return Ok(());
                }
                let this = index;
                index += 1;
                let Some(targets) = wanted.get(&this) else {
                    return Ok(());
                };
                let value = channel.decode(data).map_err(|source| IngestError::Decode {
                    path: file.clone(),
                    topic: image_topic.clone(),
                    index: this,
                    source,
                })?;
                let what = format!("{image_topic} message {this}");
                let (encoding, original, frame) = decode_image(file, &what, channel.type_name(), &value)?;
                let copy = training_copy(file, &what, &frame, side)?;
                for &(episode, frame_index, timestamp_s) in targets {
                    if pending_episode != Some(episode) && !pending.is_empty() {
                        sink.media(stream, &pending)?;
                        pending.clear();
                    }
                    let Some(id) = ids.get(episode) else { continue };
                    pending_episode = Some(episode);
                    pending.push(MediaRecord {
                        episode: id.clone(),
                        index: touchline_store::FrameIndex(frame_index),
                        timestamp_s,
                        encoding: encoding.map(str::to_owned),
                        original: original.clone(),
                        source_height: frame.height,
                        source_width: frame.width,
                        image: copy.clone(),
                    });
                    if pending.len() >= 64 {
                        sink.media(stream, &pending)?;
                        pending.clear();
                    }
                }
                progress.advance(1);
                Ok(())
            })?;
        }
        sink.media(stream, &pending)?;
        progress.finish();
        Ok(())
    }
}

/// Channels left out of the episode, with why, for the summary.
fn report_skipped(
    report: &mut IngestReport,
    undecodable: &BTreeMap<String, String>,
    unsupported: &BTreeMap<String, String>,
) {
    for (topic, reason) in undecodable {
        report.skipped_channels.push(format!("{topic}: {reason}"));
    }
    for (topic, encoding) in unsupported {
        report
            .skipped_channels
            .push(format!("{topic}: unsupported message encoding `{encoding}`"));
    }
}

fn note_channel(
    channel: &ChannelInfo,
    topics: &mut BTreeMap<String, TopicSamples>,
    undecodable: &mut BTreeMap<String, String>,
    unsupported: &mut BTreeMap<String, String>,
) {
    match &channel.decoder {
        Decoder::Undecodable(reason) => {
            undecodable.insert(channel.topic.clone(), reason.clone());
        }
        Decoder::UnsupportedEncoding(encoding) => {
            unsupported.insert(channel.topic.clone(), encoding.clone());
        }
        _ => {}
    }
    let entry = topics.entry(channel.topic.clone()).or_default();
    entry.schema = channel.type_name().to_owned();
}

type ImageParts = (Option<&'static str>, Option<Vec<u8>>, DecodedFrame);

fn decode_image(path: &Path, what: &str, type_name: &str, value: &Value) -> Result<ImageParts> {
    let data = value
        .get("data")
        .and_then(Value::as_bytes)
        .ok_or_else(|| IngestError::field(path, format!("{what}.data"), "uint8[] image bytes", "missing"))?;
    if type_name == "CompressedImage" {
        let (encoding, frame) = decode_encoded(path, what, data)?;
        Ok((Some(encoding), Some(data.to_vec()), frame))
    } else {
        let get = |name: &str| value.get(name).and_then(Value::as_f64).map(|v| v as u32);
        let (Some(width), Some(height), Some(step)) = (get("width"), get("height"), get("step")) else {
            return Err(IngestError::field(
                path,
                what.to_string(),
                "width, height and step",
                "missing",
            ));
        };
        let encoding = value.get("encoding").and_then(Value::as_str).unwrap_or("");
        // Kept as lossless PNG: the export hands it on as an image feature as it does a
        // recorded PNG.
        let frame = raw_to_rgb(path, what, encoding, width, height, step, data)?;
        let png = crate::media::lossless_png(path, what, &frame)?;
        Ok((Some("png"), Some(png), frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_yaml_file_list() {
        let text = "rosbag2_bagfile_information:\n  relative_file_paths:\n  - talker.mcap\n  - 'b.mcap'\n  starting_time:\n    nanoseconds_since_epoch: 1\n";
        assert_eq!(relative_file_paths(text), vec!["talker.mcap", "b.mcap"]);
    }
}
