//! `touchline merge OTHER_STORE`: another store's episodes brought in as one commit.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use touchline_store::{MergeRequest, StreamName};

use crate::Context;
use crate::episodes_cmd::SelectArgs;

#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The other store: a directory or `s3://bucket/prefix` (read with this config's S3 keys).
    pub other: PathBuf,
    /// The other store's version to merge from (default: its latest).
    #[arg(long)]
    pub from_version: Option<u64>,
    /// Rename an image stream on the way in: `--map-stream observation.images.cam_high=wrist`
    /// (repeat for more; the other store's name first).
    #[arg(long = "map-stream", value_name = "OLD=NEW")]
    pub map_stream: Vec<String>,
    /// Rename tasks on the way in: a TOML or JSON file of `"old task" = "new task"`.
    #[arg(long, value_name = "FILE")]
    pub task_map: Option<PathBuf>,
    /// Which of the other store's episodes (default: all of its live episodes).
    #[command(flatten)]
    pub select: SelectArgs,
    /// Say what would be merged; commit nothing.
    #[arg(long)]
    pub dry_run: bool,
}

fn stream_map(pairs: &[String]) -> anyhow::Result<BTreeMap<StreamName, StreamName>> {
    let mut map = BTreeMap::new();
    for pair in pairs {
        let (old, new) = pair
            .split_once('=')
            .with_context(|| format!("--map-stream {pair:?}: expected OLD=NEW"))?;
        let old = StreamName::new(old.trim()).with_context(|| format!("--map-stream {pair:?}: the old name"))?;
        let new = StreamName::new(new.trim()).with_context(|| format!("--map-stream {pair:?}: the new name"))?;
        if map.insert(old.clone(), new).is_some() {
            anyhow::bail!("--map-stream: {old} is mapped twice");
        }
    }
    Ok(map)
}

fn task_map(path: Option<&PathBuf>) -> anyhow::Result<BTreeMap<String, String>> {
    let Some(path) = path else {
        return Ok(BTreeMap::new());
    };
    let text = std::fs::read_to_string(path).with_context(|| format!("--task-map {}", path.display()))?;
    let parsed = if text.trim_start().starts_with('{') {
        serde_json::from_str(&text).map_err(anyhow::Error::from)
    } else {
        toml::from_str(&text).map_err(anyhow::Error::from)
    };
    parsed.with_context(|| {
        format!(
            "--task-map {}: expected a table of \"old task\" = \"new task\" strings",
            path.display()
        )
    })
}

pub async fn run(context: &Context, args: MergeArgs) -> anyhow::Result<ExitCode> {
    let request = MergeRequest {
        selection: args.select.selection(),
        streams: stream_map(&args.map_stream)?,
        tasks: task_map(args.task_map.as_ref())?,
        author: std::env::var("TOUCHLINE_USER")
            .ok()
            .or_else(|| std::env::var("USER").ok())
            .filter(|a| !a.is_empty()),
        dry_run: args.dry_run,
    };
    let location = touchline_store::StoreLocation::parse(&args.other.to_string_lossy())?;
    let other = touchline_store::Store::builder(location)
        .with_s3(context.config.store.s3())
        .open()
        .await
        .with_context(|| format!("the other store {}", args.other.display()))?;
    let store = context.open_store().await?;
    if store.location() == other.location() {
        anyhow::bail!("merge: {} is this store", args.other.display());
    }
    let snapshot = other.snapshot(args.from_version).await?;
    let report = touchline_store::merge_store(&store, &snapshot, &request).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    if !report.already_present.is_empty() {
        println!(
            "{} episodes left out: this store holds their sources already",
            report.already_present.len()
        );
    }
    let rows: Vec<String> = report.rows.iter().map(|(t, n)| format!("{t} {n}")).collect();
    match report.committed {
        _ if report.dry_run => println!(
            "dry run: would merge {} episodes from {} sources of {} version {} (nothing committed)",
            report.episodes.len(),
            report.sources,
            report.from,
            report.from_version
        ),
        Some(version) => println!(
            "version {version}: merged {} episodes from {} sources of {} version {} (rows: {})",
            report.episodes.len(),
            report.sources,
            report.from,
            report.from_version,
            rows.join(", ")
        ),
        None => println!(
            "nothing to merge: no new episode in {} version {}",
            report.from, report.from_version
        ),
    }
    Ok(ExitCode::SUCCESS)
}
