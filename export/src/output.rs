//! Where an export is written: refused over a non-empty directory (unless overwriting),
//! written under a temporary name beside it and renamed into place once complete.

use std::path::{Path, PathBuf};

use crate::error::{ExportError, Result};

/// What an export writes at its output path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum OutputKind {
    /// A directory (a LeRobot dataset, with meta/info.json).
    Dataset,
    /// One file (a replay buffer's zip).
    ZipFile,
}

/// Refuses an output that exists and holds something, unless overwriting; and even then
/// anything that is not an earlier export of the same kind, and any path that holds the
/// store or lies inside it.
pub(crate) fn check_out(out: &Path, overwrite: bool, kind: OutputKind, store: &touchline_store::Store) -> Result<()> {
    if store.is_local() {
        let root = std::fs::canonicalize(store.location()).unwrap_or_else(|_| PathBuf::from(store.location()));
        let parent = out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let resolved = std::fs::canonicalize(out)
            .or_else(|_| std::fs::canonicalize(parent).map(|p| p.join(out.file_name().unwrap_or_default())));
        if let Ok(resolved) = resolved
            && (root.starts_with(&resolved) || resolved.starts_with(&root))
        {
            return Err(ExportError::OutputIsStore {
                path: out.to_owned(),
                store: root,
            });
        }
    }
    let existing = match std::fs::symlink_metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(ExportError::io(out, "reading the output")(e)),
        Ok(m) => m,
    };
    let empty_dir = existing.is_dir()
        && std::fs::read_dir(out)
            .map_err(ExportError::io(out, "reading the output directory"))?
            .next()
            .is_none();
    if empty_dir && kind == OutputKind::Dataset {
        return Ok(());
    }
    let earlier_export = match kind {
        OutputKind::Dataset => existing.is_dir() && out.join("meta/info.json").is_file(),
        OutputKind::ZipFile => existing.is_file(),
    };
    if overwrite && earlier_export {
        return Ok(());
    }
    if overwrite {
        return Err(ExportError::NotAnExport {
            path: out.to_owned(),
            expected: match kind {
                OutputKind::Dataset => "a LeRobot dataset (a directory with meta/info.json)",
                OutputKind::ZipFile => "a file (an earlier replay buffer)",
            },
        });
    }
    Err(ExportError::OutputExists { path: out.to_owned() })
}

/// A free path beside `out` to write into (an earlier partial export of this process removed).
pub(crate) fn staging_path(out: &Path) -> Result<PathBuf> {
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(ExportError::io(parent, "creating the output's parent"))?;
    let name = out
        .file_name()
        .map_or_else(|| "export".into(), |n| n.to_string_lossy().into_owned());
    remove_stale(parent, &name);
    let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
    remove(&staging).map_err(ExportError::io(&staging, "removing an earlier partial export"))?;
    Ok(staging)
}

/// A fresh directory beside `out` to write into.
pub(crate) fn staging_dir(out: &Path) -> Result<PathBuf> {
    let staging = staging_path(out)?;
    std::fs::create_dir(&staging).map_err(ExportError::io(&staging, "creating the staging directory"))?;
    Ok(staging)
}

/// Removes a file or a directory tree; nothing there is fine.
pub(crate) fn remove(path: &Path) -> std::io::Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => std::fs::remove_dir_all(path),
        Ok(_) => std::fs::remove_file(path),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e),
    }
}

/// Removes what killed exports of `name` left beside it: `.<name>.partial-<pid>` and
/// `.<name>.replaced-<pid>` of processes that no longer run (Linux's /proc tells; elsewhere
/// nothing is removed).
fn remove_stale(parent: &Path, name: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    for entry in entries.flatten() {
        let file = entry.file_name().to_string_lossy().into_owned();
        let pid = [".partial-", ".replaced-"].iter().find_map(|tag| {
            file.strip_prefix(&format!(".{name}{tag}"))
                .and_then(|pid| pid.parse::<u32>().ok())
        });
        if let Some(pid) = pid
            && pid != std::process::id()
            && !Path::new(&format!("/proc/{pid}")).exists()
        {
            let _ = remove(&entry.path());
        }
    }
}

/// Moves the finished export into place, replacing an earlier one only now; if the new one
/// cannot be moved in, the earlier one is moved back.
pub(crate) fn publish(staging: &Path, out: &Path) -> Result<()> {
    if std::fs::symlink_metadata(out).is_ok() {
        let name = out
            .file_name()
            .map_or_else(|| "export".into(), |n| n.to_string_lossy().into_owned());
        let parent = staging.parent().unwrap_or(Path::new("."));
        let old = parent.join(format!(".{name}.replaced-{}", std::process::id()));
        remove(&old).map_err(ExportError::io(&old, "removing an earlier replaced export"))?;
        std::fs::rename(out, &old).map_err(ExportError::io(out, "moving the earlier export aside"))?;
        if let Err(e) = std::fs::rename(staging, out) {
            let _ = std::fs::rename(&old, out);
            return Err(ExportError::io(out, "renaming the export into place")(e));
        }
        remove(&old).map_err(ExportError::io(&old, "removing the earlier export"))?;
        return Ok(());
    }
    std::fs::rename(staging, out).map_err(ExportError::io(out, "renaming the export into place"))
}

pub(crate) fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries
        .flatten()
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_bytes(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}
