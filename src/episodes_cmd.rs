//! `touchline episodes`: the episodes of a version, all or those a selection picks
//! (docs/QUERY.md), as a table or `--json`: what an export or a pair spec would take; `show`
//! one with its edits; `delete|restore|set|tag` edit a selection as one commit
//! (docs/CURATION.md, in `edit_cmd.rs`).

use std::process::ExitCode;

use touchline_store::{EpisodeId, EpisodeQuery, EpisodeRecord, EpisodeSelection};

use crate::Context;
use crate::edit_cmd::EditCommand;

/// `touchline episodes [list] [SELECTION]`, `show ID`, or an edit.
#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EpisodesArgs {
    #[command(subcommand)]
    pub command: Option<EpisodesCommand>,
    #[command(flatten)]
    pub list: ListArgs,
}

#[derive(Debug, clap::Subcommand)]
pub enum EpisodesCommand {
    /// The episodes of a version (the default when no command is given).
    List(ListArgs),
    /// One episode: its row as the version shows it, its tags, note and edit history.
    Show {
        /// The episode id.
        episode: String,
        /// The store version (default: the latest).
        #[arg(long)]
        version: Option<u64>,
    },
    #[command(flatten)]
    Edit(EditCommand),
}

/// Which episodes: every filter given narrows the selection.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SelectArgs {
    /// Only these episode ids (comma-separated or repeated).
    #[arg(long, value_delimiter = ',', value_name = "IDS")]
    pub episodes: Vec<String>,
    /// Only episodes of these systems.
    #[arg(long = "system", value_delimiter = ',', value_name = "SYSTEM")]
    pub systems: Vec<String>,
    /// Only episodes of these tasks.
    #[arg(long = "task", value_name = "TASK")]
    pub tasks: Vec<String>,
    /// Only the episodes this expression picks (docs/QUERY.md), e.g. `valid and jerk_rms < 40`
    /// or `tags contains 'week-50'`.
    #[arg(long = "where", value_name = "EXPR")]
    pub selection: Option<EpisodeQuery>,
}

impl SelectArgs {
    pub fn selection(&self) -> EpisodeSelection {
        EpisodeSelection {
            query: self.selection.clone(),
            systems: self.systems.clone(),
            tasks: self.tasks.clone(),
            episodes: self.episodes.clone(),
        }
    }
}

/// What to list.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ListArgs {
    #[command(flatten)]
    pub select: SelectArgs,
    /// The store version (default: the latest).
    #[arg(long)]
    pub version: Option<u64>,
    /// List the deleted episodes (tombstones) instead: what `episodes restore` takes.
    #[arg(long)]
    pub deleted: bool,
}

pub async fn run(context: &Context, args: EpisodesArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        None => list(context, args.list).await,
        Some(EpisodesCommand::List(list_args)) => list(context, list_args).await,
        Some(EpisodesCommand::Show { episode, version }) => show(context, &episode, version).await,
        Some(EpisodesCommand::Edit(command)) => crate::edit_cmd::run(context, command).await,
    }
}

async fn list(context: &Context, args: ListArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let snapshot = store.snapshot(args.version).await?;
    let episodes = if args.deleted {
        let recorded = snapshot.as_recorded().episodes().await?;
        let mut deleted: Vec<EpisodeRecord> = recorded.into_iter().filter(|e| snapshot.is_deleted(&e.id)).collect();
        for e in &mut deleted {
            if let Some(c) = snapshot.curation(&e.id) {
                c.apply(e);
            }
        }
        deleted
    } else {
        snapshot.episodes().await?
    };
    let selection = args.select.selection();
    let selected: Vec<&EpisodeRecord> = if selection.is_everything() {
        episodes.iter().collect()
    } else {
        selection.select(&episodes, snapshot.version())?
    };
    if context.json {
        let rows: Vec<serde_json::Value> = selected.iter().map(|e| row(e)).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "version": snapshot.version(),
                "where": args.select.selection.as_ref().map(EpisodeQuery::text),
                "selected": selected.len(),
                "episodes_in_version": episodes.len(),
                "deleted": args.deleted,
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
        "{} of the {} {}episodes of version {}",
        selected.len(),
        episodes.len(),
        if args.deleted { "deleted " } else { "" },
        snapshot.version()
    );
    Ok(ExitCode::SUCCESS)
}

async fn show(context: &Context, episode: &str, version: Option<u64>) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let snapshot = store.snapshot(version).await?;
    let id = EpisodeId::new(episode)?;
    // A deleted episode is shown too (as its edits make it), saying so.
    let mut record = snapshot.as_recorded().episode(&id).await?;
    let curation = snapshot.curation(&id).cloned().unwrap_or_default();
    curation.apply(&mut record);
    if context.json {
        let mut doc = row(&record);
        doc["version"] = snapshot.version().into();
        doc["deleted"] = curation.deleted.into();
        doc["note"] = serde_json::to_value(&curation.note)?;
        doc["history"] = serde_json::to_value(&curation.history)?;
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "episode {} (version {}){}",
        record.id,
        snapshot.version(),
        if curation.deleted { ", deleted" } else { "" }
    );
    println!(
        "  system {}, task {:?}, operator {}",
        record.system,
        record.task,
        record.operator.as_deref().unwrap_or("-")
    );
    println!(
        "  {} frames, {:.1} s, valid {}{}",
        record.frame_count,
        record.duration_s,
        record.valid,
        record
            .invalid_reason
            .as_ref()
            .map(|r| format!(" ({r})"))
            .unwrap_or_default()
    );
    println!("  source {} ({})", record.source_name, record.source_sha256);
    println!(
        "  tags: {}",
        if record.tags.is_empty() {
            "-".to_owned()
        } else {
            record.tags.join(", ")
        }
    );
    if let Some(note) = &curation.note {
        println!("  note: {note}");
    }
    if curation.history.is_empty() {
        println!("  not edited");
    }
    for entry in &curation.history {
        println!(
            "  version {} {} by {}: {}{}",
            entry.version,
            entry.at.format("%Y-%m-%d %H:%M"),
            entry.author.as_deref().unwrap_or("-"),
            serde_json::to_string(&entry.edit)?,
            entry.reason.as_ref().map(|r| format!(" ({r})")).unwrap_or_default()
        );
    }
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
        "tags": e.tags,
    })
}
