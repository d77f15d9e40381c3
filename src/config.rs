//! `touchline.toml` and its environment overrides.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Deserialize;

/// The whole configuration file. Every section is optional.
#[derive(Debug, Default, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub store: StoreConfig,
    #[serde(default)]
    pub gc: GcConfig,
    /// Frame clock, gap policy, calibration and topic maps of ingest.
    #[serde(default)]
    pub ingest: touchline_ingest::IngestConfig,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreConfig {
    /// Directory of the store.
    pub path: PathBuf,
}

impl Default for StoreConfig {
    fn default() -> Self {
        StoreConfig {
            path: PathBuf::from("touchline-store"),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GcConfig {
    /// Unreferenced files younger than this are kept (a commit may still be on its way).
    pub grace_seconds: u64,
}

impl Default for GcConfig {
    fn default() -> Self {
        GcConfig { grace_seconds: 3600 }
    }
}

/// The file named by `--config`/`TOUCHLINE_CONFIG`, else `./touchline.toml` if it exists,
/// else the defaults.
pub fn load(explicit: Option<&Path>) -> anyhow::Result<Config> {
    let path = match explicit {
        Some(path) => Some(path.to_owned()),
        None => Some(PathBuf::from("touchline.toml")).filter(|p| p.exists()),
    };
    let Some(path) = path else {
        return Ok(Config::default());
    };
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading config {}", path.display()))?;
    let config: Config = toml::from_str(&text).with_context(|| format!("config {}", path.display()))?;
    Ok(config)
}
