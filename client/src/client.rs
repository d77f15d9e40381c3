//! The client of one server: uploads (whole or resumable), jobs, and batch streams decoded
//! as they arrive.

use std::path::Path;
use std::time::Duration;

use arrow::buffer::Buffer;
use arrow::ipc::reader::StreamDecoder;
use arrow::record_batch::RecordBatch;
use futures::StreamExt as _;
use futures::stream::BoxStream;

use crate::error::{ClientError, Result};
use crate::wire::{BatchRequest, ExportRequest, ExportRow, JobRow, UploadAccepted, UploadRow};

/// A client of one server, with one bearer token.
#[derive(Debug, Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: String,
}

async fn check(response: reqwest::Response) -> Result<reqwest::Response> {
    let status = response.status();
    if status.is_success() {
        return Ok(response);
    }
    let body = response.text().await.unwrap_or_default();
    let message = serde_json::from_str::<serde_json::Value>(&body)
        .ok()
        .and_then(|v| v.get("error").and_then(|e| e.as_str()).map(str::to_owned))
        .unwrap_or(body);
    Err(ClientError::Remote {
        status: status.as_u16(),
        message,
    })
}

impl Client {
    /// A client of the server at `base` (`http://host:port`) using `token`.
    /// The server's base URL (no trailing slash).
    pub fn base_url(&self) -> &str {
        &self.base
    }

    /// A client of the server at `base` (`http://host:port`) with a bearer `token`.
    pub fn new(base: &str, token: &str) -> Result<Self> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .build()
            .map_err(ClientError::http("building the HTTP client"))?;
        Ok(Client {
            http,
            base: base.trim_end_matches('/').to_owned(),
            token: token.to_owned(),
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    async fn json<T: serde::de::DeserializeOwned>(&self, request: reqwest::RequestBuilder, what: &str) -> Result<T> {
        let response = request
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(ClientError::http(what.to_owned()))?;
        check(response)
            .await?
            .json()
            .await
            .map_err(ClientError::http(format!("{what}: reading the answer")))
    }

    /// Uploads the recording at `path` (an MCAP file, a zip or a tar) in one request,
    /// streaming it from disk.
    pub async fn upload(&self, path: &Path, system: Option<&str>) -> Result<UploadAccepted> {
        self.upload_with(path, &UploadOptions::system(system)).await
    }

    /// [`Client::upload`] naming the system and the operator who collected the recording.
    pub async fn upload_with(&self, path: &Path, options: &UploadOptions) -> Result<UploadAccepted> {
        let file = tokio::fs::File::open(path).await.map_err(ClientError::io(path))?;
        let query = options.query(path, None);
        let request = self.http.post(self.url("/v1/uploads")).query(&query).body(file);
        self.json(request, &format!("uploading {}", path.display())).await
    }

    /// Uploads `path` in pieces of `piece` bytes, continuing from the server's offset after
    /// a failed piece (up to `retries` times in a row).
    pub async fn upload_resumable(
        &self,
        path: &Path,
        system: Option<&str>,
        piece: usize,
        retries: usize,
    ) -> Result<UploadAccepted> {
        self.upload_resumable_with(path, &UploadOptions::system(system), piece, retries)
            .await
    }

    /// [`Client::upload_resumable`] naming the system and the operator.
    pub async fn upload_resumable_with(
        &self,
        path: &Path,
        options: &UploadOptions,
        piece: usize,
        retries: usize,
    ) -> Result<UploadAccepted> {
        let bytes = tokio::fs::metadata(path).await.map_err(ClientError::io(path))?.len();
        let query = options.query(path, Some(bytes));
        let created: UploadRow = self
            .json(
                self.http.post(self.url("/v1/uploads/resumable")).query(&query),
                "announcing an upload",
            )
            .await?;
        self.resume(path, &created.id, piece, retries).await
    }

    /// Sends the rest of upload `id` from `path`, from the offset the server has.
    pub async fn resume(&self, path: &Path, id: &str, piece: usize, retries: usize) -> Result<UploadAccepted> {
        use tokio::io::{AsyncReadExt as _, AsyncSeekExt as _};
        let total = tokio::fs::metadata(path).await.map_err(ClientError::io(path))?.len();
        let mut failures = 0;
        loop {
            let offset = self.upload_offset(id).await?;
            let mut file = tokio::fs::File::open(path).await.map_err(ClientError::io(path))?;
            file.seek(std::io::SeekFrom::Start(offset))
                .await
                .map_err(ClientError::io(path))?;
            let mut buffer = vec![
                0u8;
                piece
                    .max(1)
                    .min(usize::try_from(total - offset.min(total)).unwrap_or(usize::MAX))
                    .max(1)
            ];
            let n = file.read(&mut buffer).await.map_err(ClientError::io(path))?;
            buffer.truncate(n);
            let response = self
                .http
                .patch(self.url(&format!("/v1/uploads/{id}")))
                .bearer_auth(&self.token)
                .header("upload-offset", offset)
                .header("content-type", "application/offset+octet-stream")
                .body(buffer)
                .send()
                .await;
            match response {
                Ok(response) if response.status() == reqwest::StatusCode::NO_CONTENT => failures = 0,
                Ok(response) => {
                    let response = check(response).await?;
                    return response
                        .json()
                        .await
                        .map_err(ClientError::http("reading the upload's answer"));
                }
                Err(e) if failures < retries => {
                    failures += 1;
                    tracing::warn!(error = %e, "upload piece failed; resuming from the server's offset");
                }
                Err(e) => return Err(ClientError::http(format!("uploading {}", path.display()))(e)),
            }
        }
    }

    /// The bytes the server has of upload `id`.
    pub async fn upload_offset(&self, id: &str) -> Result<u64> {
        let response = self
            .http
            .get(self.url(&format!("/v1/uploads/{id}")))
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(ClientError::http("asking an upload's offset"))?;
        let response = check(response).await?;
        response
            .headers()
            .get("upload-offset")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| ClientError::Remote {
                status: 502,
                message: "the answer has no Upload-Offset".into(),
            })
    }

    /// The job `id`.
    pub async fn job(&self, id: &str) -> Result<JobRow> {
        self.json(self.http.get(self.url(&format!("/v1/jobs/{id}"))), "reading a job")
            .await
    }

    /// Waits until job `id` is over (polling), at most `timeout`.
    pub async fn wait_job(&self, id: &str, timeout: Duration) -> Result<JobRow> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let job = self.job(id).await?;
            if job.state.is_final() {
                return Ok(job);
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(ClientError::Remote {
                    status: 504,
                    message: format!("job {id} is still {:?} after {timeout:?}", job.state),
                });
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Asks for an export (`POST /v1/exports`): the queued export, or the server's refusal
    /// (422 with the selection's problem, 429 when it takes no more now).
    pub async fn create_export(&self, request: &ExportRequest) -> Result<ExportRow> {
        self.json(
            self.http.post(self.url("/v1/exports")).json(request),
            "asking for an export",
        )
        .await
    }

    /// The export `id`.
    pub async fn export(&self, id: &str) -> Result<ExportRow> {
        self.json(
            self.http.get(self.url(&format!("/v1/exports/{id}"))),
            "reading an export",
        )
        .await
    }

    /// Waits until export `id` is over (polling), at most `timeout`.
    pub async fn wait_export(&self, id: &str, timeout: Duration) -> Result<ExportRow> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let export = self.export(id).await?;
            if export.state.is_final() {
                return Ok(export);
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(ClientError::Remote {
                    status: 504,
                    message: format!("export {id} is still {} after {timeout:?}", export.state.as_str()),
                });
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
    }

    /// Downloads the dataset of export `id` as its tar into the file `to` (replaced),
    /// streaming; the bytes written.
    pub async fn download_export(&self, id: &str, to: &Path) -> Result<u64> {
        use tokio::io::AsyncWriteExt as _;
        let response = self
            .http
            .get(self.url(&format!("/v1/exports/{id}/dataset.tar")))
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(ClientError::http(format!("downloading export {id}")))?;
        let mut body = check(response).await?.bytes_stream();
        let mut file = tokio::fs::File::create(to).await.map_err(ClientError::io(to))?;
        let mut written = 0u64;
        while let Some(piece) = body.next().await {
            let piece = piece.map_err(ClientError::http(format!("downloading export {id}")))?;
            file.write_all(&piece).await.map_err(ClientError::io(to))?;
            written += piece.len() as u64;
        }
        file.flush().await.map_err(ClientError::io(to))?;
        Ok(written)
    }

    /// The raw Arrow IPC answer of `POST /v1/batches`.
    pub async fn batch_bytes(&self, request: &BatchRequest) -> Result<reqwest::Response> {
        let response = self
            .http
            .post(self.url("/v1/batches"))
            .bearer_auth(&self.token)
            .json(&request.to_json()?)
            .send()
            .await
            .map_err(ClientError::http("asking for batches"))?;
        check(response).await
    }

    /// The batches of `request`, decoded as they arrive.
    pub async fn batches(&self, request: &BatchRequest) -> Result<BoxStream<'static, Result<RecordBatch>>> {
        let response = self.batch_bytes(request).await?;
        let bytes = response.bytes_stream();
        let state = (
            Box::pin(bytes),
            StreamDecoder::new(),
            Buffer::from(Vec::<u8>::new()),
            false,
        );
        Ok(
            futures::stream::unfold(state, |(mut bytes, mut decoder, mut pending, mut done)| async move {
                loop {
                    if !pending.is_empty() {
                        match decoder.decode(&mut pending) {
                            Ok(Some(batch)) => return Some((Ok(batch), (bytes, decoder, pending, done))),
                            Ok(None) => {}
                            Err(source) => {
                                let e = ClientError::Arrow {
                                    context: "decoding the batch stream",
                                    source,
                                };
                                return Some((Err(e), (bytes, decoder, Buffer::from(Vec::<u8>::new()), true)));
                            }
                        }
                    }
                    if done {
                        return None;
                    }
                    match bytes.next().await {
                        Some(Ok(chunk)) => pending = Buffer::from(chunk.to_vec()),
                        Some(Err(e)) => {
                            done = true;
                            return Some((
                                Err(ClientError::http("reading the batch stream")(e)),
                                (bytes, decoder, pending, done),
                            ));
                        }
                        None => {
                            done = true;
                            if let Err(source) = decoder.finish() {
                                return Some((
                                    Err(ClientError::Arrow {
                                        context: "the batch stream ended inside a message",
                                        source,
                                    }),
                                    (bytes, decoder, pending, done),
                                ));
                            }
                            return None;
                        }
                    }
                }
            })
            .boxed(),
        )
    }
}

/// What an upload says about its recording besides its bytes.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct UploadOptions {
    /// The collection system (detected from the bytes when absent).
    pub system: Option<String>,
    /// Who collected it (the token's name when absent and the recording names no one).
    pub operator: Option<String>,
}

impl UploadOptions {
    fn system(system: Option<&str>) -> Self {
        UploadOptions {
            system: system.map(str::to_owned),
            operator: None,
        }
    }

    fn query(&self, path: &Path, size: Option<u64>) -> Vec<(&'static str, String)> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut query = vec![("filename", name)];
        query.extend(size.map(|s| ("size", s.to_string())));
        query.extend(self.system.clone().map(|s| ("system", s)));
        query.extend(self.operator.clone().map(|o| ("operator", o)));
        query
    }
}
