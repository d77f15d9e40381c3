//! `touchline quality`: per-episode metrics written back to the episodes table as a new
//! version ([`touchline_transforms::quality_metrics`]), and the per-system/task comparison
//! table ([`touchline_analytics::aggregate`]).

use std::process::ExitCode;

use touchline_analytics::{GroupBy, GroupQuality, aggregate};
use touchline_transforms::{QualityOptions, quality_metrics};

use crate::Context;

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

/// The second column: the group's task, else its operator (`(none)` for the episodes that
/// recorded no operator, where the rows are per operator), else `(all)`.
fn group_label(r: &GroupQuality, by: touchline_analytics::GroupBy) -> &str {
    use touchline_analytics::GroupBy;
    match (&r.task, &r.operator, by) {
        (Some(task), _, _) => task,
        (None, Some(operator), _) => operator,
        (None, None, GroupBy::Operator | GroupBy::SystemAndOperator) => "(none)",
        (None, None, _) => "(all)",
    }
}

pub fn print_table(rows: &[GroupQuality], by: touchline_analytics::GroupBy) {
    println!(
        "{:<10} {:<14} {:>8} {:>5} {:>6} {:>7} {:>8} {:>6} {:>7} {:>6} {:>8} {:>8} {:>8} {:>7} {:>6} {:>7} {:>7}",
        "system",
        "task/operator",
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
            group_label(r, by),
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
    // Joint-space metrics stand in for groups recorded in joint space (rad, not m).
    if rows.iter().any(|r| !r.joint_jerk_rms.is_nan()) {
        println!("joint space (all arms' joints, where recorded):");
        println!(
            "{:<10} {:<14} {:>12} {:>7} {:>6} {:>7}",
            "system", "task", "jerk rad/s3", "sparc", "idle%", "consist"
        );
        for r in rows.iter().filter(|r| !r.joint_jerk_rms.is_nan()) {
            println!(
                "{:<10} {:<14} {:>12} {:>7} {:>6} {:>7}",
                r.system.as_deref().unwrap_or("(all)"),
                group_label(r, by),
                number(r.joint_jerk_rms, 1),
                number(r.joint_sparc, 2),
                percent(r.joint_idle_fraction),
                r.joint_consistency.map_or("-".into(), |c| format!("{c:.3}")),
            );
        }
    }
}

pub async fn run(context: &Context, by: GroupBy, version: Option<u64>) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let run = quality_metrics(
        &store,
        &QualityOptions {
            version,
            ..QualityOptions::default()
        },
    )
    .await?;
    let (at, episodes) = (run.version, &run.episodes);
    let mut rows = aggregate(&run, by)?;
    touchline_analytics::add_ratings(&mut rows, &store.snapshot(Some(at)).await?.operator_ratings()?);
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"version": at, "by": by, "groups": rows}))?
        );
    } else {
        println!("quality of version {at} ({} episodes)", episodes.len());
        print_table(&rows, by);
        let rated: Vec<String> = rows
            .iter()
            .filter_map(|r| {
                let who = r.operator.as_deref()?;
                let on = r.system.as_deref().map(|s| format!(" on {s}")).unwrap_or_default();
                r.satisfaction.map(|s| format!("{who}{on} {s:.1}"))
            })
            .collect();
        if !rated.is_empty() {
            println!("satisfaction (0 to 10): {}", rated.join(", "));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// How `touchline quality` groups its table.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum QualityGroup {
    System,
    Task,
    SystemAndTask,
    Operator,
    SystemAndOperator,
}

impl From<QualityGroup> for touchline_analytics::GroupBy {
    fn from(group: QualityGroup) -> Self {
        match group {
            QualityGroup::System => touchline_analytics::GroupBy::System,
            QualityGroup::Task => touchline_analytics::GroupBy::Task,
            QualityGroup::SystemAndTask => touchline_analytics::GroupBy::SystemAndTask,
            QualityGroup::Operator => touchline_analytics::GroupBy::Operator,
            QualityGroup::SystemAndOperator => touchline_analytics::GroupBy::SystemAndOperator,
        }
    }
}
