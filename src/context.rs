//! What every command gets: where the store is, the output mode and the configuration.

use std::path::PathBuf;

use crate::config;

/// What every command gets: the resolved store location, output mode and config.
#[derive(Debug)]
pub struct Context {
    pub store_path: PathBuf,
    pub json: bool,
    pub config: config::Config,
}

impl Context {
    /// Where the store is, parsed (a directory or an S3 bucket and prefix).
    pub fn store_location(&self) -> anyhow::Result<touchline_store::StoreLocation> {
        Ok(touchline_store::StoreLocation::parse(
            &self.store_path.to_string_lossy(),
        )?)
    }

    /// The existing store.
    pub async fn open_store(&self) -> anyhow::Result<touchline_store::Store> {
        Ok(touchline_store::Store::builder(self.store_location()?)
            .with_s3(self.config.store.s3())
            .open()
            .await?)
    }

    /// The store, initialised where it holds none yet (a local directory is created).
    pub async fn open_or_init_store(&self) -> anyhow::Result<touchline_store::Store> {
        Ok(touchline_store::Store::builder(self.store_location()?)
            .with_s3(self.config.store.s3())
            .init_if_missing()
            .open()
            .await?)
    }

    /// The service's own files (uploads, jobs, SQLite): `[service] dir`, else beside a local
    /// store (`<store>.service`), else `./touchline-service` for a store in a bucket.
    pub fn service_dir(&self) -> PathBuf {
        match self.store_location() {
            Ok(touchline_store::StoreLocation::Local(_)) | Err(_) => self.config.service.dir_for(&self.store_path),
            Ok(touchline_store::StoreLocation::S3 { .. }) => self
                .config
                .service
                .dir
                .clone()
                .unwrap_or_else(|| PathBuf::from("touchline-service")),
        }
    }
}
