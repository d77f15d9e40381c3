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
    /// The dataset service: database, service directory, limits, timeouts.
    #[serde(default)]
    pub service: touchline_api::ServiceConfig,
}

#[derive(Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreConfig {
    /// Directory of the store, or `s3://bucket/prefix`.
    pub path: PathBuf,
    /// S3 endpoint (a server other than AWS), e.g. `http://s3.lab:9000`.
    #[serde(default)]
    pub endpoint: Option<String>,
    /// The bucket's region.
    #[serde(default)]
    pub region: Option<String>,
    /// AWS shared-credentials profile.
    #[serde(default)]
    pub profile: Option<String>,
    /// Plain HTTP (implied by an `http://` endpoint).
    #[serde(default)]
    pub allow_http: Option<bool>,
    /// Static keys (prefer the environment or a profile).
    #[serde(default)]
    pub access_key_id: Option<String>,
    #[serde(default)]
    pub secret_access_key: Option<String>,
}

impl std::fmt::Debug for StoreConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreConfig")
            .field("path", &self.path)
            .field("s3", &self.s3())
            .finish()
    }
}

impl StoreConfig {
    /// The S3 keys of the section.
    pub fn s3(&self) -> touchline_store::S3Settings {
        touchline_store::S3Settings {
            endpoint: self.endpoint.clone(),
            region: self.region.clone(),
            profile: self.profile.clone(),
            allow_http: self.allow_http,
            access_key_id: self.access_key_id.clone(),
            secret_access_key: self.secret_access_key.clone(),
        }
    }
}

impl Default for StoreConfig {
    fn default() -> Self {
        StoreConfig {
            path: PathBuf::from("touchline-store"),
            endpoint: None,
            region: None,
            profile: None,
            allow_http: None,
            access_key_id: None,
            secret_access_key: None,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GcConfig {
    /// Unreferenced files younger than this are kept (a commit may still be on its way).
    pub grace_seconds: u64,
    /// How long a version replaced by a later commit stays readable, in days (30; absent in
    /// the file: 30; `store gc --retention forever` keeps every version).
    #[serde(default = "default_retention_days")]
    pub retention_days: Option<f64>,
}

fn default_retention_days() -> Option<f64> {
    Some(touchline_store::DEFAULT_RETENTION.as_secs_f64() / 86_400.0)
}

impl Default for GcConfig {
    fn default() -> Self {
        GcConfig {
            grace_seconds: 3600,
            retention_days: default_retention_days(),
        }
    }
}

/// Prefix of environment overrides: `TOUCHLINE__INGEST__MAX_GAP_S=0.25` sets `[ingest] max_gap_s`.
const ENV_PREFIX: &str = "TOUCHLINE__";

/// The file named by `--config`/`TOUCHLINE_CONFIG`, else `./touchline.toml` if it exists,
/// else the defaults; then `TOUCHLINE__SECTION__KEY` environment overrides.
pub fn load(explicit: Option<&Path>) -> anyhow::Result<Config> {
    let path = match explicit {
        Some(path) => Some(path.to_owned()),
        None => Some(PathBuf::from("touchline.toml")).filter(|p| p.exists()),
    };
    let (mut table, origin) = match &path {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
            let table: toml::Table = toml::from_str(&text).with_context(|| format!("config {}", path.display()))?;
            (table, path.display().to_string())
        }
        None => (toml::Table::new(), "defaults".to_owned()),
    };
    let overrides: Vec<(String, String)> = std::env::vars().filter(|(k, _)| k.starts_with(ENV_PREFIX)).collect();
    apply_overrides(&mut table, &overrides)?;
    let config: Config = toml::Value::Table(table)
        .try_into()
        .with_context(|| format!("config {origin} with {} environment override(s)", overrides.len()))?;
    Ok(config)
}

/// Sets `a.b.c` from `TOUCHLINE__A__B__C`; the value is parsed as TOML (number, bool,
/// array), else taken as a string.
fn apply_overrides(table: &mut toml::Table, overrides: &[(String, String)]) -> anyhow::Result<()> {
    for (key, raw) in overrides {
        let path: Vec<String> = key[ENV_PREFIX.len()..].split("__").map(str::to_lowercase).collect();
        let Some((last, parents)) = path.split_last() else {
            continue;
        };
        let mut node = &mut *table;
        for part in parents {
            let entry = node
                .entry(part.clone())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            node = entry
                .as_table_mut()
                .ok_or_else(|| anyhow::anyhow!("{key}: `{part}` is not a section"))?;
        }
        let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.clone()));
        node.insert(last.clone(), value);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn environment_overrides_set_nested_keys_with_types() {
        let mut table: toml::Table = toml::from_str("[gc]\ngrace_seconds = 5\n").unwrap_or_default();
        let overrides = vec![
            ("TOUCHLINE__GC__GRACE_SECONDS".to_owned(), "60".to_owned()),
            ("TOUCHLINE__INGEST__MAX_GAP_S".to_owned(), "0.25".to_owned()),
            ("TOUCHLINE__INGEST__TASK".to_owned(), "lock opening".to_owned()),
        ];
        apply_overrides(&mut table, &overrides).unwrap_or_default();
        let config: Config = toml::Value::Table(table).try_into().unwrap_or_default();
        assert_eq!(config.gc.grace_seconds, 60);
        assert_eq!(config.ingest.max_gap_s, 0.25);
        assert_eq!(config.ingest.task.as_deref(), Some("lock opening"));
    }
}
