//! Where an export is written: refused over a non-empty directory (unless overwriting),
//! written under a temporary name beside it and renamed into place once complete.

use std::path::{Path, PathBuf};

use crate::error::{ExportError, Result};

/// Refuses an existing, non-empty output directory unless overwriting.
pub(crate) fn check_out(out: &Path, overwrite: bool) -> Result<()> {
    match std::fs::read_dir(out) {
        Ok(entries) => {
            let mut entries = entries;
            if entries.next().is_some() && !overwrite {
                return Err(ExportError::OutputExists { path: out.to_owned() });
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        // A file (a replay buffer's zip): refused like a non-empty directory.
        Err(_) if out.is_file() && !overwrite => Err(ExportError::OutputExists { path: out.to_owned() }),
        Err(_) if out.is_file() => Ok(()),
        Err(e) => Err(ExportError::io(out, "reading the output directory")(e)),
    }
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

/// Moves the finished export into place (replacing an earlier one only now).
pub(crate) fn publish(staging: &Path, out: &Path) -> Result<()> {
    if out.exists() {
        let old = staging.with_extension("replaced");
        std::fs::rename(out, &old).map_err(ExportError::io(out, "moving the earlier export aside"))?;
        std::fs::rename(staging, out).map_err(ExportError::io(out, "renaming the export into place"))?;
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
