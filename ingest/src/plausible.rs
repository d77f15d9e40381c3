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

/// What is known of the current episode's frames.
#[derive(Default)]
struct Motion {
    frames: u64,
    first_time: Option<f64>,
    last_time: f64,
    /// Per arm: last position and velocity.
    last: Vec<Option<(Vector3<f64>, Option<Vector3<f64>>)>>,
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

    fn episode(&mut self, mut record: EpisodeRecord) -> Result<()> {
        self.check_episode(&mut record)?;
        self.current = Motion::default();
        self.inner.episode(record)
    }
}
