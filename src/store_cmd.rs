//! `touchline store init|info|log|files|verify|gc|compact`.

use std::process::ExitCode;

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
    /// Delete data files that no retained version references (versions replaced longer ago
    /// than the retention expire first; docs/CURATION.md).
    Gc(crate::compact_cmd::GcArgs),
    /// Rewrite the files whose rows are mostly deleted episodes' without them, as a commit.
    Compact(crate::compact_cmd::CompactArgs),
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
                println!("{:<12} {:>8} {:>10} {:>12}", "system", "episodes", "frames", "size");
                let sizes = &info.sizes;
                for (system, count) in &info.systems {
                    let frames = info.system_frames.get(system).copied().unwrap_or(0);
                    let bytes = mib(sizes.per_system.get(system).copied().unwrap_or(0));
                    println!("{system:<12} {count:>8} {frames:>10} {bytes:>12}");
                }
                println!();
                for (operator, bytes) in &sizes.per_operator {
                    println!("operator {operator:<22} {:>12}", mib(*bytes));
                }
                println!(
                    "training copies (media/*) {}, recorded video (video/*) {}, recordings as ingested {} ({} of {} sources sized)",
                    mib(sizes.training_copy_bytes),
                    mib(sizes.recorded_video_bytes),
                    mib(sizes.source_bytes),
                    sizes.sources_sized,
                    info.sources
                );
                println!(
                    "deleted episodes: {} ({}, kept until compaction)",
                    info.deleted_episodes,
                    mib(sizes.deleted_bytes)
                );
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
                    let expired = if entry.expired {
                        "  (expired: past the retention, gc frees its data)"
                    } else {
                        ""
                    };
                    println!(
                        "v{:<5} {}  {:<8} {}  [{}{}]{expired}",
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
        StoreCommand::Gc(args) => return crate::compact_cmd::gc(context, args).await,
        StoreCommand::Compact(args) => return crate::compact_cmd::compact(context, args).await,
    }
    Ok(ExitCode::SUCCESS)
}
