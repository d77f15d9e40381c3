//! The lineage a checkpoint or a CPM export records: which store, version, episodes and spec
//! it was trained from (`touchline lineage PATH`).

use std::path::{Path, PathBuf};

use touchline_store::{Lineage, UseKind};

use crate::cpm_export::CPM_CONFIG_FILE;
use crate::error::{Result, TrainError};
use crate::trainer::Trainer;

/// A checkpoint or CPM export's record of the data it came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArtifactLineage {
    /// A checkpoint, an imported checkpoint (no optimiser state) or a CPM export.
    pub kind: UseKind,
    /// The checkpoint folder (a run's latest where a run folder was named) or export folder.
    pub path: PathBuf,
    /// The optimiser step.
    pub step: u64,
    /// What it records (none: a checkpoint of a build before lineage, or a run over HTTP).
    pub lineage: Option<Lineage>,
}

fn bad(path: &Path, reason: impl Into<String>) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// The step folder `path` names: itself (`checkpoint.json`), a checkpoints folder's `latest`,
/// or a run folder's `checkpoints/latest`.
fn step_folder(path: &Path) -> Option<PathBuf> {
    if path.join("checkpoint.json").is_file() {
        return Some(path.to_owned());
    }
    [path.to_owned(), path.join("checkpoints")].into_iter().find_map(|dir| {
        let name = std::fs::read_to_string(dir.join("latest")).ok()?;
        let step = dir.join(name.trim());
        step.join("checkpoint.json").is_file().then_some(step)
    })
}

/// The lineage of the checkpoint or CPM export at `path`; none where `path` is neither.
pub fn artifact_lineage(path: &Path) -> Result<Option<ArtifactLineage>> {
    if let Some(step) = step_folder(path) {
        let (meta, _) = Trainer::read_meta(&step)?;
        let kind = if step.join("optimizer.bpk").is_file() {
            UseKind::Checkpoint
        } else {
            UseKind::ImportedCheckpoint
        };
        return Ok(Some(ArtifactLineage {
            kind,
            path: step,
            step: meta.state.step,
            lineage: meta.lineage,
        }));
    }
    let config = path.join(CPM_CONFIG_FILE);
    if !config.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&config).map_err(|source| TrainError::Io {
        path: config.clone(),
        source,
    })?;
    let doc: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| bad(&config, format!("not a CPM export's cpm.json: {e}")))?;
    let checkpoint = doc.get("checkpoint");
    let lineage = checkpoint
        .and_then(|c| c.get("lineage"))
        .filter(|l| !l.is_null())
        .map(|l| serde_json::from_value::<Lineage>(l.clone()))
        .transpose()
        .map_err(|e| bad(&config, format!("checkpoint.lineage: {e}")))?;
    let step = checkpoint
        .and_then(|c| c.get("step"))
        .and_then(serde_json::Value::as_u64)
        .unwrap_or(0)
        + doc
            .get("trained_steps")
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(0);
    Ok(Some(ArtifactLineage {
        kind: UseKind::CpmExport,
        path: path.to_owned(),
        step,
        lineage,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_that_is_no_checkpoint_or_export_has_no_lineage_and_a_broken_one_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(artifact_lineage(dir.path()).unwrap(), None);
        std::fs::write(dir.path().join(CPM_CONFIG_FILE), b"{not json").unwrap();
        let err = artifact_lineage(dir.path()).unwrap_err().to_string();
        assert!(err.contains("cpm.json"), "{err}");
        std::fs::write(
            dir.path().join(CPM_CONFIG_FILE),
            br#"{"checkpoint": {"step": 40, "lineage": {"store": "/s", "version": 3, "episodes": ["tacumi-000000000000-000"]}}, "trained_steps": 2}"#,
        )
        .unwrap();
        let found = artifact_lineage(dir.path()).unwrap().unwrap();
        assert_eq!((found.kind, found.step), (UseKind::CpmExport, 42));
        assert_eq!(found.lineage.unwrap().version, 3);
    }
}
