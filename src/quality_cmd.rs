//! `touchline quality`: per-episode metrics written back to the episodes table as a new
//! version, and the per-system/task comparison table.

use anyhow::Context as _;
use std::process::ExitCode;

use touchline_analytics::{GroupBy, GroupQuality, aggregate};
use touchline_store::nalgebra::Vector3;
use touchline_store::{CommitOutcome, EpisodeRecord, Store, TableName};
use touchline_transforms::{
    LossEvidence, QualityConfig, dtw_trajectory, episode_quality, has_poses, infer_tracking_loss, par_map,
};

use crate::Context;

/// Manifest attachment naming the definitions the stored metrics were computed with.
const ATTACHMENT: &str = "quality";
/// Bumped whenever a metric's definition changes (2: SPARC on the frame-to-frame speed; 3: one
/// analysis rate for every system, SPARC exactly as the reference code, tracking loss inferred
/// where the source has no flag), so that metrics stored under an older definition are
/// recomputed instead of mixed with new ones.
pub const METRICS_VERSION: u64 = 3;

/// Computes missing metrics of `version` (latest: and commits them), returns the episodes
/// with metrics, their DTW trajectories and the version they belong to.
pub async fn compute(
    store: &Store,
    version: Option<u64>,
    config: &QualityConfig,
) -> anyhow::Result<(u64, Vec<EpisodeRecord>, Vec<Vec<Vector3<f64>>>)> {
    let snapshot = store.snapshot(version).await?;
    let mut episodes = snapshot.episodes().await?;
    let stored_definitions = snapshot
        .manifest()
        .attachments
        .get(ATTACHMENT)
        .and_then(|a| a.get("metrics_version"))
        .and_then(serde_json::Value::as_u64);
    if stored_definitions != Some(METRICS_VERSION) {
        for episode in &mut episodes {
            episode.quality = None;
        }
    }
    // Poses only (no force fields or joints are decoded); the metrics then run on every core.
    let mut tracks = Vec::with_capacity(episodes.len());
    for episode in &episodes {
        let mut track = snapshot.arm_tracks(&episode.id).await?;
        if LossEvidence::of(episode.system, &episode.source_name) == LossEvidence::Inferred {
            infer_tracking_loss(&mut track, episode.fps, config);
        }
        tracks.push(track);
    }
    let jobs: Vec<(usize, &Vec<Vec<touchline_store::ArmState>>)> = tracks.iter().enumerate().collect();
    let results = par_map(&jobs, |&(k, track)| {
        // Episodes recorded in joint space only have no end-effector path: their metrics are
        // not available (null), rather than computed on invented poses.
        let posed = has_poses(track);
        let trajectory = if posed {
            dtw_trajectory(track, config.dtw_points)
        } else {
            Vec::new()
        };
        let quality = match episodes[k].quality {
            Some(_) => None,
            None if !posed => None,
            None => Some(episode_quality(track, episodes[k].fps, config)),
        };
        (trajectory, quality)
    });
    let mut trajectories = Vec::with_capacity(episodes.len());
    let mut computed = 0;
    for (episode, (trajectory, quality)) in episodes.iter_mut().zip(results) {
        trajectories.push(trajectory);
        if let Some(quality) = quality {
            episode.quality = Some(quality.with_context(|| format!("episode {}", episode.id))?);
            computed += 1;
        }
    }
    let mut at = snapshot.version();
    if computed > 0 && version.is_none() {
        let mut txn = store.begin().await?;
        if txn.base_version() == snapshot.version() {
            txn.replace_table(&TableName::Episodes);
            txn.write_episodes(&episodes).await?;
            txn.attach(ATTACHMENT, serde_json::json!({ "metrics_version": METRICS_VERSION }));
            if let CommitOutcome::Committed { version } =
                txn.commit(format!("quality metrics for {computed} episodes")).await?
            {
                at = version;
            }
        }
    }
    Ok((at, episodes, trajectories))
}

fn percent(v: f64) -> String {
    if v.is_nan() {
        "-".into()
    } else {
        format!("{:.1}", 100.0 * v)
    }
}

fn number(v: f64, digits: usize) -> String {
    if v.is_nan() {
        "-".into()
    } else {
        format!("{v:.digits$}")
    }
}

pub fn print_table(rows: &[GroupQuality]) {
    println!(
        "{:<10} {:<14} {:>8} {:>5} {:>6} {:>7} {:>8} {:>6} {:>7} {:>6} {:>8} {:>8} {:>8} {:>7} {:>6} {:>7} {:>7}",
        "system",
        "task",
        "attempts",
        "valid",
        "valid%",
        "minutes",
        "mean s",
        "lost%",
        "interp%",
        "gap s",
        "jumps/mn",
        "hampel/m",
        "jerk",
        "sparc",
        "idle%",
        "grip mm",
        "consist"
    );
    for r in rows {
        println!(
            "{:<10} {:<14} {:>8} {:>5} {:>6} {:>7.2} {:>8.1} {:>6} {:>7} {:>6.2} {:>8.1} {:>8.1} {:>8.0} {:>7} {:>6} {:>7} {:>7}",
            r.system.as_deref().unwrap_or("(all)"),
            r.task.as_deref().unwrap_or("(all)"),
            r.attempts,
            r.valid,
            percent(r.valid_rate),
            r.minutes,
            r.mean_duration_s,
            percent(r.lost_fraction),
            percent(r.interpolated_fraction),
            r.longest_gap_s,
            r.speed_outliers_per_min,
            r.hampel_outliers_per_min,
            r.jerk_rms,
            number(r.sparc, 2),
            percent(r.idle_fraction),
            number(r.gripper_noise_mm, 2),
            r.consistency.map_or("-".into(), |c| format!("{c:.3}")),
        );
    }
}

pub async fn run(context: &Context, by: GroupBy, version: Option<u64>) -> anyhow::Result<ExitCode> {
    let store = context.open_store()?;
    let config = QualityConfig::default();
    let (at, episodes, trajectories) = compute(&store, version, &config).await?;
    let rows = aggregate(&episodes, &trajectories, by)?;
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"version": at, "by": by, "groups": rows}))?
        );
    } else {
        println!("quality of version {at} ({} episodes)", episodes.len());
        print_table(&rows);
    }
    Ok(ExitCode::SUCCESS)
}
