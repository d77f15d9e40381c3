//! `touchline lineage PATH` (a checkpoint or export: its episodes and their sources) and
//! `touchline lineage --episode ID` (its source and upload, and what used it).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use touchline_store::{EpisodeId, Lineage, Snapshot, Store, UseKind, UseRecord};

use crate::Context;

#[derive(Debug, clap::Args)]
pub struct LineageArgs {
    /// A checkpoint folder (or a run's folder: its latest checkpoint), a CPM export, a LeRobot
    /// export folder or a UMI export zip.
    #[arg(required_unless_present = "episode", conflicts_with = "episode")]
    pub path: Option<PathBuf>,
    /// An episode of the store instead: the upload it came from and what used it.
    #[arg(long)]
    pub episode: Option<String>,
    /// The version to read (default: the latest; a path's lineage reads the version it names).
    #[arg(long)]
    pub version: Option<u64>,
}

pub async fn run(context: &Context, args: LineageArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    if let Some(id) = &args.episode {
        let snapshot = store.snapshot(args.version).await?;
        let lineage = snapshot.lineage(&EpisodeId::new(id.as_str())?).await?;
        if context.json {
            println!("{}", serde_json::to_string_pretty(&lineage)?);
            return Ok(ExitCode::SUCCESS);
        }
        let deleted = if lineage.deleted { " (deleted)" } else { "" };
        println!("episode {}{deleted}, version {}", lineage.episode, lineage.version);
        match &lineage.source {
            Some(s) => println!(
                "  source {} sha256 {} (ingested in version {}){}",
                s.name,
                s.sha256,
                s.added_in,
                upload_words(s)
            ),
            None => println!("  source: not recorded"),
        }
        if lineage.used_by.is_empty() {
            println!("  used by: no checkpoint or export registered with this store");
        }
        for used in &lineage.used_by {
            println!("  used by {}", use_words(used));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let Some(path) = &args.path else {
        anyhow::bail!("lineage: give a checkpoint or export PATH, or --episode ID");
    };
    let (kind, lineage) = artifact(path).await?;
    let Some(lineage) = lineage else {
        anyhow::bail!(
            "{}: a {} that records no lineage (written by a build before lineage, or trained over HTTP)",
            path.display(),
            kind.as_str().replace('_', " ")
        );
    };
    if lineage.store != store.location() {
        eprintln!(
            "note: {} was made from the store at {}; reading its episodes in {}",
            path.display(),
            lineage.store,
            store.location()
        );
    }
    let snapshot = store
        .snapshot(Some(lineage.version))
        .await
        .with_context(|| format!("{}: version {} of its store", path.display(), lineage.version))?;
    print_artifact(context, path, kind, &lineage, &snapshot).await
}

/// The kind and lineage of the checkpoint or export at `path`.
async fn artifact(path: &Path) -> anyhow::Result<(UseKind, Option<Lineage>)> {
    let owned = path.to_owned();
    let found = touchline_store::spawn_cpu("reading a lineage", move || -> anyhow::Result<_> {
        if let Some(found) = touchline_train::artifact_lineage(&owned)? {
            return Ok(Some((found.kind, found.lineage)));
        }
        Ok(touchline_export::export_lineage(&owned)?)
    })
    .await??;
    found.ok_or_else(|| {
        anyhow::anyhow!(
            "{}: not a checkpoint (checkpoint.json, or a run's checkpoints/latest), a CPM export (cpm.json), a LeRobot export (meta/info.json) or a UMI export (.zip)",
            path.display()
        )
    })
}

async fn print_artifact(
    context: &Context,
    path: &Path,
    kind: UseKind,
    lineage: &Lineage,
    snapshot: &Snapshot,
) -> anyhow::Result<ExitCode> {
    // As recorded: an episode deleted since still has its source.
    let recorded = snapshot.as_recorded();
    let mut rows = Vec::with_capacity(lineage.episodes.len());
    for id in &lineage.episodes {
        let record = recorded.episode(id).await?;
        let source = snapshot.manifest().source(&record.source_sha256).cloned();
        rows.push(serde_json::json!({
            "episode": id, "system": record.system, "deleted": snapshot.is_deleted(id),
            "source_name": record.source_name, "source_sha256": record.source_sha256,
            "upload": source.and_then(|s| s.upload),
        }));
    }
    if context.json {
        let doc = serde_json::json!({"path": path, "kind": kind, "lineage": lineage, "episodes": rows});
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{} ({}): {} episodes of version {} of {}{}",
        path.display(),
        kind.as_str().replace('_', " "),
        lineage.episodes.len(),
        lineage.version,
        lineage.store,
        lineage
            .spec_sha256
            .as_deref()
            .map(|s| format!(", spec sha256 {s}"))
            .unwrap_or_default()
    );
    for row in &rows {
        let text = |k: &str| row[k].as_str().unwrap_or_default().to_owned();
        let upload = match row["upload"].as_object() {
            Some(u) => format!(
                ", upload {} by {}",
                u.get("id").and_then(|v| v.as_str()).unwrap_or_default(),
                u.get("uploader").and_then(|v| v.as_str()).unwrap_or_default()
            ),
            None => String::new(),
        };
        let deleted = if row["deleted"].as_bool() == Some(true) {
            " (deleted since)"
        } else {
            ""
        };
        let sha = text("source_sha256");
        println!(
            "  {}{deleted}: {} sha256 {}{upload}",
            text("episode"),
            text("source_name"),
            sha.get(..12).unwrap_or(&sha)
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn upload_words(source: &touchline_store::SourceRecord) -> String {
    source
        .upload
        .as_ref()
        .map(|u| format!(", upload {} by {}", u.id, u.uploader))
        .unwrap_or_else(|| ", ingested from the command line".into())
}

fn use_words(used: &UseRecord) -> String {
    format!(
        "{} at {}{} (version {}, registered {})",
        used.kind.as_str().replace('_', " "),
        used.location,
        used.detail.as_deref().map(|d| format!(", {d}")).unwrap_or_default(),
        used.lineage.version,
        used.registered_at.format("%Y-%m-%d %H:%M UTC")
    )
}

/// Registers a CPM export or imported checkpoint with the store its lineage names, where that
/// is the store this command opened; says so where not.
pub async fn register(context: &Context, kind: UseKind, location: &Path, lineage: Option<Lineage>) {
    let Some(lineage) = lineage else { return };
    let store: Store = match context.open_store().await {
        Ok(store) if store.location() == lineage.store => store,
        _ => {
            eprintln!(
                "note: not registered with the store at {} (give --store {} to register it)",
                lineage.store, lineage.store
            );
            return;
        }
    };
    let location = std::path::absolute(location).unwrap_or_else(|_| location.to_owned());
    let record = UseRecord::new(kind, location.display().to_string(), lineage);
    if let Err(e) = store.register_use(&record).await {
        eprintln!(
            "note: not registered with the store: {}",
            touchline_store::error_line(&e)
        );
    }
}
