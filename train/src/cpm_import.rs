//! A CPM trained elsewhere (PyTorch, from a `touchline export cpm` folder) back as a
//! checkpoint (`touchline import cpm`) that `score`, `viz --checkpoint` and `export cpm` read.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use serde::Deserialize;

use crate::cpm_export::{CPM_CONFIG_FILE, CPM_EXPORT_VERSION, CPM_WEIGHTS_FILE};
use crate::error::{Result, TrainError};
use crate::trainer::{CheckpointMeta, TrainConfig, TrainState, Trainer};
use crate::weights::{SamePaths, WeightFile};

/// What `import_cpm` reads of `cpm.json`.
#[derive(Debug, Deserialize)]
struct ImportDocument {
    format: String,
    format_version: u32,
    train: TrainConfig,
    #[serde(default)]
    normalizer: Option<touchline_transforms::FittedNormalizer>,
    #[serde(default)]
    checkpoint: Option<ImportedFrom>,
    /// Optimiser steps taken since the export (a PyTorch run's, `Cpm.save_export`).
    #[serde(default)]
    trained_steps: u64,
}

#[derive(Debug, Deserialize)]
struct ImportedFrom {
    step: u64,
    store_version: Option<u64>,
    #[serde(default)]
    lineage: Option<touchline_store::Lineage>,
}

fn bad(path: &Path, reason: impl Into<String>) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Writes the export folder `export` (its `model.safetensors` loaded into the model its
/// `cpm.json` describes: every tensor there, of the right shape) as the checkpoint folder
/// `out/step-NNNNNNNN` (the exported checkpoint's step plus `trained_steps`), with the run's
/// configuration and normaliser. The checkpoint has no optimiser state: it scores, visualises
/// and exports, and does not resume a touchline run. Returns its folder.
pub fn import_cpm(export: &Path, out: &Path) -> Result<PathBuf> {
    let config_path = export.join(CPM_CONFIG_FILE);
    let bytes = std::fs::read(&config_path).map_err(|source| TrainError::Io {
        path: config_path.clone(),
        source,
    })?;
    let doc: ImportDocument =
        serde_json::from_slice(&bytes).map_err(|e| bad(&config_path, format!("not a CPM export's cpm.json: {e}")))?;
    if doc.format != "touchline-cpm" || doc.format_version != CPM_EXPORT_VERSION {
        return Err(bad(
            &config_path,
            format!(
                "format {} version {}, expected touchline-cpm version {CPM_EXPORT_VERSION}",
                doc.format, doc.format_version
            ),
        ));
    }
    let device = Device::flex();
    let weights = WeightFile::open(&export.join(CPM_WEIGHTS_FILE))?;
    let model = weights.load(doc.train.cpm.init(&device)?, &SamePaths::default())?;
    let (step, store_version, lineage) = doc
        .checkpoint
        .map_or((0, None, None), |c| (c.step, c.store_version, c.lineage));
    let meta = CheckpointMeta {
        config: doc.train,
        state: TrainState {
            step: step + doc.trained_steps,
            ..TrainState::default()
        },
        store_version,
        normalizer: doc.normalizer,
        lineage,
    };
    Trainer::write_model_checkpoint(&model, &meta, out)
}

/// A checkpoint folder's run configuration and model (inference: no optimiser state read).
pub fn load_checkpoint(dir: &Path, device: &Device) -> Result<(TrainConfig, crate::Cpm)> {
    let (config, model, _) = Trainer::load_model(dir, device)?;
    Ok((config, model))
}
