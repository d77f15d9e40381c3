//! Quality metrics over 1,000 episodes of 1,000 frames (goal: under 1 s):
//! `cargo bench --workspace --bench quality` (touchline-analytics).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a bench may fail loudly

use std::time::Instant;

use touchline_analytics::{GroupBy, aggregate};
use touchline_store::nalgebra::{Isometry3, Translation3, UnitQuaternion};
use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FrameIndex, FrameRecord, TrackingState, par_map_on,
};
use touchline_transforms::QualityRun;
use touchline_transforms::{QualityConfig, dtw_trajectory, episode_quality};

fn episode(e: usize) -> (EpisodeRecord, Vec<FrameRecord>) {
    let id = EpisodeId::new(format!("ep-{e}")).unwrap();
    let frames = (0..1000)
        .map(|k| {
            let t = k as f64 / 30.0;
            let wobble = ((k * 7919 + e * 31) % 1000) as f64 * 1e-6;
            let pose = Isometry3::from_parts(
                Translation3::new(
                    0.4 + 0.1 * (t * 0.5).sin() + wobble,
                    0.05 * (t * 0.3 + e as f64).cos(),
                    0.2 + wobble,
                ),
                UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1 * t),
            );
            FrameRecord {
                episode: id.clone(),
                index: FrameIndex(k as u32),
                timestamp_s: t,
                arms: vec![
                    ArmState::new(
                        pose,
                        0.05,
                        if k % 97 == 0 {
                            TrackingState::Interpolated
                        } else {
                            TrackingState::Ok
                        },
                    )
                    .unwrap(),
                ],
                joint_positions: None,
                force_fields: vec![],
                wrench: vec![],
                recorded_state: None,
                recorded_action: None,
            }
        })
        .collect();
    let record = EpisodeRecord {
        task: ["lock opening", "chip handover", "vase wiping"][(e / 3) % 3].into(),
        success: None,
        ..touchline_testkit::episode_record(id.as_str(), CollectionSystem::KNOWN[e % 3], 1000)
    };
    (record, frames)
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let data: Vec<(EpisodeRecord, Vec<Vec<ArmState>>)> = (0..1000)
        .map(|e| {
            let (record, frames) = episode(e);
            (record, frames.into_iter().map(|f| f.arms).collect())
        })
        .collect();
    let config = QualityConfig::default();
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    for threads in [1, cores] {
        for run in 0..3 {
            let started = Instant::now();
            let results = par_map_on(&data, threads, |(record, tracks)| {
                (
                    episode_quality(tracks, record.fps, &config).unwrap(),
                    dtw_trajectory(tracks, config.dtw_points),
                )
            });
            let mut episodes = Vec::with_capacity(data.len());
            let mut trajectories = Vec::with_capacity(data.len());
            for ((record, _), (quality, trajectory)) in data.iter().zip(results) {
                let mut record = record.clone();
                record.quality = Some(quality);
                episodes.push(record);
                trajectories.push(trajectory);
            }
            let per_episode = started.elapsed();
            // aggregate's DTW pairs use every core (par_map); per-episode metrics use `threads`.
            let quality = QualityRun {
                episodes,
                trajectories,
                ..QualityRun::default()
            };
            let rows = aggregate(&quality, GroupBy::SystemAndTask).unwrap();
            let total = started.elapsed();
            println!(
                "run {run}, per-episode metrics on {threads} thread(s): 1000 episodes x 1000 frames: per-episode {:.3} s, groups + DTW consistency {:.3} s, total {:.3} s ({} groups)",
                per_episode.as_secs_f64(),
                (total - per_episode).as_secs_f64(),
                total.as_secs_f64(),
                rows.len()
            );
        }
    }
}
