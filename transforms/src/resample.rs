//! Resampling multi-rate streams onto an episode's frame clock, keeping track of which frames
//! were measured, interpolated or lost.

use std::ops::Range;

use nalgebra::{Isometry3, Translation3};
use serde::{Deserialize, Serialize};
use touchline_store::TrackingState;

use crate::error::{Result, TransformError};

/// Frame `k` of an episode is at `start_s + k / fps`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameClock {
    /// Time of frame 0 (s).
    pub start_s: f64,
    /// Frames per second.
    pub fps: f64,
    /// Frames on the clock.
    pub frames: usize,
}

impl FrameClock {
    /// The frames from `start_s` up to and including `end_s`.
    pub fn covering(start_s: f64, end_s: f64, fps: f64) -> Result<Self> {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(TransformError::InvalidInput {
                field: "fps",
                expected: "a positive frame rate".into(),
                got: fps.to_string(),
            });
        }
        if !(start_s.is_finite() && end_s.is_finite() && end_s >= start_s) {
            return Err(TransformError::InvalidInput {
                field: "timestamps",
                expected: "a finite time span".into(),
                got: format!("{start_s} .. {end_s}"),
            });
        }
        // A small tolerance so that a last sample at exactly k/fps is not lost to rounding.
        let frames = ((end_s - start_s) * fps + 1e-6).floor() as usize + 1;
        Ok(FrameClock { start_s, fps, frames })
    }

    /// Time of `frame` (s).
    pub fn time(&self, frame: usize) -> f64 {
        self.start_s + frame as f64 / self.fps
    }

    /// Time between frames (s).
    pub fn period(&self) -> f64 {
        1.0 / self.fps
    }
}

/// One pose reading of a tracker. `measured == false` marks readings the tracker itself
/// flagged (SLAM `is_lost`): they are kept in the record but never used as anchors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Time of the reading (s).
    pub time_s: f64,
    /// The pose read.
    pub pose: Isometry3<f64>,
    /// Whether the tracker measured it (false: flagged lost).
    pub measured: bool,
}

/// A pose on the frame clock with how it was obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResampledPose {
    /// The pose at the frame time.
    pub pose: Isometry3<f64>,
    /// Measured at the frame, interpolated between readings, or lost.
    pub tracking: TrackingState,
}

/// A sample this close to a frame time is that frame's measurement: recorders print times
/// to microseconds, so a 60 Hz sample at 1.166667 s is the 30 Hz frame at 7/6 s.
const ON_SAMPLE_S: f64 = 1e-6;

/// Checks that times strictly increase and are finite.
pub fn check_monotonic(field: &'static str, times: impl IntoIterator<Item = f64>) -> Result<()> {
    let mut previous = f64::NEG_INFINITY;
    for (index, time_s) in times.into_iter().enumerate() {
        if !time_s.is_finite() {
            return Err(TransformError::InvalidInput {
                field,
                expected: "finite timestamps".into(),
                got: format!("{time_s} at sample {index}"),
            });
        }
        if time_s <= previous {
            return Err(TransformError::NonMonotonic {
                field,
                index,
                time_s,
                previous_s: previous,
            });
        }
        previous = time_s;
    }
    Ok(())
}

fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, alpha: f64) -> Isometry3<f64> {
    let translation = a.translation.vector.lerp(&b.translation.vector, alpha);
    // slerp; antipodal quaternions (no unique path) fall back to the nearer endpoint.
    let rotation = a
        .rotation
        .try_slerp(&b.rotation, alpha, 1e-9)
        .unwrap_or(if alpha < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// Resamples poses onto `clock`: linear in position, slerp in rotation.
///
/// A frame is `Ok` when a measured sample lies within half a frame period and the samples
/// around it are at most `max_gap_s` apart, `Interpolated` when it falls between measured
/// samples at most `max_gap_s` apart, and `Lost` otherwise (inside a longer gap, or outside
/// the measured span); lost frames still get the interpolated or nearest pose.
pub fn resample_poses(samples: &[PoseSample], clock: &FrameClock, max_gap_s: f64) -> Result<Vec<ResampledPose>> {
    check_monotonic("pose timestamps", samples.iter().map(|s| s.time_s))?;
    let anchors: Vec<&PoseSample> = samples.iter().filter(|s| s.measured).collect();
    let (Some(first), Some(last)) = (anchors.first(), anchors.last()) else {
        return Err(TransformError::InvalidInput {
            field: "poses",
            expected: "at least one measured pose".into(),
            got: format!("{} samples, none measured", samples.len()),
        });
    };
    let half_period = clock.period() / 2.0 + 1e-9;
    let mut out = Vec::with_capacity(clock.frames);
    let mut next = 0usize; // first anchor with time >= t
    for frame in 0..clock.frames {
        let t = clock.time(frame);
        while anchors.get(next).is_some_and(|a| a.time_s < t - ON_SAMPLE_S) {
            next += 1;
        }
        let before = next.checked_sub(1).and_then(|i| anchors.get(i).copied());
        let after = anchors.get(next).copied();
        let resampled = match (before, after) {
            (_, Some(b)) if (b.time_s - t).abs() <= ON_SAMPLE_S => ResampledPose {
                pose: b.pose,
                tracking: TrackingState::Ok,
            },
            (Some(a), Some(b)) => {
                let gap = b.time_s - a.time_s;
                let alpha = (t - a.time_s) / gap;
                let nearest = (t - a.time_s).min(b.time_s - t);
                let tracking = if gap > max_gap_s {
                    TrackingState::Lost
                } else if nearest <= half_period {
                    TrackingState::Ok
                } else {
                    TrackingState::Interpolated
                };
                ResampledPose {
                    pose: interpolate(&a.pose, &b.pose, alpha),
                    tracking,
                }
            }
            (None, _) => ResampledPose {
                pose: first.pose,
                tracking: if first.time_s - t <= half_period {
                    TrackingState::Ok
                } else {
                    TrackingState::Lost
                },
            },
            (Some(_), None) => ResampledPose {
                pose: last.pose,
                tracking: if t - last.time_s <= half_period {
                    TrackingState::Ok
                } else {
                    TrackingState::Lost
                },
            },
        };
        out.push(resampled);
    }
    Ok(out)
}

/// Linear resampling of a scalar stream (gripper width, joint position), clamped at the ends.
pub fn resample_linear(field: &'static str, times: &[f64], values: &[f64], clock: &FrameClock) -> Result<Vec<f64>> {
    if times.len() != values.len() || times.is_empty() {
        return Err(TransformError::InvalidInput {
            field,
            expected: "as many values as timestamps, at least one".into(),
            got: format!("{} timestamps, {} values", times.len(), values.len()),
        });
    }
    check_monotonic(field, times.iter().copied())?;
    // Both have the same length (checked above); brackets index into them.
    let at = |i: usize| {
        (
            times.get(i).copied().unwrap_or(f64::NAN),
            values.get(i).copied().unwrap_or(f64::NAN),
        )
    };
    Ok(bracketed(times, clock)
        .map(|(t, bracket)| match bracket {
            Bracket::Between(a, b) => {
                let ((ta, va), (tb, vb)) = (at(a), at(b));
                let alpha = if tb > ta { (t - ta) / (tb - ta) } else { 0.0 };
                va + (vb - va) * alpha
            }
            Bracket::Before => at(0).1,
            Bracket::After(a) => at(a).1,
        })
        .collect())
}

/// Where a frame time falls among sorted sample times.
enum Bracket {
    Before,
    Between(usize, usize),
    After(usize),
}

/// Each frame time of `clock` with the samples around it (one forward pass).
fn bracketed<'a>(times: &'a [f64], clock: &FrameClock) -> impl Iterator<Item = (f64, Bracket)> + 'a {
    let clock = *clock;
    let mut next = 0usize;
    (0..clock.frames).map(move |frame| {
        let t = clock.time(frame);
        while times.get(next).is_some_and(|&x| x < t) {
            next += 1;
        }
        let bracket = match (next.checked_sub(1), next < times.len()) {
            (Some(a), true) => Bracket::Between(a, next),
            (None, _) => Bracket::Before,
            (Some(a), false) => Bracket::After(a),
        };
        (t, bracket)
    })
}

/// For each frame, the index of the sample nearest in time (media streams: an image is
/// never blended, it is picked).
pub fn nearest_indices(field: &'static str, times: &[f64], clock: &FrameClock) -> Result<Vec<usize>> {
    if times.is_empty() {
        return Err(TransformError::InvalidInput {
            field,
            expected: "at least one sample".into(),
            got: "none".into(),
        });
    }
    check_monotonic(field, times.iter().copied())?;
    Ok(bracketed(times, clock)
        .map(|(t, bracket)| match bracket {
            // On a tie the earlier sample: never a frame from the future.
            Bracket::Between(a, b) => {
                let time = |i: usize| times.get(i).copied().unwrap_or(f64::NAN);
                if t - time(a) <= time(b) - t { a } else { b }
            }
            Bracket::Before => 0,
            Bracket::After(a) => a,
        })
        .collect())
}

/// What to do with an episode whose tracking is lost for longer than the limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GapPolicy {
    /// Cut the episode at each long gap; the lost frames are dropped, each side becomes an episode.
    Split,
    /// Keep the episode whole and mark it invalid, with the gap as the reason.
    #[default]
    Invalidate,
}

/// One piece of an episode after gap handling.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Frames of the clock it covers.
    pub frames: Range<usize>,
    /// Whether it is valid data.
    pub valid: bool,
    /// Why not, where invalid.
    pub reason: Option<String>,
}

/// Finds runs of lost frames longer than `max_gap_s` and applies `policy`. Segments shorter
/// than `min_frames` (after a split) are dropped, as UMI drops pieces under 24 frames.
pub fn apply_gap_policy(
    tracking: &[TrackingState],
    fps: f64,
    max_gap_s: f64,
    min_frames: usize,
    policy: GapPolicy,
) -> Vec<Segment> {
    let mut long_gaps: Vec<Range<usize>> = Vec::new();
    let mut k = 0;
    while k < tracking.len() {
        if tracking.get(k) == Some(&TrackingState::Lost) {
            let start = k;
            while tracking.get(k) == Some(&TrackingState::Lost) {
                k += 1;
            }
            if (k - start) as f64 / fps > max_gap_s {
                long_gaps.push(start..k);
            }
        } else {
            k += 1;
        }
    }
    if long_gaps.is_empty() {
        return vec![Segment {
            frames: 0..tracking.len(),
            valid: tracking.len() >= min_frames.max(1),
            reason: (tracking.len() < min_frames.max(1)).then(|| format!("only {} frames", tracking.len())),
        }];
    }
    match policy {
        GapPolicy::Invalidate => {
            let longest = long_gaps.iter().map(|g| g.len()).max().unwrap_or(0);
            vec![Segment {
                frames: 0..tracking.len(),
                valid: false,
                reason: Some(format!(
                    "tracking lost for {:.2} s (limit {max_gap_s} s) in {} gap(s)",
                    longest as f64 / fps,
                    long_gaps.len()
                )),
            }]
        }
        GapPolicy::Split => {
            let mut segments = Vec::new();
            let mut start = 0;
            for gap in long_gaps
                .iter()
                .chain(std::iter::once(&(tracking.len()..tracking.len())))
            {
                if gap.start - start >= min_frames.max(1) {
                    segments.push(Segment {
                        frames: start..gap.start,
                        valid: true,
                        reason: None,
                    });
                }
                start = gap.end;
            }
            segments
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn sample(t: f64, x: f64, yaw: f64) -> PoseSample {
        PoseSample {
            time_s: t,
            pose: Isometry3::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            ),
            measured: true,
        }
    }

    #[test]
    fn positions_lerp_rotations_slerp_and_states_are_recorded() {
        // 10 Hz samples with a 0.5 s hole, resampled to 20 Hz.
        let mut samples: Vec<PoseSample> = (0..=5)
            .map(|k| sample(k as f64 * 0.1, k as f64, 0.1 * k as f64))
            .collect();
        samples.push(sample(1.0, 10.0, 1.0));
        let clock = FrameClock::covering(0.0, 1.0, 20.0).unwrap();
        assert_eq!(clock.frames, 21);
        let out = resample_poses(&samples, &clock, 0.2).unwrap();
        assert!((out[1].pose.translation.x - 0.5).abs() < 1e-12);
        assert!((out[1].pose.rotation.angle() - 0.05).abs() < 1e-12, "slerp halfway");
        assert_eq!(out[0].tracking, TrackingState::Ok);
        assert_eq!(
            out[1].tracking,
            TrackingState::Interpolated,
            "halfway between 10 Hz samples"
        );
        assert_eq!(out[2].tracking, TrackingState::Ok, "on a sample");
        assert_eq!(out[14].tracking, TrackingState::Lost, "inside the 0.5 s hole");
        assert!((out[14].pose.translation.x - (5.0 + 5.0 * 0.4)).abs() < 1e-9);
        assert_eq!(out[20].tracking, TrackingState::Ok);
    }

    #[test]
    fn short_gaps_are_interpolated_and_unmeasured_samples_are_not_anchors() {
        let mut samples: Vec<PoseSample> = (0..10).map(|k| sample(k as f64 / 30.0, k as f64, 0.0)).collect();
        samples[4].measured = false;
        samples[4].pose = Isometry3::identity(); // garbage from a lost tracker
        let clock = FrameClock::covering(0.0, 9.0 / 30.0, 30.0).unwrap();
        let out = resample_poses(&samples, &clock, 0.1).unwrap();
        assert_eq!(out[4].tracking, TrackingState::Interpolated);
        assert!(
            (out[4].pose.translation.x - 4.0).abs() < 1e-9,
            "filled from neighbours, not the garbage"
        );
        assert_eq!(out.iter().filter(|p| p.tracking == TrackingState::Ok).count(), 9);
    }

    #[test]
    fn non_monotonic_and_unmeasured_inputs_are_errors() {
        let samples = vec![sample(0.0, 0.0, 0.0), sample(0.2, 0.0, 0.0), sample(0.1, 0.0, 0.0)];
        let clock = FrameClock::covering(0.0, 0.2, 30.0).unwrap();
        match resample_poses(&samples, &clock, 1.0) {
            Err(TransformError::NonMonotonic { index: 2, .. }) => {}
            other => panic!("{other:?}"),
        }
        let mut lost = vec![sample(0.0, 0.0, 0.0)];
        lost[0].measured = false;
        assert!(matches!(
            resample_poses(&lost, &clock, 1.0),
            Err(TransformError::InvalidInput { field: "poses", .. })
        ));
        assert!(FrameClock::covering(0.0, 1.0, 0.0).is_err());
    }

    #[test]
    fn scalars_and_nearest_indices() {
        let clock = FrameClock::covering(0.0, 1.0, 4.0).unwrap();
        let widths = resample_linear("gripper", &[0.0, 1.0], &[0.0, 0.08], &clock).unwrap();
        assert!((widths[2] - 0.04).abs() < 1e-12);
        let picks = nearest_indices("camera", &[0.0, 0.3, 0.9], &clock).unwrap();
        assert_eq!(picks, vec![0, 1, 1, 2, 2]);
    }

    #[test]
    fn long_gaps_split_or_invalidate() {
        use TrackingState::{Lost, Ok};
        let mut tracking = vec![Ok; 100];
        for t in &mut tracking[40..60] {
            *t = Lost;
        }
        let split = apply_gap_policy(&tracking, 30.0, 0.5, 24, GapPolicy::Split);
        assert_eq!(
            split.iter().map(|s| s.frames.clone()).collect::<Vec<_>>(),
            vec![0..40, 60..100]
        );
        let invalid = apply_gap_policy(&tracking, 30.0, 0.5, 24, GapPolicy::Invalidate);
        assert_eq!(invalid.len(), 1);
        assert!(!invalid[0].valid);
        assert!(invalid[0].reason.as_deref().unwrap_or("").contains("0.67 s"));
        // A short gap is no reason to act.
        let fine = apply_gap_policy(&tracking, 30.0, 1.0, 24, GapPolicy::Split);
        assert_eq!(
            fine,
            vec![Segment {
                frames: 0..100,
                valid: true,
                reason: None
            }]
        );
        // Pieces shorter than the minimum are dropped.
        let short = apply_gap_policy(&tracking[..70], 30.0, 0.5, 24, GapPolicy::Split);
        assert_eq!(short.iter().map(|s| s.frames.clone()).collect::<Vec<_>>(), vec![0..40]);
    }
}
