//! The lineage an export records (`touchline lineage PATH`): a LeRobot export's
//! `meta/touchline.json`, a UMI replay buffer's `.zattrs` `touchline` entry.

use std::io::Read as _;
use std::path::Path;

use touchline_store::{EpisodeId, Lineage, UseKind};

use crate::error::{ExportError, Result};
use crate::lerobot::LINEAGE_FILE;

fn bad(path: &Path, field: &'static str, reason: impl ToString) -> ExportError {
    ExportError::BadLineage {
        path: path.to_owned(),
        field,
        reason: reason.to_string(),
    }
}

/// The kind and lineage of the export at `path`: a LeRobot dataset folder or a UMI replay
/// buffer zip; none where `path` is neither. An export of a build before lineage has a kind
/// and no lineage.
pub fn export_lineage(path: &Path) -> Result<Option<(UseKind, Option<Lineage>)>> {
    let file = path.join(LINEAGE_FILE);
    if file.is_file() {
        let bytes = std::fs::read(&file).map_err(ExportError::io(&file, "reading the lineage"))?;
        let doc: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| bad(&file, "lineage", e))?;
        let lineage = serde_json::from_value(doc.get("lineage").cloned().unwrap_or_default())
            .map_err(|e| bad(&file, "lineage", e))?;
        return Ok(Some((UseKind::LerobotExport, Some(lineage))));
    }
    if path.join("meta/info.json").is_file() {
        return Ok(Some((UseKind::LerobotExport, None)));
    }
    if !path.is_file() || path.extension().is_none_or(|e| e != "zip") {
        return Ok(None);
    }
    let zip = std::fs::File::open(path).map_err(ExportError::io(path, "opening the replay buffer"))?;
    let mut archive = zip::ZipArchive::new(zip).map_err(|e| bad(path, "zip", e))?;
    let Ok(entry) = archive.by_name(".zattrs") else {
        return Ok(None);
    };
    let mut text = String::new();
    entry
        .take(1 << 24)
        .read_to_string(&mut text)
        .map_err(ExportError::io(path, "reading .zattrs"))?;
    let attrs: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(path, ".zattrs", e))?;
    let Some(touchline) = attrs.get("touchline") else {
        return Ok(None);
    };
    let (Some(store), Some(version)) = (
        touchline.get("store").and_then(serde_json::Value::as_str),
        touchline.get("version").and_then(serde_json::Value::as_u64),
    ) else {
        return Ok(Some((UseKind::UmiExport, None)));
    };
    let episodes = touchline
        .get("episode_ids")
        .and_then(serde_json::Value::as_array)
        .ok_or_else(|| bad(path, ".zattrs touchline.episode_ids", "expected a list of episode ids"))?
        .iter()
        .map(|id| {
            id.as_str()
                .ok_or_else(|| bad(path, ".zattrs touchline.episode_ids", "expected strings"))
                .and_then(|id| EpisodeId::new(id).map_err(|e| bad(path, ".zattrs touchline.episode_ids", e)))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Some((
        UseKind::UmiExport,
        Some(Lineage {
            store: store.to_owned(),
            version,
            episodes,
            spec_sha256: None,
        }),
    )))
}
