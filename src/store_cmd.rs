//! `touchline store init|info|log|files|verify|gc`.

use std::process::ExitCode;
use std::time::Duration;

use clap::Subcommand;
use serde_json::json;

use crate::Context;

#[derive(Debug, Subcommand)]
pub enum StoreCommand {
    /// Create an empty store (version 0) at --store.
    Init,
    /// Current version, tables, episode, frame and media counts, episodes per system.
    Info {
        /// Report an older version instead of the latest.
        #[arg(long)]
        version: Option<u64>,
    },
    /// Every version with what its commit added.
    Log,
    /// The exact data files of one version (what a snapshot reads), for DuckDB, Spark,
    /// polars or pyarrow: reading a table's directory instead takes every version's files.
    Files {
        /// The version (default: the latest).
        #[arg(long)]
        version: Option<u64>,
        /// One table (`episodes`, `frames`, `media.<stream>`, ...; default: all).
        #[arg(long, value_name = "TABLE")]
        table: Option<String>,
        /// Print SQL views over those files instead of the list.
        #[arg(long, value_enum, value_name = "DIALECT")]
        sql: Option<SqlArg>,
    },
    /// Check that every referenced file exists, matches its size and sha256, and has its table's schema.
    Verify {
        /// Check one version only (default: every version).
        #[arg(long)]
        version: Option<u64>,
    },
    /// Delete data files that no version references.
    Gc {
        /// Keep unreferenced files younger than this many seconds (default from config: 3600).
        #[arg(long, value_name = "SECONDS")]
        grace: Option<u64>,
        /// List what would be deleted, delete nothing.
        #[arg(long)]
        dry_run: bool,
    },
}

/// The SQL dialects of `store files --sql`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SqlArg {
    /// `CREATE OR REPLACE VIEW t AS SELECT * FROM read_parquet([...])`.
    Duckdb,
    /// `CREATE OR REPLACE TEMPORARY VIEW t AS SELECT * FROM parquet.`...` UNION ALL ...`.
    Spark,
}

fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}

fn mib(bytes: u64) -> String {
    format!("{:.2} MiB", bytes as f64 / (1024.0 * 1024.0))
}

pub async fn run(context: &Context, command: StoreCommand) -> anyhow::Result<ExitCode> {
    if let StoreCommand::Init = command {
        let store = touchline_store::Store::builder(context.store_location()?)
            .with_s3(context.config.store.s3())
            .create_if_missing()
            .open()
            .await?;
        let version = store.init().await?;
        if context.json {
            print_json(&json!({"location": store.location(), "version": version}))?;
        } else {
            println!("initialised an empty store at {} (version {version})", store.location());
        }
        return Ok(ExitCode::SUCCESS);
    }
    let store = context.open_store().await?;
    match command {
        StoreCommand::Init => {
            let version = store.init().await?;
            if context.json {
                print_json(&json!({"location": store.location(), "version": version}))?;
            } else {
                println!("initialised an empty store at {} (version {version})", store.location());
            }
        }
        StoreCommand::Info { version } => {
            let info = store.info(version).await?;
            if context.json {
                print_json(&info)?;
            } else {
                println!("store     {}", info.location);
                println!("version   {} ({} versions)", info.version, info.versions);
                println!("episodes  {}", info.episodes);
                println!("frames    {}", info.frames);
                println!("sources   {}", info.sources);
                println!();
                println!("{:<24} {:>6} {:>10} {:>12}", "table", "files", "rows", "size");
                for (name, table) in &info.tables {
                    println!(
                        "{:<24} {:>6} {:>10} {:>12}",
                        name,
                        table.files,
                        table.rows,
                        mib(table.bytes)
                    );
                }
                println!();
                println!("{:<12} {:>8} {:>10}", "system", "episodes", "frames");
                for (system, count) in &info.systems {
                    let frames = info.system_frames.get(system).copied().unwrap_or(0);
                    println!("{system:<12} {count:>8} {frames:>10}");
                }
            }
        }
        StoreCommand::Files { version, table, sql } => {
            let table = table.as_deref().map(touchline_store::TableName::parse).transpose()?;
            let files = store.files(version, table.as_ref()).await?;
            match sql {
                Some(dialect) => {
                    let dialect = match dialect {
                        SqlArg::Duckdb => touchline_store::SqlDialect::DuckDb,
                        SqlArg::Spark => touchline_store::SqlDialect::Spark,
                    };
                    let deleted: Vec<String> = store
                        .snapshot(version)
                        .await?
                        .deleted_episodes()
                        .map(|(id, _)| id.to_string())
                        .collect();
                    print!("{}", touchline_store::sql_views(&files, &deleted, dialect));
                }
                None if context.json => print_json(&files)?,
                None => {
                    for file in &files {
                        println!("{}\t{}\t{}\t{}", file.table, file.rows, file.bytes, file.url);
                    }
                }
            }
        }
        StoreCommand::Log => {
            let log = store.log().await?;
            if context.json {
                print_json(&log)?;
            } else {
                for entry in &log {
                    let added: Vec<String> = entry
                        .added
                        .iter()
                        .map(|(table, (files, rows))| format!("{table} +{rows} rows/{files} files"))
                        .collect();
                    let mut removed = if entry.removed_files > 0 {
                        format!(", -{} files", entry.removed_files)
                    } else {
                        String::new()
                    };
                    if entry.edited_episodes > 0 {
                        removed.push_str(&format!(
                            "{}{} episodes edited",
                            if added.is_empty() { "" } else { ", " },
                            entry.edited_episodes
                        ));
                    }
                    println!(
                        "v{:<5} {}  {:<8} {}  [{}{}]",
                        entry.version,
                        entry.committed_at.format("%Y-%m-%d %H:%M:%S"),
                        format!("{:?}", entry.kind).to_lowercase(),
                        entry.message,
                        added.join(", "),
                        removed
                    );
                }
            }
        }
        StoreCommand::Verify { version } => {
            let report = store.verify(version).await?;
            if context.json {
                print_json(&json!({
                    "ok": report.ok(),
                    "versions": report.versions,
                    "files_checked": report.files_checked,
                    "bytes_checked": report.bytes_checked,
                    "problems": report.problems,
                }))?;
            } else {
                for problem in &report.problems {
                    println!("problem: {problem}");
                }
                println!(
                    "{}: {} versions, {} files, {} checked",
                    if report.ok() { "ok" } else { "FAILED" },
                    report.versions.len(),
                    report.files_checked,
                    mib(report.bytes_checked)
                );
            }
            if !report.ok() {
                if !context.json {
                    eprintln!("error: verify found {} problem(s)", report.problems.len());
                }
                return Ok(ExitCode::FAILURE);
            }
        }
        StoreCommand::Gc { grace, dry_run } => {
            let grace = Duration::from_secs(grace.unwrap_or(context.config.gc.grace_seconds));
            let report = store.gc(grace, dry_run).await?;
            if context.json {
                print_json(&report)?;
            } else {
                let verb = if dry_run { "would remove" } else { "removed" };
                for path in &report.removed {
                    println!("{verb} {path}");
                }
                println!(
                    "{verb} {} files ({}); {} referenced, {} unreferenced kept (younger than {}s)",
                    report.removed.len(),
                    mib(report.removed_bytes),
                    report.referenced_files,
                    report.kept_recent,
                    grace.as_secs()
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
