//! `touchline stats`: prints the store's normalisation statistics
//! ([`touchline_transforms::update_dataset_stats`] brings them up to date).

use std::process::ExitCode;

use touchline_transforms::{dataset_stats, update_dataset_stats};

use crate::Context;

/// Brings the latest version's statistics up to date (a new version when episodes were
/// added), or with `version`, reports that older version's without writing anything.
pub async fn run(context: &Context, version: Option<u64>) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let update = match version {
        None => update_dataset_stats(&store).await?,
        Some(v) => dataset_stats(&store.snapshot(Some(v)).await?).await?,
    };
    let (version, stats) = (update.version, update.stats);
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"version": version, "episodes": stats.episodes.len(), "stats": stats.summaries()})
            )?
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!("statistics of version {version} ({} episodes)", stats.episodes.len());
    for (group, features) in &stats.groups {
        for (feature, f) in features {
            println!("\n{group} / {feature}");
            println!(
                "{:<14} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>9}",
                "dimension", "min", "q01", "q50", "q99", "max", "mean", "std"
            );
            for (name, sketch) in f.names.iter().zip(&f.sketches) {
                let s = sketch.summary();
                println!(
                    "{name:<14} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>9.4}",
                    s.min, s.q01, s.q50, s.q99, s.max, s.mean, s.std
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
