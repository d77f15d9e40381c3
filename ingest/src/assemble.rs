//! From per-stream samples to stored episodes: resampling onto the frame clock, gap
//! handling, and the frame rows of each resulting episode.

use std::path::Path;

use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, ForceField, FrameIndex, FrameRecord, StreamName,
    TrackingState,
};
use touchline_transforms::{FrameClock, PoseSample, Segment, apply_gap_policy, resample_linear, resample_poses};

use crate::config::IngestConfig;
use crate::error::{IngestError, Result};
use crate::sink::{EpisodeSink, SourceInfo};

/// One arm's pose (already in the robot base frame) and gripper samples.
#[derive(Debug, Clone, Default)]
pub struct ArmTrack {
    /// End-effector poses in the base frame, in time order.
    pub poses: Vec<PoseSample>,
    /// Times of the gripper readings (s).
    pub gripper_times: Vec<f64>,
    /// Gripper widths (m).
    pub gripper: Vec<f64>,
    /// Wrench samples (fx, fy, fz, tx, ty, tz), where recorded.
    pub wrench_times: Vec<f64>,
    /// Wrench readings (N, N m).
    pub wrench: Vec<[f64; 6]>,
}

/// Joint positions over time.
#[derive(Debug, Clone, Default)]
pub struct JointTrack {
    /// Joint names, in order.
    pub names: Vec<String>,
    /// Times of the readings (s).
    pub times: Vec<f64>,
    /// One row per sample, `names.len()` values each.
    pub values: Vec<Vec<f64>>,
}

/// An episode's low-dimensional data on its frame clock.
#[derive(Debug, Clone)]
pub struct FrameTable {
    /// The frame clock the rows are on.
    pub clock: FrameClock,
    /// Per frame, one state per arm.
    pub arms: Vec<Vec<ArmState>>,
    /// Joint positions per frame, where recorded.
    pub joints: Option<Vec<Vec<f32>>>,
    /// Per frame, one field per force sensor (empty when there are none).
    pub force_fields: Vec<Vec<ForceField>>,
    /// Per frame, one wrench per arm (empty when not recorded).
    pub wrench: Vec<Vec<[f32; 6]>>,
}

impl FrameTable {
    /// Per frame: lost where any arm is lost, else interpolated where any is, else ok.
    pub fn tracking(&self) -> Vec<TrackingState> {
        // A frame is as good as its worst arm.
        self.arms
            .iter()
            .map(|arms| {
                arms.iter()
                    .map(|a| a.tracking)
                    .max_by_key(|t| t.code())
                    .unwrap_or(TrackingState::Ok)
            })
            .collect()
    }
}

/// Resamples arm and joint tracks onto `clock`.
pub(crate) fn resample_tracks(
    path: &Path,
    arms: &[ArmTrack],
    joints: Option<&JointTrack>,
    clock: FrameClock,
    max_gap_s: f64,
) -> Result<FrameTable> {
    let transform = |e| IngestError::transform(path, e);
    let mut per_arm = Vec::with_capacity(arms.len());
    for arm in arms {
        let poses = resample_poses(&arm.poses, &clock, max_gap_s).map_err(transform)?;
        let widths = if arm.gripper.is_empty() {
            vec![0.0; clock.frames]
        } else {
            resample_linear("gripper width", &arm.gripper_times, &arm.gripper, &clock).map_err(transform)?
        };
        let states = poses
            .into_iter()
            .zip(widths)
            .map(|(p, w)| Ok(ArmState::new(p.pose, w as f32, p.tracking)?))
            .collect::<Result<Vec<_>>>()?;
        per_arm.push(states);
    }
    // Every arm was resampled onto the same clock: one state per arm per frame.
    let arms_per_frame = (0..clock.frames)
        .map(|k| per_arm.iter().filter_map(|a| a.get(k).cloned()).collect())
        .collect();
    let joints = match joints {
        Some(track) if !track.times.is_empty() => {
            let mut columns = Vec::with_capacity(track.names.len());
            for j in 0..track.names.len() {
                let values: Vec<f64> = track
                    .values
                    .iter()
                    .map(|row| row.get(j).copied().unwrap_or(f64::NAN))
                    .collect();
                columns.push(resample_linear("joint positions", &track.times, &values, &clock).map_err(transform)?);
            }
            Some(
                (0..clock.frames)
                    .map(|k| {
                        columns
                            .iter()
                            .map(|c| c.get(k).copied().unwrap_or(f64::NAN) as f32)
                            .collect()
                    })
                    .collect(),
            )
        }
        _ => None,
    };
    // Wrenches are stored only when every arm has them (one per arm per frame).
    let mut wrench = vec![Vec::new(); clock.frames];
    if !arms.is_empty() && arms.iter().all(|a| !a.wrench.is_empty()) {
        for arm in arms {
            let mut columns = Vec::with_capacity(6);
            for axis in 0..6 {
                let values: Vec<f64> = arm
                    .wrench
                    .iter()
                    .map(|w| w.get(axis).copied().unwrap_or(f64::NAN))
                    .collect();
                columns.push(resample_linear("wrench", &arm.wrench_times, &values, &clock).map_err(transform)?);
            }
            for (k, frame) in wrench.iter_mut().enumerate() {
                frame.push(std::array::from_fn(|axis| {
                    columns.get(axis).and_then(|c| c.get(k)).copied().unwrap_or(f64::NAN) as f32
                }));
            }
        }
    }
    Ok(FrameTable {
        clock,
        arms: arms_per_frame,
        joints,
        force_fields: vec![Vec::new(); clock.frames],
        wrench,
    })
}

/// What every episode of a source shares.
#[derive(Debug, Clone)]
pub struct EpisodeMeta {
    /// The system that recorded it.
    pub system: CollectionSystem,
    /// Task label.
    pub task: String,
    /// Who demonstrated, where recorded.
    pub operator: Option<String>,
    /// Whether the attempt succeeded, where recorded.
    pub success: Option<bool>,
    /// Names of the joint positions.
    pub joint_names: Vec<String>,
    /// Names of the force sensors.
    pub force_sensors: Vec<String>,
    /// Image streams.
    pub media_streams: Vec<StreamName>,
}

/// Applies the gap policy to a frame table.
pub(crate) fn segments(table: &FrameTable, config: &IngestConfig) -> Vec<Segment> {
    apply_gap_policy(
        &table.tracking(),
        table.clock.fps,
        config.max_gap_s,
        config.min_frames,
        config.gap_policy,
    )
}

/// Writes the frame rows of one segment as episode `id` and returns its episode row (the
/// caller writes media for the same frames, then hands the row to the sink).
pub(crate) fn write_segment_frames(
    sink: &mut dyn EpisodeSink,
    source: &SourceInfo,
    id: &EpisodeId,
    table: &FrameTable,
    segment: &Segment,
    meta: &EpisodeMeta,
) -> Result<EpisodeRecord> {
    let frames = segment.frames.len();
    if frames == 0 {
        return Err(IngestError::EmptyEpisode {
            path: source.root.clone(),
            episode: id.to_string(),
        });
    }
    let start = table.clock.time(segment.frames.start);
    let outside = |frame: usize| {
        IngestError::format(
            &source.root,
            format!("episode {id}"),
            format!("frame {frame} is outside the {} frames of the table", table.arms.len()),
        )
    };
    let rows: Vec<FrameRecord> = segment
        .frames
        .clone()
        .enumerate()
        .map(|(k, frame)| {
            Ok(FrameRecord {
                episode: id.clone(),
                index: FrameIndex(k as u32),
                timestamp_s: table.clock.time(frame) - start,
                arms: table.arms.get(frame).ok_or_else(|| outside(frame))?.clone(),
                joint_positions: match &table.joints {
                    Some(j) => Some(j.get(frame).ok_or_else(|| outside(frame))?.clone()),
                    None => None,
                },
                force_fields: table.force_fields.get(frame).ok_or_else(|| outside(frame))?.clone(),
                wrench: table.wrench.get(frame).ok_or_else(|| outside(frame))?.clone(),
                recorded_state: None,
                recorded_action: None,
            })
        })
        .collect::<Result<_>>()?;
    for chunk in rows.chunks(1024) {
        sink.frames(chunk)?;
    }
    Ok(EpisodeRecord {
        id: id.clone(),
        system: meta.system,
        task: meta.task.clone(),
        operator: meta.operator.clone(),
        source_sha256: source.sha256.clone(),
        source_name: source.name.clone(),
        fps: table.clock.fps,
        frame_count: frames as u32,
        duration_s: frames as f64 / table.clock.fps,
        arms: table.arms.first().map_or(0, |a| a.len() as u8),
        valid: segment.valid,
        invalid_reason: segment.reason.clone(),
        success: meta.success,
        joint_names: meta.joint_names.clone(),
        force_sensors: meta.force_sensors.clone(),
        media_streams: meta.media_streams.clone(),
        quality: None,
        joint_quality: None,
        robot_type: None,
        recorded_state_names: None,
        recorded_action_names: None,
        tags: Vec::new(),
    })
}
