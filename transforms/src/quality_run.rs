//! The quality stage over a store: per-episode metrics computed where missing (or stored
//! under an older definition) and committed back into the episodes table as a new version.

use nalgebra::{DVector, Vector3};
use touchline_store::{ArmState, CommitOutcome, EpisodeRecord, Store, TableName};

use crate::error::Result;
use crate::quality::{
    QualityConfig, analysed_tracking, dtw_trajectory, episode_quality, has_poses, joint_dtw_trajectory, joint_quality,
};
use touchline_store::par_map;

/// Manifest attachment naming the definitions the stored metrics were computed with.
pub const QUALITY_ATTACHMENT: &str = "quality";

/// Bumped whenever a metric's definition changes (2: SPARC on the frame-to-frame speed; 3: one
/// analysis rate for every system, SPARC exactly as the reference code, tracking loss inferred
/// where the source has no flag; 4: joint-space metrics), so that metrics stored under an
/// older definition are recomputed instead of mixed with new ones.
pub const METRICS_VERSION: u64 = 4;

/// What [`quality_metrics`] reads and whether it commits.
#[derive(Debug, Clone, Default)]
pub struct QualityOptions {
    /// The version to read (`None`: the latest, whose missing metrics are committed; an older
    /// version is only read, its missing metrics computed in memory).
    pub version: Option<u64>,
    /// Metric definitions and thresholds.
    pub config: QualityConfig,
}

/// The episodes of a version with their metrics.
#[derive(Debug, Clone, Default)]
pub struct QualityRun {
    /// The version the metrics belong to (the new one where they were committed).
    pub version: u64,
    /// Every episode, with `quality` set where the episode has end-effector poses.
    pub episodes: Vec<EpisodeRecord>,
    /// Each episode's path resampled for DTW (empty for joint-space-only episodes).
    pub trajectories: Vec<Vec<Vector3<f64>>>,
    /// Each episode's joint-space path resampled for DTW (empty where no joints were recorded).
    pub joint_trajectories: Vec<Vec<DVector<f64>>>,
    /// Episodes whose metrics were computed now.
    pub computed: usize,
}

/// Computes the metrics `options.version` lacks (all of them where they were stored under
/// another [`METRICS_VERSION`]); for the latest version, commits them as a new version.
pub async fn quality_metrics(store: &Store, options: &QualityOptions) -> Result<QualityRun> {
    let curated = store.snapshot(options.version).await?;
    // The episodes table is rewritten whole with the metrics: read it as written (deleted
    // episodes and the values edits override included), so the rewrite keeps every row as
    // ingested; what the run reports is the curated view.
    let snapshot = curated.as_recorded();
    let mut episodes = snapshot.episodes().await?;
    let stored_definitions = snapshot
        .manifest()
        .attachments
        .get(QUALITY_ATTACHMENT)
        .and_then(|a| a.get("metrics_version"))
        .and_then(serde_json::Value::as_u64);
    if stored_definitions != Some(METRICS_VERSION) {
        for episode in &mut episodes {
            episode.quality = None;
            episode.joint_quality = None;
        }
    }
    // Poses, and joints where recorded (no force fields or images are decoded).
    let mut tracks = Vec::with_capacity(episodes.len());
    for episode in &episodes {
        let joints = if episode.joint_names.is_empty() {
            Vec::new()
        } else {
            snapshot.joint_tracks(&episode.id).await?
        };
        tracks.push(Track {
            arms: snapshot.arm_tracks(&episode.id).await?,
            joints,
        });
    }
    let config = options.config;
    // The metrics are CPU work on every core: off the async runtime's threads.
    let (episodes, trajectories, joint_trajectories, computed) =
        touchline_store::spawn_cpu("quality metrics", move || compute(episodes, tracks, &config)).await??;
    let mut version = snapshot.version();
    if computed > 0 && options.version.is_none() {
        let mut txn = store.begin().await?;
        // Metrics of another base would overwrite episodes committed meanwhile: leave them to
        // the next run.
        if txn.base_version() == snapshot.version() {
            txn.replace_table(&TableName::Episodes);
            txn.write_episodes(&episodes).await?;
            txn.attach(
                QUALITY_ATTACHMENT,
                serde_json::json!({ "metrics_version": METRICS_VERSION }),
            );
            if let CommitOutcome::Committed { version: v } =
                txn.commit(format!("quality metrics for {computed} episodes")).await?
            {
                version = v;
            }
        }
    }
    let (episodes, trajectories, joint_trajectories) =
        curated_view(&curated, episodes, trajectories, joint_trajectories);
    Ok(QualityRun {
        version,
        episodes,
        trajectories,
        joint_trajectories,
        computed,
    })
}

/// Episodes with their DTW trajectories, in step.
type RunRows = (Vec<EpisodeRecord>, Vec<Vec<Vector3<f64>>>, Vec<Vec<DVector<f64>>>);

/// The run's rows as the curated snapshot shows them: deleted episodes (and their
/// trajectories) left out, edited fields applied.
fn curated_view(
    curated: &touchline_store::Snapshot,
    episodes: Vec<EpisodeRecord>,
    trajectories: Vec<Vec<Vector3<f64>>>,
    joint_trajectories: Vec<Vec<DVector<f64>>>,
) -> RunRows {
    let mut out = (Vec::new(), Vec::new(), Vec::new());
    for ((episode, trajectory), joints) in episodes.into_iter().zip(trajectories).zip(joint_trajectories) {
        if curated.is_deleted(&episode.id) {
            continue;
        }
        out.0.push(episode);
        out.1.push(trajectory);
        out.2.push(joints);
    }
    out.0 = curated.curate(out.0);
    out
}

/// One episode's arm states and joint positions (empty where none were recorded).
struct Track {
    arms: Vec<Vec<ArmState>>,
    joints: Vec<Option<Vec<f32>>>,
}

type Computed = (
    Vec<EpisodeRecord>,
    Vec<Vec<Vector3<f64>>>,
    Vec<Vec<DVector<f64>>>,
    usize,
);

/// The metrics missing in `episodes` and every DTW trajectory, on all cores.
fn compute(mut episodes: Vec<EpisodeRecord>, mut tracks: Vec<Track>, config: &QualityConfig) -> Result<Computed> {
    for (episode, track) in episodes.iter().zip(&mut tracks) {
        analysed_tracking(&mut track.arms, episode, config);
    }
    let jobs: Vec<(&EpisodeRecord, &Track)> = episodes.iter().zip(&tracks).collect();
    let results = par_map(&jobs, |&(episode, track)| {
        // Episodes recorded in joint space only have no end-effector path: their pose metrics
        // are not available (null), rather than computed on invented poses; their joint-space
        // metrics stand in.
        let posed = has_poses(&track.arms);
        let trajectory = if posed {
            dtw_trajectory(&track.arms, config.dtw_points)
        } else {
            Vec::new()
        };
        let quality = match episode.quality {
            Some(_) => None,
            None if !posed => None,
            None => Some(episode_quality(&track.arms, episode.fps, config)),
        };
        let joint_trajectory = joint_dtw_trajectory(&track.joints, config.dtw_points);
        let joints = match episode.joint_quality {
            Some(_) => None,
            None => joint_quality(&track.joints, episode.fps, config),
        };
        (trajectory, quality, joint_trajectory, joints)
    });
    let mut trajectories = Vec::with_capacity(episodes.len());
    let mut joint_trajectories = Vec::with_capacity(episodes.len());
    let mut computed = 0;
    for (episode, (trajectory, quality, joint_trajectory, joints)) in episodes.iter_mut().zip(results) {
        trajectories.push(trajectory);
        joint_trajectories.push(joint_trajectory);
        let mut changed = false;
        if let Some(quality) = quality {
            episode.quality = Some(quality.map_err(|e| e.at(&episode.id, None))?);
            changed = true;
        }
        if let Some(joints) = joints {
            episode.joint_quality = Some(joints);
            changed = true;
        }
        computed += usize::from(changed);
    }
    Ok((episodes, trajectories, joint_trajectories, computed))
}
