//! The same store tests on the local filesystem and on a real S3-protocol server.
#![allow(dead_code)]

use std::sync::Arc;

use object_store::ObjectStore;
use object_store::ObjectStoreExt;
use object_store::path::Path as ObjectPath;
use touchline_store::{S3Settings, Store, StoreLocation};

#[path = "../../../tests/support/s3.rs"]
pub mod s3;

/// Where a test's store lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Local,
    S3,
}

/// The backends `test` runs on: the local filesystem, and S3 where moto is installed (CI).
pub fn backends(test: &str) -> Vec<Backend> {
    let mut out = vec![Backend::Local];
    if s3::server(test).is_some() {
        out.push(Backend::S3);
    }
    out
}

/// A store for one test, and raw access to its objects (to damage them as a disk or a
/// bucket would).
pub struct TestStore {
    pub backend: Backend,
    pub location: StoreLocation,
    pub settings: S3Settings,
    pub raw: Arc<dyn ObjectStore>,
    _dir: Option<tempfile::TempDir>,
}

impl TestStore {
    /// An empty location (not initialised).
    pub fn empty(backend: Backend) -> Self {
        match backend {
            Backend::Local => {
                let dir = tempfile::tempdir().expect("tempdir");
                let raw = object_store::local::LocalFileSystem::new_with_prefix(dir.path()).expect("raw");
                TestStore {
                    backend,
                    location: StoreLocation::Local(dir.path().to_owned()),
                    settings: S3Settings::default(),
                    raw: Arc::new(raw),
                    _dir: Some(dir),
                }
            }
            Backend::S3 => {
                let server = s3::server("the store tests").expect("an S3 server");
                let location = server.fresh_location();
                let StoreLocation::S3 { prefix, .. } = &location else {
                    unreachable!()
                };
                let bucket = object_store::aws::AmazonS3Builder::new()
                    .with_endpoint(&server.endpoint)
                    .with_allow_http(true)
                    .with_region("us-east-1")
                    .with_bucket_name(s3::BUCKET)
                    .with_access_key_id("touchline")
                    .with_secret_access_key("touchline-secret")
                    .build()
                    .expect("raw S3");
                let raw = object_store::prefix::PrefixStore::new(bucket, prefix.as_str());
                TestStore {
                    backend,
                    location,
                    settings: server.settings(),
                    raw: Arc::new(raw),
                    _dir: None,
                }
            }
        }
    }

    /// A store at version 0 and a handle on it.
    pub async fn new(backend: Backend) -> (Self, Store) {
        let test = Self::empty(backend);
        let store = Store::builder(&test.location)
            .with_s3(test.settings.clone())
            .init_if_missing()
            .open()
            .await
            .expect("store");
        (test, store)
    }

    /// Another handle on the same store (as another process would open it).
    pub async fn reopen(&self) -> Store {
        self.reopen_with(touchline_store::StoreOptions::default()).await
    }

    /// Another handle with other options.
    pub async fn reopen_with(&self, options: touchline_store::StoreOptions) -> Store {
        Store::builder(&self.location)
            .with_s3(self.settings.clone())
            .with_options(options)
            .open()
            .await
            .expect("reopen")
    }

    pub async fn read(&self, key: &str) -> Vec<u8> {
        let got = self.raw.get(&ObjectPath::from(key)).await.expect("get");
        got.bytes().await.expect("bytes").to_vec()
    }

    pub async fn write(&self, key: &str, bytes: Vec<u8>) {
        self.raw.put(&ObjectPath::from(key), bytes.into()).await.expect("put");
    }

    pub async fn remove(&self, key: &str) {
        self.raw.delete(&ObjectPath::from(key)).await.expect("delete");
    }

    pub async fn exists(&self, key: &str) -> bool {
        self.raw.head(&ObjectPath::from(key)).await.is_ok()
    }
}
