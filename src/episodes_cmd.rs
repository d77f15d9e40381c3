//! `touchline episodes`: the episodes of a version, all or those a `--where` selection picks
//! (docs/QUERY.md), as a table or `--json`: what an export or a pair spec would take.

use std::process::ExitCode;

use touchline_store::{EpisodeQuery, EpisodeRecord};

use crate::Context;

/// Which episodes to list.
#[derive(Debug, clap::Args)]
pub struct EpisodesArgs {
    /// Only the episodes this selection picks (docs/QUERY.md), e.g. `valid and jerk_rms < 40`.
    #[arg(long = "where", value_name = "EXPR")]
    pub selection: Option<EpisodeQuery>,
    /// The store version (default: the latest).
    #[arg(long)]
    pub version: Option<u64>,
}

pub async fn run(context: &Context, args: EpisodesArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let snapshot = store.snapshot(args.version).await?;
    let episodes = snapshot.episodes().await?;
    let selected: Vec<&EpisodeRecord> = match &args.selection {
        Some(query) => query.select(&episodes, snapshot.version())?,
        None => episodes.iter().collect(),
    };
    if context.json {
        let rows: Vec<serde_json::Value> = selected.iter().map(|e| row(e)).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "version": snapshot.version(),
                "where": args.selection.as_ref().map(EpisodeQuery::text),
                "selected": selected.len(),
                "episodes_in_version": episodes.len(),
                "episodes": rows,
            }))?
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{:<40} {:<12} {:<18} {:>7} {:>8} {:>6} {:>7} {:>9}",
        "episode", "system", "task", "frames", "seconds", "valid", "lost", "jerk_rms"
    );
    for e in &selected {
        let quality = e.quality.as_ref();
        println!(
            "{:<40} {:<12} {:<18} {:>7} {:>8.1} {:>6} {:>7} {:>9}",
            e.id.as_str(),
            e.system.as_str(),
            e.task,
            e.frame_count,
            e.duration_s,
            if e.valid { "yes" } else { "no" },
            quality.map_or("-".into(), |q| format!("{:.1} %", 100.0 * q.lost_fraction)),
            quality.map_or("-".into(), |q| format!("{:.2}", q.jerk_rms)),
        );
    }
    println!(
        "{} of the {} episodes of version {}",
        selected.len(),
        episodes.len(),
        snapshot.version()
    );
    Ok(ExitCode::SUCCESS)
}

/// The columns a selection names (docs/QUERY.md), as JSON.
fn row(e: &EpisodeRecord) -> serde_json::Value {
    serde_json::json!({
        "episode_id": e.id.as_str(),
        "system": e.system.as_str(),
        "task": e.task,
        "operator": e.operator,
        "source_name": e.source_name,
        "fps": e.fps,
        "frame_count": e.frame_count,
        "duration_s": e.duration_s,
        "arms": e.arms,
        "valid": e.valid,
        "invalid_reason": e.invalid_reason,
        "success": e.success,
        "media_streams": e.media_streams.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
        "quality": e.quality,
        "joint_quality": e.joint_quality,
    })
}
