//! A checkpoint as PyTorch reads it (`touchline export cpm`): the model's parameters as a
//! `state_dict` in safetensors, under the names of the PyTorch twin
//! (`train/fixtures/cpm_reference.py`: burn's parameter paths with PyTorch's leaf names,
//! `Linear` weights `[out, in]`), and what a PyTorch user needs beside them to feed it as the
//! trainer fed it, in one JSON document (docs/CPM_EXPORT.md).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::prelude::*;
use serde::Serialize;

use crate::error::{Result, TrainError};
use crate::trainer::Trainer;
use crate::weights::{SamePaths, torch_tensors, write_safetensors};

/// The tensors' file in an export.
pub const CPM_WEIGHTS_FILE: &str = "model.safetensors";
/// The configuration's file in an export.
pub const CPM_CONFIG_FILE: &str = "cpm.json";
/// The layout of `cpm.json` (raised when its meaning changes).
pub const CPM_EXPORT_VERSION: u32 = 1;

/// What `export_cpm` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct CpmExport {
    /// The export folder.
    pub out: PathBuf,
    /// Tensors written.
    pub tensors: usize,
    /// Parameters (values) written.
    pub parameters: usize,
    /// The sha256 of the checkpoint's `checkpoint.json`, which `cpm.json` names too (none
    /// for a model exported from memory).
    pub checkpoint_sha256: Option<String>,
    /// The data the checkpoint was trained on, as it records it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lineage: Option<touchline_store::Lineage>,
}

/// `cpm.json`: the model's configuration, the action normaliser and pair spec of its batches,
/// and which checkpoint it came from.
#[derive(Debug, Serialize)]
struct CpmDocument<'a> {
    format: &'static str,
    format_version: u32,
    /// The burn model's configuration (widths, layers, streams, temperature bounds).
    cpm: &'a crate::CpmConfig,
    /// `a_n = scale * a + offset` per action value, as the batches were normalised.
    normalizer: Option<&'a touchline_transforms::FittedNormalizer>,
    /// The pair spec (chunk, rotation convention, action space, streams, the frozen encoders
    /// the streams were embedded by).
    spec: &'a touchline_transforms::PairSpec,
    checkpoint: Option<&'a CheckpointIdentity>,
    /// The whole run configuration (the two above and the optimiser's), for `touchline import
    /// cpm` to write a checkpoint of the same run.
    train: &'a crate::TrainConfig,
    /// The tensors' file and how its names are made.
    weights: WeightsIdentity,
}

/// Which checkpoint an export came from (`cpm.json`'s `checkpoint`).
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointIdentity {
    /// The checkpoint folder.
    pub path: String,
    /// The sha256 of its `checkpoint.json`.
    pub sha256: String,
    /// Its optimiser step.
    pub step: u64,
    /// The store version it was trained from.
    pub store_version: Option<u64>,
    /// The data it was trained on (store, version, episodes, spec hash), where recorded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lineage: Option<touchline_store::Lineage>,
}

/// What an export is made of: the model, the configuration of its run, the action normaliser
/// of its batches, and the checkpoint it came from (none for a model made in memory).
#[derive(Debug, Clone, Copy)]
pub struct CpmExportSource<'a> {
    /// The model.
    pub model: &'a crate::Cpm,
    /// Its run's configuration (the model's and the pair spec).
    pub config: &'a crate::TrainConfig,
    /// The batches' action normaliser.
    pub normalizer: Option<&'a touchline_transforms::FittedNormalizer>,
    /// Where it came from.
    pub checkpoint: Option<&'a CheckpointIdentity>,
}

#[derive(Debug, Serialize)]
struct WeightsIdentity {
    file: &'static str,
    naming: &'static str,
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes the checkpoint folder `checkpoint` as `out/model.safetensors` and `out/cpm.json`
/// ([`write_cpm_export`]).
pub fn export_cpm(checkpoint: &Path, out: &Path) -> Result<CpmExport> {
    let (meta, sha256) = Trainer::read_meta(checkpoint)?;
    let model = Trainer::read_model(&meta, checkpoint, &Device::flex())?;
    let identity = CheckpointIdentity {
        path: checkpoint.display().to_string(),
        sha256,
        step: meta.state.step,
        store_version: meta.store_version,
        lineage: meta.lineage.clone(),
    };
    write_cpm_export(
        &CpmExportSource {
            model: &model,
            config: &meta.config,
            normalizer: meta.normalizer.as_ref(),
            checkpoint: Some(&identity),
        },
        out,
    )
}

/// Writes `source` as `out/model.safetensors` and `out/cpm.json`. `out` must not exist or be
/// empty; the files are written under a temporary name and renamed, so that a crash leaves
/// no export that looks complete.
pub fn write_cpm_export(source: &CpmExportSource<'_>, out: &Path) -> Result<CpmExport> {
    if std::fs::read_dir(out).is_ok_and(|mut entries| entries.next().is_some()) {
        return Err(TrainError::Checkpoint {
            path: out.to_path_buf(),
            reason: "the export folder exists and is not empty".into(),
        });
    }
    let tensors = torch_tensors(source.model, &SamePaths::default())?;
    let parameters = tensors.iter().map(|(_, _, v)| v.len()).sum();
    let partial = out.with_extension("partial");
    let _ = std::fs::remove_dir_all(&partial);
    std::fs::create_dir_all(&partial).map_err(io_error(&partial))?;
    // One entry: safetensors writes the header's metadata from a HashMap, in no fixed order,
    // and the same checkpoint should always give the same bytes (cpm.json says the rest).
    let header = HashMap::from([("format".to_owned(), "pt".to_owned())]);
    write_safetensors(&partial.join(CPM_WEIGHTS_FILE), &tensors, Some(header))?;
    let document = CpmDocument {
        format: "touchline-cpm",
        format_version: CPM_EXPORT_VERSION,
        cpm: &source.config.cpm,
        normalizer: source.normalizer,
        spec: &source.config.spec,
        checkpoint: source.checkpoint,
        train: source.config,
        weights: WeightsIdentity {
            file: CPM_WEIGHTS_FILE,
            naming: "burn parameter paths with PyTorch's leaf names (LayerNorm gamma/beta as weight/bias), Linear weights [out, in]",
        },
    };
    let config_path = partial.join(CPM_CONFIG_FILE);
    let json = serde_json::to_vec_pretty(&document).map_err(|e| TrainError::Checkpoint {
        path: config_path.clone(),
        reason: e.to_string(),
    })?;
    std::fs::write(&config_path, json).map_err(io_error(&config_path))?;
    if out.exists() {
        std::fs::remove_dir(out).map_err(io_error(out))?;
    }
    std::fs::rename(&partial, out).map_err(io_error(out))?;
    Ok(CpmExport {
        out: out.to_path_buf(),
        tensors: tensors.len(),
        parameters,
        checkpoint_sha256: source.checkpoint.map(|c| c.sha256.clone()),
        lineage: source.checkpoint.and_then(|c| c.lineage.clone()),
    })
}
