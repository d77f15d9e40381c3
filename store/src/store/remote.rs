//! A store's remote side: the S3 backend of a bucket and the conditional-put probe that
//! refuses a server without `If-None-Match`, and blobs beside the tables (the service's
//! uploads, shared by its hosts).

use std::path::Path;
use std::sync::Arc;

use object_store::path::Path as ObjectPath;
use object_store::prefix::PrefixStore;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};

use super::{Store, StoreOptions};
use crate::error::{Result, StoreError};
use crate::location::S3Settings;

/// The backend of an S3 bucket's prefix, checked for conditional puts once per bucket and
/// endpoint in a process (handles are opened per request).
pub(crate) async fn open_bucket(
    bucket: &str,
    prefix: &str,
    url: &str,
    s3: &S3Settings,
) -> Result<Arc<dyn ObjectStore>> {
    let bucket_store = s3
        .builder(bucket)
        .build()
        .map_err(|e| StoreError::object_store(url, e))?;
    let objects: Arc<dyn ObjectStore> = if prefix.is_empty() {
        Arc::new(bucket_store)
    } else {
        Arc::new(PrefixStore::new(bucket_store, prefix))
    };
    let key = format!("{:?} {bucket}", s3.endpoint);
    let known = PROBED.lock().map(|set| set.contains(&key)).unwrap_or(false);
    if !known {
        Store::build(objects.clone(), url.to_owned(), None, StoreOptions::default())
            .check_conditional_put()
            .await?;
        if let Ok(mut set) = PROBED.lock() {
            set.insert(key);
        }
    }
    Ok(objects)
}

impl Store {
    /// Creates a probe object twice with create-if-absent: the second must be refused.
    /// A server that accepts it would let two commits both create the same version, so
    /// the store refuses to work there instead of racing silently.
    pub async fn check_conditional_put(&self) -> Result<()> {
        let key = format!("{PROBE_DIR}/conditional-put-{}", uuid::Uuid::new_v4().simple());
        let path = ObjectPath::from(key.as_str());
        let create = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        let unsupported = |got: String| StoreError::NoConditionalPut {
            location: self.location().to_owned(),
            got,
        };
        match self
            .objects()
            .put_opts(&path, PutPayload::from_static(b"1"), create.clone())
            .await
        {
            Ok(_) => {}
            Err(object_store::Error::NotImplemented { .. }) => {
                return Err(unsupported("conditional puts disabled in the client".into()));
            }
            Err(e) => return Err(StoreError::object_store(key, e)),
        }
        let second = self
            .objects()
            .put_opts(&path, PutPayload::from_static(b"2"), create)
            .await;
        // Best effort: a leftover probe is one tiny object that `gc` does not touch.
        let _ = self.objects().delete(&path).await;
        match second {
            Err(object_store::Error::AlreadyExists { .. } | object_store::Error::Precondition { .. }) => Ok(()),
            Ok(_) => Err(unsupported(
                "a second create-if-absent of the same key succeeded".into(),
            )),
            Err(e) => Err(unsupported(format!(
                "the second create-if-absent failed otherwise: {e}"
            ))),
        }
    }

    /// Uploads the local file `from` as the object `key` (outside the store's tables: the
    /// service's uploads, shared with workers on other hosts), in parts.
    pub async fn put_blob(&self, key: &str, from: &Path) -> Result<u64> {
        let location = ObjectPath::from(key);
        let upload = self
            .objects()
            .put_multipart(&location)
            .await
            .map_err(|e| StoreError::object_store(key, e))?;
        let mut upload = object_store::WriteMultipart::new_with_chunk_size(upload, crate::writer::UPLOAD_CHUNK);
        let io = |source| StoreError::Io {
            path: from.to_owned(),
            source,
        };
        let mut file = tokio::fs::File::open(from).await.map_err(io)?;
        let mut buffer = vec![0u8; crate::writer::UPLOAD_CHUNK];
        let mut total = 0u64;
        loop {
            let n = tokio::io::AsyncReadExt::read(&mut file, &mut buffer)
                .await
                .map_err(io)?;
            if n == 0 {
                break;
            }
            upload
                .wait_for_capacity(4)
                .await
                .map_err(|e| StoreError::object_store(key, e))?;
            upload.write(buffer.get(..n).unwrap_or(&buffer));
            total += n as u64;
        }
        upload.finish().await.map_err(|e| StoreError::object_store(key, e))?;
        Ok(total)
    }

    /// Downloads the object `key` into the local file `to` (replaced if present).
    pub async fn get_blob(&self, key: &str, to: &Path) -> Result<u64> {
        use futures::TryStreamExt;
        let io = |source| StoreError::Io {
            path: to.to_owned(),
            source,
        };
        let result = self
            .objects()
            .get(&ObjectPath::from(key))
            .await
            .map_err(|e| StoreError::object_store(key, e))?;
        if let Some(parent) = to.parent() {
            tokio::fs::create_dir_all(parent).await.map_err(io)?;
        }
        let mut file = tokio::fs::File::create(to).await.map_err(io)?;
        let mut stream = result.into_stream();
        let mut total = 0u64;
        while let Some(chunk) = stream.try_next().await.map_err(|e| StoreError::object_store(key, e))? {
            tokio::io::AsyncWriteExt::write_all(&mut file, &chunk)
                .await
                .map_err(io)?;
            total += chunk.len() as u64;
        }
        tokio::io::AsyncWriteExt::flush(&mut file).await.map_err(io)?;
        Ok(total)
    }

    /// The object `key`'s bytes as they arrive (the service sends an export's tar on from a
    /// bucket this way, without a copy on its disk).
    pub async fn blob_stream(
        &self,
        key: &str,
    ) -> Result<futures::stream::BoxStream<'static, std::io::Result<bytes::Bytes>>> {
        use futures::StreamExt as _;
        let result = self
            .objects()
            .get(&ObjectPath::from(key))
            .await
            .map_err(|e| StoreError::object_store(key, e))?;
        let key = key.to_owned();
        Ok(result
            .into_stream()
            .map(move |piece| piece.map_err(|e| std::io::Error::other(format!("{key}: {e}"))))
            .boxed())
    }

    /// Removes the object `key`; one that is not there is not an error.
    pub async fn remove_blob(&self, key: &str) -> Result<()> {
        match self.objects().delete(&ObjectPath::from(key)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(StoreError::object_store(key, e)),
        }
    }
}

/// The buckets this process has seen refuse a second create-if-absent.
static PROBED: std::sync::Mutex<std::collections::BTreeSet<String>> =
    std::sync::Mutex::new(std::collections::BTreeSet::new());

/// Where the conditional-put probe writes.
const PROBE_DIR: &str = "_probe";
