//! `touchline store compact` and `touchline store gc`: bounding what a store keeps.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;

use crate::Context;

/// `7d`, `12h`, `30m`, `45s` or a number of seconds.
pub fn parse_duration(text: &str) -> anyhow::Result<Duration> {
    let text = text.trim();
    let (number, unit) = match text.char_indices().find(|(_, c)| c.is_ascii_alphabetic()) {
        Some((at, _)) => text.split_at(at),
        None => (text, "s"),
    };
    let seconds_per = match unit {
        "s" => 1.0,
        "m" => 60.0,
        "h" => 3600.0,
        "d" => 86_400.0,
        _ => anyhow::bail!("{text:?}: expected a duration such as 7d, 12h, 30m or 45s"),
    };
    let value: f64 = number
        .trim()
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite() && *v >= 0.0)
        .with_context(|| format!("{text:?}: expected a duration such as 7d, 12h, 30m or 45s"))?;
    Ok(Duration::from_secs_f64(value * seconds_per))
}

#[derive(Debug, clap::Args)]
pub struct CompactArgs {
    /// Only episodes deleted at least this long ago (7d, 12h, 0s; default 7d): a delete can
    /// be undone with a restore until its episode is compacted.
    #[arg(long, value_parser = parse_duration, value_name = "DURATION")]
    pub older_than: Option<Duration>,
    /// Rewrite a file once this fraction of its rows are deleted episodes' (default 0.5).
    #[arg(long, value_name = "FRACTION")]
    pub min_deleted_fraction: Option<f64>,
    /// Say what would be rewritten; commit nothing.
    #[arg(long)]
    pub dry_run: bool,
}

#[derive(Debug, clap::Args)]
pub struct GcArgs {
    /// Keep unreferenced files younger than this many seconds (default from config: 3600).
    #[arg(long, value_name = "SECONDS")]
    pub grace: Option<u64>,
    /// How long a version replaced by a later commit stays readable (30d, 12h; default
    /// `[gc] retention_days` of the config, 30); `--retention forever` keeps every version.
    #[arg(long, value_name = "DURATION")]
    pub retention: Option<String>,
    /// List what would be deleted, delete nothing.
    #[arg(long)]
    pub dry_run: bool,
}

fn mib(bytes: u64) -> String {
    format!("{:.2} MiB", bytes as f64 / (1024.0 * 1024.0))
}

pub async fn compact(context: &Context, args: CompactArgs) -> anyhow::Result<ExitCode> {
    let fraction = args
        .min_deleted_fraction
        .unwrap_or(touchline_store::DEFAULT_MIN_DELETED_FRACTION);
    if !(fraction > 0.0 && fraction <= 1.0) {
        anyhow::bail!("--min-deleted-fraction {fraction}: expected a fraction in (0, 1]");
    }
    let request = touchline_store::CompactRequest {
        min_deleted_fraction: fraction,
        older_than: args.older_than.unwrap_or(touchline_store::DEFAULT_COMPACT_AFTER),
        dry_run: args.dry_run,
    };
    let store = context.open_store().await?;
    let report = touchline_store::compact(&store, &request).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    for file in &report.files {
        println!(
            "{} {}: {} of {} rows deleted",
            file.table, file.path, file.dropped_rows, file.rows
        );
    }
    if report.too_recent > 0 {
        println!(
            "{} deleted episodes are more recent than --older-than: left as they are (restorable)",
            report.too_recent
        );
    }
    match report.committed {
        _ if report.dry_run => println!(
            "dry run on version {}: would rewrite {} files ({}) and purge {} deleted episodes",
            report.base_version,
            report.files.len(),
            mib(report.bytes_before),
            report.purged.len()
        ),
        Some(version) => println!(
            "version {version}: {} files rewritten ({} -> {}); {} deleted episodes purged (no longer restorable); `store gc` frees the old files once versions before {version} expire",
            report.files.len(),
            mib(report.bytes_before),
            mib(report.bytes_after),
            report.purged.len()
        ),
        None => println!("nothing to compact in version {}", report.base_version),
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn gc(context: &Context, args: GcArgs) -> anyhow::Result<ExitCode> {
    let grace = Duration::from_secs(args.grace.unwrap_or(context.config.gc.grace_seconds));
    let retention = match args.retention.as_deref() {
        Some("forever") => None,
        Some(text) => Some(parse_duration(text).context("--retention")?),
        None => context
            .config
            .gc
            .retention_days
            .map(|days| Duration::from_secs_f64(days * 86_400.0)),
    };
    let store = context.open_store().await?;
    let report = store.gc_retaining(grace, retention, args.dry_run).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    let verb = if args.dry_run { "would remove" } else { "removed" };
    for path in &report.removed {
        println!("{verb} {path}");
    }
    if let Some(before) = report.expired_before {
        println!("versions before {before} have expired (older than the retention): their files are free");
    }
    println!(
        "{verb} {} files ({}); {} referenced, {} unreferenced kept (younger than {}s)",
        report.removed.len(),
        mib(report.removed_bytes),
        report.referenced_files,
        report.kept_recent,
        grace.as_secs()
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_with_their_unit_and_bad_ones_say_what_is_expected() {
        assert_eq!(parse_duration("7d").unwrap(), Duration::from_secs(7 * 86_400));
        assert_eq!(parse_duration("90").unwrap(), Duration::from_secs(90));
        assert_eq!(parse_duration("1.5h").unwrap(), Duration::from_secs(5400));
        assert_eq!(parse_duration("0s").unwrap(), Duration::ZERO);
        for bad in ["", "7w", "-1d", "d"] {
            let err = parse_duration(bad).unwrap_err().to_string();
            assert!(err.contains("expected a duration"), "{bad}: {err}");
        }
    }
}
