//! Where a store lives: a local directory or an S3 bucket and prefix, and how to reach S3
//! (endpoint, region, credentials from the AWS environment variables or a shared-credentials
//! profile). Opening an S3 store checks that the server honours conditional puts, which the
//! commit protocol is built on (`store::remote`).

use std::path::{Path, PathBuf};

use object_store::aws::{AmazonS3Builder, S3ConditionalPut};
use serde::Deserialize;

use crate::error::{Result, StoreError};

/// A store's location as the user writes it: `s3://bucket/prefix` or a directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoreLocation {
    /// A directory on this machine.
    Local(PathBuf),
    /// Objects under `prefix` (no leading or trailing `/`; may be empty) of an S3 bucket.
    S3 {
        /// The bucket's name.
        bucket: String,
        /// The key prefix the store's objects sit under.
        prefix: String,
    },
}

impl StoreLocation {
    /// Parses `s3://bucket[/prefix]`; anything else is a local path.
    pub fn parse(text: &str) -> Result<Self> {
        let Some(rest) = text.strip_prefix("s3://") else {
            if text.contains("://") {
                return Err(StoreError::invalid(
                    "store",
                    "a directory or s3://bucket/prefix",
                    text.to_owned(),
                ));
            }
            return Ok(StoreLocation::Local(PathBuf::from(text)));
        };
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        let valid_bucket = (3..=63).contains(&bucket.len())
            && bucket
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'.');
        if !valid_bucket {
            return Err(StoreError::invalid(
                "store",
                "an S3 bucket name of 3 to 63 lower-case letters, digits, '-' or '.' after s3://",
                text.to_owned(),
            ));
        }
        let prefix = prefix.trim_matches('/').to_owned();
        if prefix.split('/').any(|part| part == "." || part == "..") || prefix.contains("//") {
            return Err(StoreError::invalid(
                "store",
                "an S3 prefix without empty, '.' or '..' parts",
                text.to_owned(),
            ));
        }
        Ok(StoreLocation::S3 {
            bucket: bucket.to_owned(),
            prefix,
        })
    }

    /// The location as the user writes it.
    pub fn display(&self) -> String {
        match self {
            StoreLocation::Local(path) => path.display().to_string(),
            StoreLocation::S3 { bucket, prefix } if prefix.is_empty() => format!("s3://{bucket}"),
            StoreLocation::S3 { bucket, prefix } => format!("s3://{bucket}/{prefix}"),
        }
    }
}

/// How to reach S3: the config's `[store]` keys. Unset keys fall back to the AWS environment
/// variables (`AWS_ENDPOINT_URL`, `AWS_REGION`, `AWS_ACCESS_KEY_ID`, ...), then to the
/// profile's entries in `~/.aws/credentials` and `~/.aws/config`.
#[derive(Clone, Default, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct S3Settings {
    /// The S3 endpoint (another server than AWS: `http://127.0.0.1:9000`).
    pub endpoint: Option<String>,
    /// The bucket's region (default `us-east-1`).
    pub region: Option<String>,
    /// The shared-credentials profile (default: `AWS_PROFILE`, else `default`).
    pub profile: Option<String>,
    /// Allow plain HTTP (implied by an `http://` endpoint).
    pub allow_http: Option<bool>,
    /// A static access key (for servers with fixed keys; prefer the environment or a profile).
    pub access_key_id: Option<String>,
    /// Its secret (never printed).
    pub secret_access_key: Option<String>,
}

impl std::fmt::Debug for S3Settings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("S3Settings")
            .field("endpoint", &self.endpoint)
            .field("region", &self.region)
            .field("profile", &self.profile)
            .field("allow_http", &self.allow_http)
            .field("access_key_id", &self.access_key_id)
            .field(
                "secret_access_key",
                &self.secret_access_key.as_ref().map(|_| "<redacted>"),
            )
            .finish()
    }
}

/// The keys of one section of an AWS shared config or credentials file.
fn profile_entries(file: &Path, section: &str) -> Vec<(String, String)> {
    let Ok(text) = std::fs::read_to_string(file) else {
        return Vec::new();
    };
    let mut current = String::new();
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.trim();
        if line.starts_with('#') || line.starts_with(';') || line.is_empty() {
            continue;
        }
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            // `~/.aws/config` names sections `[profile NAME]`, except `[default]`.
            current = name.trim().trim_start_matches("profile ").trim().to_owned();
            continue;
        }
        if current == section
            && let Some((key, value)) = line.split_once('=')
        {
            out.push((key.trim().to_ascii_lowercase(), value.trim().to_owned()));
        }
    }
    out
}

fn aws_file(variable: &str, name: &str) -> Option<PathBuf> {
    std::env::var_os(variable)
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|home| Path::new(&home).join(".aws").join(name)))
}

impl S3Settings {
    /// The object store for `bucket`, configured from these settings, the environment and
    /// the profile (in that order of precedence).
    pub(crate) fn builder(&self, bucket: &str) -> AmazonS3Builder {
        let mut builder = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            // `If-None-Match: *` on PUT and on CompleteMultipartUpload: S3 has honoured it
            // since August 2024; the probe in `StoreBuilder::open` refuses a server that ignores it.
            .with_conditional_put(S3ConditionalPut::ETagMatch);
        let profile = self
            .profile
            .clone()
            .or_else(|| std::env::var("AWS_PROFILE").ok())
            .unwrap_or_else(|| "default".to_owned());
        let mut from_profile: Vec<(String, String)> = Vec::new();
        if let Some(file) = aws_file("AWS_CONFIG_FILE", "config") {
            from_profile.extend(profile_entries(&file, &profile));
        }
        if std::env::var_os("AWS_ACCESS_KEY_ID").is_none()
            && let Some(file) = aws_file("AWS_SHARED_CREDENTIALS_FILE", "credentials")
        {
            from_profile.extend(profile_entries(&file, &profile));
        }
        let env_has = |keys: &[&str]| keys.iter().any(|k| std::env::var_os(k).is_some());
        // An `http://` endpoint from the environment means plain HTTP, as it does in the config.
        let env_endpoint = ["AWS_ENDPOINT_URL", "AWS_ENDPOINT"]
            .iter()
            .find_map(|k| std::env::var(k).ok());
        if env_endpoint.is_some_and(|e| e.starts_with("http://")) && !env_has(&["AWS_ALLOW_HTTP"]) {
            builder = builder.with_allow_http(true);
        }
        for (key, value) in from_profile {
            builder = match key.as_str() {
                "aws_access_key_id" => builder.with_access_key_id(value),
                "aws_secret_access_key" => builder.with_secret_access_key(value),
                "aws_session_token" => builder.with_token(value),
                "region" if !env_has(&["AWS_REGION", "AWS_DEFAULT_REGION"]) => builder.with_region(value),
                "endpoint_url" if !env_has(&["AWS_ENDPOINT", "AWS_ENDPOINT_URL"]) => {
                    let http = value.starts_with("http://");
                    builder.with_endpoint(value).with_allow_http(http)
                }
                _ => builder,
            };
        }
        if let Some(region) = &self.region {
            builder = builder.with_region(region);
        }
        if let Some(endpoint) = &self.endpoint {
            let http = endpoint.starts_with("http://");
            builder = builder.with_endpoint(endpoint).with_allow_http(http);
        }
        if let Some(allow) = self.allow_http {
            builder = builder.with_allow_http(allow);
        }
        if let (Some(key), Some(secret)) = (&self.access_key_id, &self.secret_access_key) {
            builder = builder.with_access_key_id(key).with_secret_access_key(secret);
        }
        builder
    }
}

impl From<PathBuf> for StoreLocation {
    fn from(dir: PathBuf) -> Self {
        StoreLocation::Local(dir)
    }
}

impl From<&Path> for StoreLocation {
    fn from(dir: &Path) -> Self {
        StoreLocation::Local(dir.to_owned())
    }
}

impl From<&PathBuf> for StoreLocation {
    fn from(dir: &PathBuf) -> Self {
        StoreLocation::Local(dir.clone())
    }
}

impl From<&StoreLocation> for StoreLocation {
    fn from(location: &StoreLocation) -> Self {
        location.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse() {
        assert_eq!(
            StoreLocation::parse("s3://lab-data/touchline/v1/").unwrap(),
            StoreLocation::S3 {
                bucket: "lab-data".into(),
                prefix: "touchline/v1".into()
            }
        );
        assert_eq!(
            StoreLocation::parse("s3://lab-data").unwrap().display(),
            "s3://lab-data"
        );
        assert_eq!(
            StoreLocation::parse("./store").unwrap(),
            StoreLocation::Local(PathBuf::from("./store"))
        );
        for bad in [
            "s3://A_B/x",
            "s3://ab",
            "gs://bucket/x",
            "s3://bucket/a/../b",
            "s3://bucket/a//b",
        ] {
            let err = StoreLocation::parse(bad).unwrap_err().to_string();
            assert!(err.contains(bad), "{err}");
        }
    }

    #[test]
    fn profiles_are_read_by_section() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("config");
        std::fs::write(
            &file,
            "[default]\nregion = eu-west-1\n\n[profile lab]\n# comment\nregion = us-west-2\nendpoint_url = http://s3.lab:9000\n",
        )
        .unwrap();
        assert_eq!(
            profile_entries(&file, "lab"),
            vec![
                ("region".to_owned(), "us-west-2".to_owned()),
                ("endpoint_url".to_owned(), "http://s3.lab:9000".to_owned())
            ]
        );
        assert_eq!(
            profile_entries(&file, "default"),
            vec![("region".to_owned(), "eu-west-1".to_owned())]
        );
        assert!(profile_entries(&file, "missing").is_empty());
    }
}
