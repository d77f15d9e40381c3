//! Analytics of touchline with polars, over data already in memory (Arrow batches, typed
//! rows): the comparison table of the collection systems (the paper's Table "User study" and
//! Fig. "Trajectory visualization" as numbers), grouped per system, task or both.
//!
//! Kept apart from touchline-transforms so that polars, the slowest crate family to build,
//! compiles beside the rest of the workspace instead of before it.
//!
//! ```
//! use touchline_analytics::{GroupBy, aggregate};
//! use touchline_transforms::QualityRun;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // No episodes, no rows.
//! assert!(aggregate(&QualityRun::default(), GroupBy::System)?.is_empty());
//! # Ok(())
//! # }
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

use polars::prelude::*;
use serde::{Deserialize, Serialize};
use touchline_store::{EpisodeQuality, EpisodeRecord, JointQuality};
use touchline_transforms::{QualityRun, TrajectoryPoint, consistency};

/// The one error type of touchline-analytics.
#[derive(Debug, thiserror::Error)]
pub enum AnalyticsError {
    /// polars refused the per-episode table or a group-by over it.
    #[error("quality aggregate over the per-episode table")]
    Polars(#[source] PolarsError),
}

/// The analytics result.
pub type Result<T, E = AnalyticsError> = std::result::Result<T, E>;

/// How groups are formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum GroupBy {
    /// One row per collection system.
    System,
    /// One row per task.
    Task,
    /// One row per (system, task).
    SystemAndTask,
    /// One row per operator (the episodes with none recorded: one row, operator null).
    Operator,
    /// One row per (system, operator): each operator on each system, as the paper's user
    /// study reports them.
    SystemAndOperator,
}

impl GroupBy {
    fn keys(self) -> &'static [&'static str] {
        match self {
            GroupBy::System => &["system"],
            GroupBy::Task => &["task"],
            GroupBy::SystemAndTask => &["system", "task"],
            GroupBy::Operator => &["operator"],
            GroupBy::SystemAndOperator => &["system", "operator"],
        }
    }
}

/// One line of the comparison table (the paper's Table "User study" and Fig. "Trajectory
/// visualization" as numbers).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupQuality {
    /// The group's system (`None`: not grouped by system).
    pub system: Option<String>,
    /// The group's task (`None`: not grouped by task).
    pub task: Option<String>,
    /// The group's operator (`None`: not grouped by operator, or the group of episodes that
    /// recorded none).
    pub operator: Option<String>,
    /// Demonstrations attempted (episodes, failed ones included).
    pub attempts: u32,
    /// Attempts the operator marked failed.
    pub failed_attempts: u32,
    /// Valid data: successful attempts whose trajectory passed ingest (the paper's count).
    pub valid: u32,
    /// `valid / attempts`.
    pub valid_rate: f64,
    /// Recorded minutes.
    pub minutes: f64,
    /// Mean episode length (s).
    pub mean_duration_s: f64,
    /// Fraction of frames with tracking lost (docs/METRICS.md, for this and the rest).
    pub lost_fraction: f64,
    /// Fraction of frames interpolated.
    pub interpolated_fraction: f64,
    /// Longest gap in tracking (s).
    pub longest_gap_s: f64,
    /// Speed and acceleration outliers per minute.
    pub speed_outliers_per_min: f64,
    /// Hampel-filter outliers per minute.
    pub hampel_outliers_per_min: f64,
    /// RMS jerk (m/s^3) on the analysis clock.
    pub jerk_rms: f64,
    /// SPARC smoothness (closer to 0: smoother).
    pub sparc: f64,
    /// Fraction of the middle of episodes spent idle (hesitation).
    pub idle_fraction: f64,
    /// Gripper-width noise (mm).
    pub gripper_noise_mm: f64,
    /// Cross-demo consistency (DTW to the medoid / path length), per task within the group.
    pub consistency: Option<f64>,
    /// Joint-space RMS jerk (rad/s^3) over the group's episodes that recorded joints (NaN:
    /// none did); this and the next three stand in where poses were not recorded.
    pub joint_jerk_rms: f64,
    /// Joint-space SPARC.
    pub joint_sparc: f64,
    /// Joint-space hesitation (fraction of the middle of episodes with the joints idle).
    pub joint_idle_fraction: f64,
    /// Cross-demo consistency in joint space (DTW to the medoid / joint path length).
    pub joint_consistency: Option<f64>,
    /// The operator's satisfaction with the system, 0 to 10 (`touchline operators rate`;
    /// grouped by operator alone: the mean over the systems they rated); none: not rated,
    /// or not grouped by operator.
    pub satisfaction: Option<f64>,
}

/// Fills each operator group's `satisfaction` from the version's ratings.
pub fn add_ratings(groups: &mut [GroupQuality], ratings: &touchline_store::OperatorRatings) {
    for group in groups {
        let Some(by_system) = group.operator.as_ref().and_then(|o| ratings.get(o)) else {
            continue;
        };
        group.satisfaction = match &group.system {
            Some(system) => by_system.get(system).map(|r| r.satisfaction),
            None if by_system.is_empty() => None,
            None => Some(by_system.values().map(|r| r.satisfaction).sum::<f64>() / by_system.len() as f64),
        };
    }
}

/// Mean over the group's tasks of each task's cross-demo consistency: demos are only
/// comparable within a task.
fn task_consistency<'a, P: TrajectoryPoint + Clone>(
    members: impl Iterator<Item = (usize, &'a EpisodeRecord)>,
    trajectories: &[Vec<P>],
    path_length: impl Fn(&EpisodeRecord) -> Option<f64>,
) -> Option<f64> {
    let mut per_task: std::collections::BTreeMap<&'a str, (Vec<Vec<P>>, Vec<f64>)> = Default::default();
    for (k, e) in members {
        if let (Some(t), Some(length)) = (trajectories.get(k).filter(|t| !t.is_empty()), path_length(e)) {
            let entry = per_task.entry(e.task.as_str()).or_default();
            entry.0.push(t.clone());
            entry.1.push(length);
        }
    }
    let values: Vec<f64> = per_task.values().filter_map(|(t, l)| consistency(t, l)).collect();
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

fn polars_error(e: PolarsError) -> AnalyticsError {
    AnalyticsError::Polars(e)
}

/// Aggregates a quality run's episodes per group with polars, and adds the cross-demo
/// consistency of each group from the run's trajectories (end effector and joint space).
#[expect(
    clippy::too_many_lines,
    reason = "one polars query plan, group-bys and joins in one expression"
)]
pub fn aggregate(run: &QualityRun, by: GroupBy) -> Result<Vec<GroupQuality>> {
    let episodes = &run.episodes;
    // Null where an episode has no metrics (recorded in joint space only): polars' means and
    // sums skip nulls, so such episodes count as attempts and minutes but not in the metrics.
    let q = |f: fn(&EpisodeQuality) -> f64| -> Vec<Option<f64>> {
        episodes.iter().map(|e| e.quality.as_ref().map(f)).collect()
    };
    let j = |f: fn(&JointQuality) -> f64| -> Vec<Option<f64>> {
        episodes.iter().map(|e| e.joint_quality.as_ref().map(f)).collect()
    };
    let frame = df!(
        "system" => episodes.iter().map(|e| e.system.as_str()).collect::<Vec<_>>(),
        "task" => episodes.iter().map(|e| e.task.as_str()).collect::<Vec<_>>(),
        "operator" => episodes.iter().map(|e| e.operator.as_deref()).collect::<Vec<_>>(),
        // The paper's "Valid Data": usable demonstrations, so neither invalid tracking nor a
        // failed attempt; Valid Rate = Valid Data / Attempts (user-study table).
        "valid" => episodes.iter().map(|e| u32::from(e.valid && e.success != Some(false))).collect::<Vec<_>>(),
        "failed" => episodes.iter().map(|e| u32::from(e.success == Some(false))).collect::<Vec<_>>(),
        "duration_s" => episodes.iter().map(|e| e.duration_s).collect::<Vec<_>>(),
        "lost_fraction" => q(|m| m.lost_fraction),
        "interpolated_fraction" => q(|m| m.interpolated_fraction),
        "longest_gap_s" => q(|m| m.longest_gap_s),
        "speed_outliers" => q(|m| f64::from(m.speed_outliers)),
        "hampel_outliers" => q(|m| f64::from(m.hampel_outliers)),
        "jerk_rms" => q(|m| m.jerk_rms),
        "sparc" => q(|m| m.sparc),
        "idle_fraction" => q(|m| m.idle_fraction),
        "gripper_noise_mm" => q(|m| m.gripper_noise_mm),
        "joint_jerk_rms" => j(|m| m.jerk_rms),
        "joint_sparc" => j(|m| m.sparc),
        "joint_idle_fraction" => j(|m| m.idle_fraction),
    )
    .map_err(polars_error)?;
    let keys: Vec<&str> = by.keys().to_vec();
    let minutes = col("duration_s").sum() / lit(60.0);
    let out = frame
        .lazy()
        .group_by(keys.iter().map(|k| col(*k)).collect::<Vec<_>>())
        .agg([
            len().alias("attempts"),
            col("failed").sum().alias("failed"),
            col("valid").sum().alias("valid"),
            minutes.clone().alias("minutes"),
            col("duration_s").mean().alias("mean_duration_s"),
            col("lost_fraction").mean(),
            col("interpolated_fraction").mean(),
            col("longest_gap_s").max(),
            (col("speed_outliers").sum() / minutes.clone()).alias("speed_outliers_per_min"),
            (col("hampel_outliers").sum() / minutes).alias("hampel_outliers_per_min"),
            col("jerk_rms").mean(),
            col("sparc").mean(),
            col("idle_fraction").mean(),
            col("gripper_noise_mm").mean(),
            col("joint_jerk_rms").mean(),
            col("joint_sparc").mean(),
            col("joint_idle_fraction").mean(),
        ])
        .sort(keys.clone(), SortMultipleOptions::default())
        .collect()
        .map_err(polars_error)?;
    let text = |name: &str| -> Result<Vec<Option<String>>> {
        if !keys.contains(&name) {
            return Ok(vec![None; out.height()]);
        }
        let strings = out.column(name).and_then(|c| c.str()).map_err(polars_error)?;
        Ok((0..strings.len()).map(|i| strings.get(i).map(str::to_owned)).collect())
    };
    let number = |name: &str| -> Result<Vec<f64>> {
        let column = out
            .column(name)
            .map_err(polars_error)?
            .cast(&DataType::Float64)
            .map_err(polars_error)?;
        let values = column.f64().map_err(polars_error)?;
        Ok((0..values.len()).map(|i| values.get(i).unwrap_or(f64::NAN)).collect())
    };
    let (systems, tasks, operators) = (text("system")?, text("task")?, text("operator")?);
    let by_operator = keys.contains(&"operator");
    let columns: Vec<Vec<f64>> = [
        "attempts",
        "failed",
        "valid",
        "minutes",
        "mean_duration_s",
        "lost_fraction",
        "interpolated_fraction",
        "longest_gap_s",
        "speed_outliers_per_min",
        "hampel_outliers_per_min",
        "jerk_rms",
        "sparc",
        "idle_fraction",
        "gripper_noise_mm",
        "joint_jerk_rms",
        "joint_sparc",
        "joint_idle_fraction",
    ]
    .iter()
    .map(|c| number(c))
    .collect::<Result<_>>()?;
    let mut rows = Vec::with_capacity(out.height());
    for (i, ((system, task), operator)) in systems
        .iter()
        .zip(&tasks)
        .zip(&operators)
        .enumerate()
        .take(out.height())
    {
        let member = |e: &EpisodeRecord| {
            system.as_deref().is_none_or(|s| s == e.system.as_str())
                && task.as_deref().is_none_or(|t| t == e.task)
                && (!by_operator || e.operator.as_deref() == operator.as_deref())
        };
        let members = || episodes.iter().enumerate().filter(|(_, e)| member(e));
        // Every aggregate column has one value per group row.
        let c = |j: usize| {
            columns
                .get(j)
                .and_then(|column| column.get(i))
                .copied()
                .unwrap_or(f64::NAN)
        };
        rows.push(GroupQuality {
            system: system.clone(),
            task: task.clone(),
            operator: operator.clone(),
            attempts: c(0) as u32,
            failed_attempts: c(1) as u32,
            valid: c(2) as u32,
            valid_rate: if c(0) > 0.0 { c(2) / c(0) } else { 0.0 },
            minutes: c(3),
            mean_duration_s: c(4),
            lost_fraction: c(5),
            interpolated_fraction: c(6),
            longest_gap_s: c(7),
            speed_outliers_per_min: c(8),
            hampel_outliers_per_min: c(9),
            jerk_rms: c(10),
            sparc: c(11),
            idle_fraction: c(12),
            gripper_noise_mm: c(13),
            consistency: task_consistency(members(), &run.trajectories, |e| {
                e.quality.as_ref().map(|q| q.path_length_m)
            }),
            joint_jerk_rms: c(14),
            joint_sparc: c(15),
            joint_idle_fraction: c(16),
            joint_consistency: task_consistency(members(), &run.joint_trajectories, |e| {
                e.joint_quality.as_ref().map(|q| q.path_length_rad)
            }),
            satisfaction: None,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use touchline_store::CollectionSystem;
    use touchline_testkit::episode_record;

    fn run_of(episodes: Vec<EpisodeRecord>) -> QualityRun {
        QualityRun {
            trajectories: vec![Vec::new(); episodes.len()],
            joint_trajectories: vec![Vec::new(); episodes.len()],
            episodes,
            ..QualityRun::default()
        }
    }

    #[test]
    fn operators_are_counted_per_system_as_the_user_study_reports_them() {
        let with = |name: &str, system, operator: Option<&str>, valid: bool, success: Option<bool>| EpisodeRecord {
            operator: operator.map(str::to_owned),
            valid,
            success,
            ..episode_record(name, system, 60)
        };
        let run = run_of(vec![
            with("a1", CollectionSystem::TacUmi, Some("ana"), true, Some(true)),
            with("a2", CollectionSystem::TacUmi, Some("ana"), false, Some(true)),
            with("a3", CollectionSystem::SlamUmi, Some("ana"), true, Some(false)),
            with("b1", CollectionSystem::TacUmi, Some("ben"), true, Some(true)),
            with("n1", CollectionSystem::TacUmi, None, true, Some(true)),
        ]);
        let rows = aggregate(&run, GroupBy::Operator).unwrap();
        let summary: Vec<(Option<&str>, u32, u32)> = rows
            .iter()
            .map(|r| (r.operator.as_deref(), r.attempts, r.valid))
            .collect();
        // Attempts count every episode, the invalid and the failed ones too; valid data is
        // valid and not failed. The episodes without an operator are one group of their own.
        assert_eq!(summary, vec![(None, 1, 1), (Some("ana"), 3, 1), (Some("ben"), 1, 1)]);
        assert!(rows.iter().all(|r| r.system.is_none() && r.task.is_none()));
        let rows = aggregate(&run, GroupBy::SystemAndOperator).unwrap();
        let ana_tacumi = rows
            .iter()
            .find(|r| r.operator.as_deref() == Some("ana") && r.system.as_deref() == Some("tacumi"))
            .unwrap();
        assert_eq!(
            (ana_tacumi.attempts, ana_tacumi.valid, ana_tacumi.valid_rate),
            (2, 1, 0.5)
        );
        assert_eq!(rows.len(), 4, "{rows:?}");
        // Grouped by system, the operator is not a key.
        assert!(
            aggregate(&run, GroupBy::System)
                .unwrap()
                .iter()
                .all(|r| r.operator.is_none())
        );
    }
}
