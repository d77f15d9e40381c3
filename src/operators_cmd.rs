//! `touchline operators rate|list`: the user study's satisfaction, per operator per system.

use std::process::ExitCode;

use crate::Context;

#[derive(Debug, clap::Subcommand)]
pub enum OperatorsCommand {
    /// Record an operator's rating of a collection system, as one commit.
    Rate {
        /// The operator (as the episodes name them).
        operator: String,
        /// The collection system rated.
        #[arg(long)]
        system: touchline_store::CollectionSystem,
        /// Satisfaction, 0 to 10 (the paper's user study).
        #[arg(long)]
        satisfaction: f64,
        /// A remark.
        #[arg(long)]
        note: Option<String>,
    },
    /// Every rating of a version.
    List {
        /// The version (default: the latest).
        #[arg(long)]
        version: Option<u64>,
    },
}

pub async fn run(context: &Context, command: OperatorsCommand) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    match command {
        OperatorsCommand::Rate {
            operator,
            system,
            satisfaction,
            note,
        } => {
            let author = std::env::var("TOUCHLINE_USER")
                .ok()
                .or_else(|| std::env::var("USER").ok())
                .filter(|a| !a.is_empty());
            let version = touchline_store::rate_operator(&store, &operator, system, satisfaction, author, note).await?;
            if context.json {
                println!("{}", serde_json::json!({"committed": version}));
            } else {
                println!("version {version}: {operator} rated {system} {satisfaction} of 10");
            }
        }
        OperatorsCommand::List { version } => {
            let ratings = store.snapshot(version).await?.operator_ratings()?;
            if context.json {
                println!("{}", serde_json::to_string_pretty(&ratings)?);
                return Ok(ExitCode::SUCCESS);
            }
            if ratings.is_empty() {
                println!("no rating recorded (touchline operators rate)");
            }
            for (operator, systems) in &ratings {
                for (system, rating) in systems {
                    println!(
                        "{operator:<24} {system:<12} {:>4.1}  {}{}",
                        rating.satisfaction,
                        rating.at.format("%Y-%m-%d"),
                        rating.note.as_deref().map(|n| format!("  {n}")).unwrap_or_default()
                    );
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
