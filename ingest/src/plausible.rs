//! Physical plausibility of what a reader produced, checked between every reader and the
//! store: positions within reach of a robot, frame rates a sensor can have, timestamps that
//! follow the frame rate, and motion a hand or an arm can make.

use std::path::Path;

use nalgebra::Vector3;
use touchline_store::{EpisodeRecord, FrameRecord, MediaRecord, StreamName};

use crate::config::Limits;
use crate::error::{IngestError, Result};
use crate::sink::EpisodeSink;

/// Wraps a sink: impossible values are refused with an error naming the episode, the field
/// and the value; motion past `max_speed_m_s` / `max_accel_m_s2` marks the episode invalid
/// (its frames are kept, flagged, for inspection).
pub(crate) struct Plausible<'a> {
    inner: &'a mut dyn EpisodeSink,
    path: &'a Path,
    limits: &'a Limits,
    current: Motion,
}

/// An arm's last position and, from the frame before it, velocity.
type Kinematics = (Vector3<f64>, Option<Vector3<f64>>);

/// What is known of the current episode's frames.
#[derive(Default)]
struct Motion {
    frames: u64,
    first_time: Option<f64>,
    last_time: f64,
    /// Per arm: last position and velocity.
    last: Vec<Option<Kinematics>>,
    too_fast: u64,
    fastest: Option<(u32, f64)>,
    too_sudden: u64,
    sharpest: Option<(u32, f64)>,
}

impl<'a> Plausible<'a> {
    pub(crate) fn new(inner: &'a mut dyn EpisodeSink, path: &'a Path, limits: &'a Limits) -> Self {
        Plausible {
            inner,
            path,
            limits,
            current: Motion::default(),
        }
    }

    fn implausible(&self, episode: String, field: &str, value: String, expected: String) -> IngestError {
        IngestError::Implausible {
            path: self.path.to_owned(),
            episode,
            field: field.to_owned(),
            value,
            expected,
        }
    }

    fn check_frame(&mut self, row: &FrameRecord) -> Result<()> {
        let episode = || format!("{} frame {}", row.episode, row.index.0);
        if !row.timestamp_s.is_finite() {
            return Err(self.implausible(
                episode(),
                "timestamp",
                row.timestamp_s.to_string(),
                "a finite time".into(),
            ));
        }
        let motion = &mut self.current;
        let dt = row.timestamp_s - motion.last_time;
        motion.first_time.get_or_insert(row.timestamp_s);
        motion.frames += 1;
        motion.last.resize(row.arms.len(), None);
        let radius = self.limits.workspace_radius_m;
        for (arm, (state, last)) in row.arms.iter().zip(motion.last.iter_mut()).enumerate() {
            let Some(pose) = &state.base_from_ee else { continue };
            let position = pose.translation.vector;
            if position.norm() > radius {
                return Err(IngestError::Implausible {
                    path: self.path.to_owned(),
                    episode: format!("{} arm {arm}", episode()),
                    field: "position".into(),
                    value: format!("[{:.4e}, {:.4e}, {:.4e}] m", position.x, position.y, position.z),
                    expected: format!("within {radius} m of the robot base (ingest.limits.workspace_radius_m)"),
                });
            }
            let velocity = match *last {
                Some((before, _)) if dt > 0.0 => Some((position - before) / dt),
                _ => None,
            };
            if let (Some(v), Some((_, Some(v_before)))) = (velocity, *last) {
                let accel = (v - v_before).norm() / dt;
                if accel > self.limits.max_accel_m_s2 {
                    motion.too_sudden += 1;
                    if motion.sharpest.is_none_or(|(_, a)| accel > a) {
                        motion.sharpest = Some((row.index.0, accel));
                    }
                }
            }
            if let Some(v) = velocity {
                let speed = v.norm();
                if speed > self.limits.max_speed_m_s {
                    motion.too_fast += 1;
                    if motion.fastest.is_none_or(|(_, s)| speed > s) {
                        motion.fastest = Some((row.index.0, speed));
                    }
                }
            }
            *last = Some((position, velocity));
        }
        motion.last_time = row.timestamp_s;
        Ok(())
    }

    fn check_episode(&self, record: &mut EpisodeRecord) -> Result<()> {
        let id = record.id.to_string();
        let fps = record.fps;
        if !(fps.is_finite() && fps > 0.0 && fps <= self.limits.max_fps) {
            return Err(self.implausible(
                id,
                "fps",
                fps.to_string(),
                format!(
                    "a frame rate in (0, {}] Hz (ingest.limits.max_fps)",
                    self.limits.max_fps
                ),
            ));
        }
        let motion = &self.current;
        if let (Some(first), true) = (motion.first_time, motion.frames >= 2) {
            let span = motion.last_time - first;
            let expected = (motion.frames - 1) as f64 / fps;
            // Two frame periods or a tenth of the span: jitter and a dropped frame pass, a
            // frame rate off by a factor does not.
            if (span - expected).abs() > (2.0 / fps).max(0.1 * expected) {
                return Err(self.implausible(
                    id,
                    "timestamps",
                    format!("{span:.6} s from the first of {} frames to the last", motion.frames),
                    format!(
                        "about {expected:.6} s at the recorded {fps} fps (the frame rate and the timestamps disagree)"
                    ),
                ));
            }
        }
        let mut reasons = Vec::new();
        if let Some((frame, speed)) = motion.fastest {
            reasons.push(format!(
                "{} frames move faster than {} m/s (ingest.limits.max_speed_m_s), up to {speed:.3e} m/s at frame {frame}",
                motion.too_fast, self.limits.max_speed_m_s
            ));
        }
        if let Some((frame, accel)) = motion.sharpest {
            reasons.push(format!(
                "{} frames accelerate faster than {} m/s² (ingest.limits.max_accel_m_s2), up to {accel:.3e} m/s² at frame {frame}",
                motion.too_sudden, self.limits.max_accel_m_s2
            ));
        }
        if !reasons.is_empty() {
            record.valid = false;
            let outliers = reasons.join("; ");
            record.invalid_reason = Some(match record.invalid_reason.take() {
                Some(before) => format!("{before}; {outliers}"),
                None => outliers,
            });
        }
        Ok(())
    }
}

impl EpisodeSink for Plausible<'_> {
    fn frames(&mut self, rows: &[FrameRecord]) -> Result<()> {
        for row in rows {
            self.check_frame(row)?;
        }
        self.inner.frames(rows)
    }

    fn media(&mut self, stream: &StreamName, rows: &[MediaRecord]) -> Result<()> {
        self.inner.media(stream, rows)
    }

    fn video(&mut self, stream: &StreamName, rows: &[touchline_store::VideoSampleRecord]) -> Result<()> {
        self.inner.video(stream, rows)
    }

    fn episode(&mut self, mut record: EpisodeRecord) -> Result<()> {
        self.check_episode(&mut record)?;
        self.current = Motion::default();
        self.inner.episode(record)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::indexing_slicing)]

    use super::*;
    use crate::sink::MemorySink;
    use touchline_store::{ArmState, CollectionSystem, EpisodeId, FrameIndex, TrackingState};

    fn frame(k: u32, t: f64, x: f64) -> FrameRecord {
        FrameRecord {
            episode: EpisodeId::new("tacumi-000000000000-000").unwrap(),
            index: FrameIndex(k),
            timestamp_s: t,
            arms: vec![ArmState::from_parts([x, 0.0, 0.3], [0.0, 0.0, 0.0, 1.0], 0.05, TrackingState::Ok).unwrap()],
            joint_positions: None,
            force_fields: Vec::new(),
            wrench: Vec::new(),
            recorded_state: None,
            recorded_action: None,
        }
    }

    fn episode(frames: u32, fps: f64) -> EpisodeRecord {
        EpisodeRecord {
            id: EpisodeId::new("tacumi-000000000000-000").unwrap(),
            system: CollectionSystem::TacUmi,
            task: "t".into(),
            operator: None,
            source_sha256: "0".repeat(64),
            source_name: "s".into(),
            fps,
            frame_count: frames,
            duration_s: f64::from(frames) / fps,
            arms: 1,
            valid: true,
            invalid_reason: None,
            success: None,
            joint_names: Vec::new(),
            force_sensors: Vec::new(),
            media_streams: Vec::new(),
            quality: None,
            joint_quality: None,
            robot_type: None,
            recorded_state_names: None,
            recorded_action_names: None,
            tags: Vec::new(),
        }
    }

    /// Feeds one episode of `xs` (m) at `fps` through the checks.
    fn run(xs: &[f64], fps: f64, stamp_fps: f64) -> (Result<()>, MemorySink) {
        let mut memory = MemorySink::default();
        let limits = Limits::default();
        let path = Path::new("rec");
        let outcome = {
            let mut sink = Plausible::new(&mut memory, path, &limits);
            let rows: Vec<_> = xs
                .iter()
                .enumerate()
                .map(|(k, &x)| frame(k as u32, k as f64 / stamp_fps, x))
                .collect();
            sink.frames(&rows)
                .and_then(|()| sink.episode(episode(xs.len() as u32, fps)))
        };
        (outcome, memory)
    }

    #[test]
    fn smooth_motion_passes_unchanged() {
        let xs: Vec<f64> = (0..60).map(|k| 0.4 + 0.01 * f64::from(k)).collect(); // 0.3 m/s
        let (outcome, memory) = run(&xs, 30.0, 30.0);
        outcome.unwrap();
        assert!(memory.episodes[0].valid);
        assert_eq!(memory.frames.len(), 60);
    }

    #[test]
    fn a_jump_past_a_hands_speed_marks_the_episode_invalid_and_says_where() {
        // A step of 1 m between frames 11 and 12: 30 m/s.
        let xs: Vec<f64> = (0..30).map(|k| if k < 12 { 0.4 } else { 1.4 }).collect();
        let (outcome, memory) = run(&xs, 30.0, 30.0);
        outcome.unwrap();
        let stored = &memory.episodes[0];
        assert!(!stored.valid);
        let reason = stored.invalid_reason.as_deref().unwrap();
        assert!(reason.starts_with("1 frames move faster than 10 m/s"), "{reason}");
        assert!(reason.contains("3.000e1 m/s at frame 12"), "{reason}");
        assert!(reason.contains("accelerate faster than 500 m/s²"), "{reason}");
    }

    #[test]
    fn positions_out_of_reach_are_refused_naming_the_frame() {
        let mut xs = vec![0.4; 10];
        xs[7] = 11.0;
        let (outcome, memory) = run(&xs, 30.0, 30.0);
        let err = outcome.unwrap_err();
        assert_eq!(
            err.to_string(),
            "rec: episode tacumi-000000000000-000 frame 7 arm 0: position = [1.1000e1, 0.0000e0, 3.0000e-1] m: within 10 m of the robot base (ingest.limits.workspace_radius_m)"
        );
        assert!(memory.frames.is_empty(), "nothing passed on from the refused batch");
    }

    #[test]
    fn a_frame_rate_the_timestamps_do_not_follow_is_refused() {
        let xs = vec![0.4; 31];
        // 30 frames recorded at 30 Hz but called 60 Hz.
        let err = run(&xs, 60.0, 30.0).0.unwrap_err();
        assert!(
            matches!(err, IngestError::Implausible { ref field, .. } if field == "timestamps"),
            "{err}"
        );
        // One dropped-frame's worth of jitter passes.
        run(&xs, 30.0, 29.5).0.unwrap();
        for fps in [0.0, -30.0, 1e308, f64::NAN] {
            let err = run(&xs, fps, 30.0).0.unwrap_err();
            assert!(
                matches!(err, IngestError::Implausible { ref field, .. } if field == "fps"),
                "{fps}: {err}"
            );
        }
    }
}
