//! `touchline episodes delete|restore|set|tag`: one edit of a selection as one commit, no
//! data file rewritten (docs/CURATION.md); `--dry-run` prints what would change.

use std::process::ExitCode;

use touchline_store::{CollectionSystem, EditReport, EditRequest, EpisodeEdit, Outcome, Tag};

use crate::Context;
use crate::episodes_cmd::SelectArgs;

/// What every edit takes beside its own fields.
#[derive(Debug, Clone, clap::Args)]
pub struct EditArgs {
    #[command(flatten)]
    pub select: SelectArgs,
    /// Why: kept in each episode's history and in `store log`.
    #[arg(long)]
    pub reason: Option<String>,
    /// Who edits (default: $TOUCHLINE_USER, else $USER).
    #[arg(long)]
    pub author: Option<String>,
    /// Allows an edit without a filter (every episode), and a delete of every episode.
    #[arg(long)]
    pub all: bool,
    /// Print what would change; commit nothing.
    #[arg(long)]
    pub dry_run: bool,
}

#[derive(Debug, clap::Subcommand)]
pub enum EditCommand {
    /// Delete episodes: a tombstone in a new version (every reader leaves them out; earlier
    /// versions and `restore` bring them back). Needs --reason.
    Delete {
        #[command(flatten)]
        args: EditArgs,
    },
    /// Restore deleted episodes (the selection is made among the deleted ones).
    Restore {
        #[command(flatten)]
        args: EditArgs,
    },
    /// Set one field of the selected episodes: `set task "vase wiping" --episodes ID`,
    /// `set valid false --reason "tracker flew away" --where ...`, `set success failure`.
    Set {
        /// The field.
        #[arg(value_enum)]
        field: Field,
        /// Its new value.
        value: String,
        #[command(flatten)]
        args: EditArgs,
    },
    /// Add or remove tags (`--add week-50 --remove draft`).
    Tag {
        #[command(flatten)]
        args: EditArgs,
        /// Tags to add.
        #[arg(long = "add", value_delimiter = ',')]
        add: Vec<Tag>,
        /// Tags to remove.
        #[arg(long = "remove", value_delimiter = ',')]
        remove: Vec<Tag>,
    },
}

/// The fields `set` sets, one per commit.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Field {
    /// The task label.
    Task,
    /// The system (relabels stored episodes; a known or configured system).
    System,
    /// Who collected them.
    Operator,
    /// Valid or not: `true` or `false` (with --reason).
    Valid,
    /// The attempt's outcome: success, failure or unknown.
    Success,
    /// A free-text note (empty: removes it).
    Note,
}

impl Field {
    fn edit(self, value: String, reason: Option<&String>) -> anyhow::Result<EpisodeEdit> {
        Ok(match self {
            Field::Task => EpisodeEdit::SetTask { task: value },
            Field::System => EpisodeEdit::SetSystem {
                system: value.parse::<CollectionSystem>()?,
            },
            Field::Operator => EpisodeEdit::SetOperator { operator: value },
            Field::Valid => EpisodeEdit::SetValid {
                valid: match value.as_str() {
                    "true" | "yes" => true,
                    "false" | "no" => false,
                    other => anyhow::bail!("episodes set valid: expected true or false, got {other:?}"),
                },
                reason: reason.cloned(),
            },
            Field::Success => EpisodeEdit::SetSuccess {
                success: value.parse::<Outcome>()?,
            },
            Field::Note => EpisodeEdit::Note { note: value },
        })
    }
}

pub async fn run(context: &Context, command: EditCommand) -> anyhow::Result<ExitCode> {
    let (args, edit) = match command {
        EditCommand::Delete { args } => {
            if args.reason.as_deref().is_none_or(|r| r.trim().is_empty()) {
                anyhow::bail!("episodes delete: give --reason (kept in the episodes' history and in `store log`)");
            }
            (args, EpisodeEdit::Delete)
        }
        EditCommand::Restore { args } => (args, EpisodeEdit::Restore),
        EditCommand::Set { field, value, args } => {
            let edit = field.edit(value, args.reason.as_ref())?;
            (args, edit)
        }
        EditCommand::Tag { args, add, remove } => (args, EpisodeEdit::Tag { add, remove }),
    };
    let store = context.open_store().await?;
    let request = EditRequest {
        selection: args.select.selection(),
        edit,
        reason: args.reason.clone(),
        author: args
            .author
            .clone()
            .or_else(|| std::env::var("TOUCHLINE_USER").ok())
            .or_else(|| std::env::var("USER").ok())
            .filter(|a| !a.is_empty()),
        all: args.all,
        dry_run: args.dry_run,
    };
    let report = touchline_store::edit_episodes(&store, &request).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    Ok(ExitCode::SUCCESS)
}

fn print_report(report: &EditReport) {
    for change in &report.changed {
        println!("{}: {}", change.episode, change.changes.join("; "));
    }
    for used in &report.used_by {
        eprintln!(
            "note: {} at {}{} used {} of these episodes ({}); it keeps what it was made from",
            used.kind.as_str().replace('_', " "),
            used.location,
            used.detail.as_deref().map(|d| format!(" ({d})")).unwrap_or_default(),
            used.episodes.len(),
            used.episodes.join(", ")
        );
    }
    let unchanged = report.selected - report.changed.len();
    let left = if unchanged > 0 {
        format!(", {unchanged} already so")
    } else {
        String::new()
    };
    match report.committed {
        _ if report.dry_run => println!(
            "dry run on version {}: would change {} of {} selected episodes{left}; nothing committed",
            report.base_version,
            report.changed.len(),
            report.selected
        ),
        Some(version) => println!("version {version}: {}{left}", report.message),
        None => println!(
            "nothing to change: the {} selected episodes are already so (version {})",
            report.selected, report.base_version
        ),
    }
}
