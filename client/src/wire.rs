//! The wire types the server and its clients share: what `POST /v1/batches` takes, and what
//! uploads and jobs answer. With feature `openapi` they carry utoipa schemas, from which the
//! server's OpenAPI document is generated.

use serde::{Deserialize, Serialize};
use touchline_transforms::PairSpec;

use crate::error::{ClientError, Result};

/// The media type of a batch stream.
pub const ARROW_STREAM: &str = "application/vnd.apache.arrow.stream";

/// Where in which epoch a stream of batches starts, beside the pair spec.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Cursor {
    /// The store version to draw from (default: the latest when the request arrives; give
    /// it for byte-identical answers across time).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 9007199254740991.0))]
    #[serde(deserialize_with = "touchline_transforms::serde_optional_integer")]
    pub version: Option<u64>,
    /// The epoch (draws and the noising fraction depend on it).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 4294967295.0))]
    #[serde(deserialize_with = "touchline_transforms::serde_integer")]
    pub epoch: u32,
    /// This rank: it gets the batches b with b mod world_size = rank.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 9007199254740991.0))]
    #[serde(deserialize_with = "touchline_transforms::serde_integer")]
    pub rank: usize,
    /// Ranks sharing the epoch.
    #[serde(default = "one")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 9007199254740991.0))]
    #[serde(deserialize_with = "touchline_transforms::serde_integer")]
    pub world_size: usize,
    /// The first batch of this rank's shard to send (resume after a dropped connection).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 9007199254740991.0))]
    #[serde(deserialize_with = "touchline_transforms::serde_integer")]
    pub start_batch: usize,
    /// At most this many batches.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 9007199254740991.0))]
    #[serde(deserialize_with = "touchline_transforms::serde_optional_integer")]
    pub limit: Option<usize>,
}

fn one() -> usize {
    1
}

impl Default for Cursor {
    fn default() -> Self {
        Cursor {
            version: None,
            epoch: 0,
            rank: 0,
            world_size: 1,
            start_batch: 0,
            limit: None,
        }
    }
}

/// A batch request: a pair spec and a cursor, as one JSON object.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BatchRequest {
    /// What to sample.
    pub spec: PairSpec,
    /// Where to start.
    pub cursor: Cursor,
}

const CURSOR_FIELDS: [&str; 6] = ["version", "epoch", "rank", "world_size", "start_batch", "limit"];

impl BatchRequest {
    /// Parses the JSON object: the cursor's fields, and every other field into the pair spec
    /// (which refuses fields it does not know).
    pub fn from_json(bytes: &[u8]) -> Result<Self> {
        let value: serde_json::Value =
            serde_json::from_slice(bytes).map_err(|e| ClientError::InvalidRequest(format!("not JSON: {e}")))?;
        let serde_json::Value::Object(mut fields) = value else {
            return Err(ClientError::InvalidRequest(
                "expected a JSON object (a pair spec)".into(),
            ));
        };
        let mut cursor = serde_json::Map::new();
        for name in CURSOR_FIELDS {
            if let Some(v) = fields.remove(name) {
                cursor.insert(name.to_owned(), v);
            }
        }
        let cursor: Cursor = serde_json::from_value(serde_json::Value::Object(cursor))
            .map_err(|e| ClientError::InvalidRequest(e.to_string()))?;
        let spec: PairSpec = serde_json::from_value(serde_json::Value::Object(fields))
            .map_err(|e| ClientError::InvalidRequest(format!("pair spec: {e}")))?;
        // The bounds the document states (2^53 - 1, what every JSON client reads exactly).
        const MAX: usize = (1 << 53) - 1;
        for (name, value) in [
            (
                "version",
                usize::try_from(cursor.version.unwrap_or(0)).unwrap_or(usize::MAX),
            ),
            ("rank", cursor.rank),
            ("world_size", cursor.world_size),
            ("start_batch", cursor.start_batch),
            ("limit", cursor.limit.unwrap_or(0)),
        ] {
            if value > MAX {
                return Err(ClientError::InvalidRequest(format!("{name}={value}: at most {MAX}")));
            }
        }
        if cursor.world_size == 0 || cursor.rank >= cursor.world_size {
            return Err(ClientError::UnusableRequest(format!(
                "rank {} of world_size {}: expected 0 <= rank < world_size",
                cursor.rank, cursor.world_size
            )));
        }
        Ok(BatchRequest { spec, cursor })
    }

    /// The JSON object [`Self::from_json`] reads.
    pub fn to_json(&self) -> Result<serde_json::Value> {
        let mut value =
            serde_json::to_value(&self.spec).map_err(|e| ClientError::InvalidRequest(format!("pair spec: {e}")))?;
        let cursor =
            serde_json::to_value(&self.cursor).map_err(|e| ClientError::InvalidRequest(format!("cursor: {e}")))?;
        if let (serde_json::Value::Object(spec), serde_json::Value::Object(cursor)) = (&mut value, cursor) {
            for (k, v) in cursor {
                if !v.is_null() {
                    spec.insert(k, v);
                }
            }
        }
        Ok(value)
    }
}

/// The state of an upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum UploadState {
    /// Bytes are still arriving.
    Receiving,
    /// Every byte is in and a job was made (or the same bytes' job found).
    Complete,
    /// The bytes were refused (not a recording, unsafe archive, too large).
    Refused,
}

impl UploadState {
    /// The state's name as stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            UploadState::Receiving => "receiving",
            UploadState::Complete => "complete",
            UploadState::Refused => "refused",
        }
    }

    /// The state named `s`, if it is one.
    pub fn from_name(s: &str) -> Option<Self> {
        [UploadState::Receiving, UploadState::Complete, UploadState::Refused]
            .into_iter()
            .find(|state| state.as_str() == s)
    }
}

/// One upload's row.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UploadRow {
    /// Its id.
    pub id: String,
    /// The file name the client gave.
    pub filename: String,
    /// The collection system the client named, if any.
    pub system: Option<String>,
    /// The total size the client announced (resumable uploads).
    pub declared_size: Option<i64>,
    /// Bytes the server has.
    pub received: i64,
    /// The sha256 of the bytes, once all are in.
    pub sha256: Option<String>,
    /// `mcap`, `zip` or `tar`, once known.
    pub kind: Option<String>,
    /// Where it stands.
    pub state: UploadState,
    /// Where its bytes are, in the service directory (the server's own; never sent).
    #[serde(skip, default)]
    pub path: String,
    /// The ingest job of its bytes.
    pub job_id: Option<String>,
    /// The token that made it.
    pub created_by: String,
    /// When it was made (ms since the Unix epoch).
    pub created_ms: i64,
    /// Who collected the recording, as the uploader named it (`?operator=`); its episodes
    /// take it where the recording names none, else the token's name.
    #[serde(default)]
    pub operator: Option<String>,
}

/// The state of an ingest job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    /// Waiting for a runner.
    Queued,
    /// A runner holds it.
    Running,
    /// Its recording is in the store.
    Succeeded,
    /// It stopped; `error` says why and the store is unchanged.
    Failed,
}

impl JobState {
    /// The state's name as stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
        }
    }

    /// The state named `s`, if it is one.
    pub fn from_name(s: &str) -> Option<Self> {
        JobState::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// Whether the job is over.
    pub fn is_final(self) -> bool {
        matches!(self, JobState::Succeeded | JobState::Failed)
    }

    /// Every state, in order.
    pub const ALL: [JobState; 4] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
    ];
}

/// One job as `GET /v1/jobs/{id}` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobRow {
    /// Its id.
    pub id: String,
    /// The upload it ingests.
    pub upload_id: String,
    /// Where it stands.
    pub state: JobState,
    /// The step it is in (`queued`, `unpacking`, an ingest step, `done`).
    pub stage: String,
    /// Units of the step done.
    pub done: i64,
    /// Units of the step in all (0 where unknown).
    pub total: i64,
    /// On failure, one sentence why.
    pub error: Option<String>,
    /// On success, the ingest report (JSON).
    #[cfg_attr(feature = "openapi", schema(value_type = Option<Object>))]
    pub report: Option<serde_json::Value>,
    /// On success, the store version that holds the recording.
    pub version: Option<i64>,
    /// Times a runner took it (more than one: a server stopped during it).
    pub attempts: i64,
    /// When it was made (ms since the Unix epoch).
    pub created_ms: i64,
    /// When it last changed.
    pub updated_ms: i64,
}

/// An upload that has all its bytes, and the job that ingests them.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UploadAccepted {
    /// The upload.
    pub upload: UploadRow,
    /// Its ingest job (the first upload's where the same bytes came before).
    pub job: JobRow,
    /// Whether the same bytes were uploaded before (nothing new is ingested).
    pub duplicate: bool,
}

/// The dataset format of an export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    /// A LeRobot v3.0 dataset (docs/EXPORT.md), as a tar of its directory.
    Lerobot,
    /// A UMI replay buffer (`dataset.zarr.zip`), as a tar holding that one file.
    Umi,
}

impl ExportFormat {
    /// The format's name as stored and typed.
    pub fn as_str(self) -> &'static str {
        match self {
            ExportFormat::Lerobot => "lerobot",
            ExportFormat::Umi => "umi",
        }
    }

    /// The format named `s`, if it is one.
    pub fn from_name(s: &str) -> Option<Self> {
        [ExportFormat::Lerobot, ExportFormat::Umi]
            .into_iter()
            .find(|f| f.as_str() == s)
    }
}

/// The resolution of a LeRobot export's image features (`--image-size`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ExportImageSize {
    /// The recorded frames where the store kept them, else the training copies.
    #[default]
    Original,
    /// The store's training copies for every stream.
    Training,
}

/// How a LeRobot export writes streams without a recorded video (`--encode`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ExportEncode {
    /// Image features, PNG: lossless.
    #[default]
    Png,
    /// Video features encoded in process (AV1): lossy, smaller.
    Av1,
}

/// `POST /v1/exports`: what to export. The selection is the CLI's (`touchline export`):
/// every field narrows it, none selects every episode of the version.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ExportRequest {
    /// The dataset format.
    pub format: ExportFormat,
    /// The store version (default: the latest when the export is asked for).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[serde(deserialize_with = "touchline_transforms::serde_optional_integer")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 9007199254740991.0))]
    pub version: Option<u64>,
    /// Only episodes this expression selects (docs/QUERY.md), e.g. `valid and jerk_rms < 40`.
    #[serde(default, rename = "where", skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(max_length = 4096))]
    pub selection: Option<String>,
    /// Only these collection systems (empty: all).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[cfg_attr(feature = "openapi", schema(max_items = 64))]
    pub systems: Vec<String>,
    /// Only these tasks (empty: all).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[cfg_attr(feature = "openapi", schema(max_items = 1024))]
    pub tasks: Vec<String>,
    /// Only these episode ids (empty: all).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[cfg_attr(feature = "openapi", schema(max_items = 10_000))]
    pub episodes: Vec<String>,
    /// LeRobot only: the resolution of image features.
    #[serde(default)]
    pub image_size: ExportImageSize,
    /// LeRobot only: how streams without a recorded video are written.
    #[serde(default)]
    pub encode: ExportEncode,
}

impl ExportRequest {
    /// The request's fields as JSON names them.
    pub const FIELDS: [&'static str; 8] = [
        "format",
        "version",
        "where",
        "systems",
        "tasks",
        "episodes",
        "image_size",
        "encode",
    ];

    /// A request as an export row holds it: its known fields, any others ignored. A POST is
    /// parsed strictly (an unknown field there is the caller's mistake); a row written by a
    /// newer service (or stored by one) still reads.
    pub fn deserialize_known<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let mut fields = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
        fields.retain(|k, _| Self::FIELDS.contains(&k.as_str()));
        serde_json::from_value(serde_json::Value::Object(fields)).map_err(serde::de::Error::custom)
    }
}

/// The state of an export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ExportState {
    /// Waiting for a runner.
    Queued,
    /// A runner is writing the dataset.
    Running,
    /// The dataset is ready to download (until `expires_ms`).
    Succeeded,
    /// It stopped; `error` says why.
    Failed,
    /// It succeeded, and its files were removed after the configured time.
    Expired,
}

impl ExportState {
    /// The state's name as stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            ExportState::Queued => "queued",
            ExportState::Running => "running",
            ExportState::Succeeded => "succeeded",
            ExportState::Failed => "failed",
            ExportState::Expired => "expired",
        }
    }

    /// The state named `s`, if it is one.
    pub fn from_name(s: &str) -> Option<Self> {
        ExportState::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// Whether the export is over (its runner is done with it).
    pub fn is_final(self) -> bool {
        !matches!(self, ExportState::Queued | ExportState::Running)
    }

    /// Every state, in order.
    pub const ALL: [ExportState; 5] = [
        ExportState::Queued,
        ExportState::Running,
        ExportState::Succeeded,
        ExportState::Failed,
        ExportState::Expired,
    ];
}

/// One export as `GET /v1/exports/{id}` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ExportRow {
    /// Its id.
    pub id: String,
    /// What was asked for (fields a newer server knows and this client does not are left
    /// out: a row is read, not refused, whatever the server's version).
    #[serde(deserialize_with = "ExportRequest::deserialize_known")]
    pub request: ExportRequest,
    /// Where it stands.
    pub state: ExportState,
    /// The step it is in (`queued`, `exporting episodes`, `uploading`, `done`).
    pub stage: String,
    /// Units of the step done.
    pub done: i64,
    /// Units of the step in all (0 where unknown).
    pub total: i64,
    /// On failure, one sentence why.
    pub error: Option<String>,
    /// On success, the export's report (episodes, frames, bytes, notes; JSON).
    #[cfg_attr(feature = "openapi", schema(value_type = Option<Object>))]
    pub report: Option<serde_json::Value>,
    /// The store version exported (fixed when the export was asked for).
    pub version: i64,
    /// Episodes selected.
    pub episodes: i64,
    /// Bytes the export's files take (on the server's disk, or in the bucket), once written.
    pub bytes: Option<i64>,
    /// On success, where to download the dataset as a tar stream (a path of this service,
    /// which reads it from the bucket for a store in one).
    pub download: Option<String>,
    /// On success for a store in a bucket: the tar's object URL there (`s3://...`), for
    /// clients with the bucket's credentials.
    pub location: Option<String>,
    /// Times a runner took it (more than one: a server stopped during it).
    pub attempts: i64,
    /// The token that asked for it.
    pub created_by: String,
    /// When it was asked for (ms since the Unix epoch).
    pub created_ms: i64,
    /// When it last changed.
    pub updated_ms: i64,
    /// When its files are removed (set once it succeeded).
    pub expires_ms: Option<i64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_request_round_trips_through_its_json() {
        let request = BatchRequest {
            spec: PairSpec::default(),
            cursor: Cursor {
                version: Some(7),
                epoch: 3,
                rank: 1,
                world_size: 4,
                start_batch: 12,
                limit: Some(2),
            },
        };
        let json = request.to_json().unwrap();
        assert_eq!(json["world_size"], 4);
        assert_eq!(json["start_batch"], 12);
        let back = BatchRequest::from_json(json.to_string().as_bytes()).unwrap();
        assert_eq!(back, request);
    }

    #[test]
    fn bad_requests_say_what_is_wrong() {
        let error = |body: &str| BatchRequest::from_json(body.as_bytes()).unwrap_err().to_string();
        assert!(error("[]").contains("expected a JSON object"), "{}", error("[]"));
        assert!(error(r#"{"rank": 2, "world_size": 2}"#).contains("0 <= rank < world_size"));
        assert!(
            error(r#"{"batchsize": 4}"#).contains("batchsize"),
            "{}",
            error(r#"{"batchsize": 4}"#)
        );
        assert!(error("{").contains("not JSON"));
    }

    #[test]
    fn an_export_request_takes_the_clis_selection_and_refuses_what_it_does_not_know() {
        let asked: ExportRequest =
            serde_json::from_str(r#"{"format": "lerobot", "version": 3.0, "where": "valid", "systems": ["tacumi"]}"#)
                .unwrap();
        assert_eq!(asked.version, Some(3));
        assert_eq!(asked.selection.as_deref(), Some("valid"));
        assert_eq!(
            (asked.image_size, asked.encode),
            (ExportImageSize::Original, ExportEncode::Png)
        );
        let back: ExportRequest = serde_json::from_value(serde_json::to_value(&asked).unwrap()).unwrap();
        assert_eq!(back, asked);
        let minimal = serde_json::to_value(ExportRequest {
            version: None,
            selection: None,
            ..asked
        })
        .unwrap();
        assert!(
            minimal.get("version").is_none() && minimal.get("where").is_none(),
            "{minimal}"
        );
        for bad in [
            r#"{"format": "lerobot", "colour": 1}"#,
            r#"{"format": "hdf5"}"#,
            r#"{"version": 3}"#,
            r#"{"format": "umi", "version": 2.5}"#,
        ] {
            assert!(serde_json::from_str::<ExportRequest>(bad).is_err(), "{bad}");
        }
        for state in ExportState::ALL {
            assert_eq!(ExportState::from_name(state.as_str()), Some(state));
            assert_eq!(serde_json::to_value(state).unwrap(), state.as_str());
        }
        assert!(ExportState::Expired.is_final() && !ExportState::Running.is_final());
        assert_eq!(ExportFormat::from_name("umi"), Some(ExportFormat::Umi));
    }

    #[test]
    fn an_export_row_reads_a_request_with_fields_a_newer_service_added() {
        // Every field a full request writes is one FIELDS names (and so kept by a row).
        let full = ExportRequest {
            format: ExportFormat::Lerobot,
            version: Some(2),
            selection: Some("valid".into()),
            systems: vec!["tacumi".into()],
            tasks: vec!["wipe".into()],
            episodes: vec!["e1".into()],
            image_size: ExportImageSize::Training,
            encode: ExportEncode::Av1,
        };
        let written = serde_json::to_value(&full).unwrap();
        let mut names: Vec<&str> = written.as_object().unwrap().keys().map(String::as_str).collect();
        let mut known = ExportRequest::FIELDS.to_vec();
        names.sort_unstable();
        known.sort_unstable();
        assert_eq!(names, known);

        let mut request = written;
        request["fps"] = serde_json::json!(15);
        let row = serde_json::json!({
            "id": "x", "request": request, "state": "queued", "stage": "queued", "done": 0, "total": 0,
            "error": null, "report": null, "version": 2, "episodes": 1, "bytes": null, "download": null,
            "location": null, "attempts": 0, "created_by": "lab", "created_ms": 0, "updated_ms": 0,
            "expires_ms": null
        });
        let parsed = serde_json::from_value::<ExportRow>(row.clone());
        let parsed = parsed.unwrap_or_else(|e| panic!("{e}: {row}"));
        assert_eq!(parsed.request, full);
        // A POST of the same request is refused: the caller's mistake.
        assert!(serde_json::from_value::<ExportRequest>(request).is_err());
    }

    #[test]
    fn states_are_named_as_stored() {
        for state in JobState::ALL {
            assert_eq!(JobState::from_name(state.as_str()), Some(state));
            assert_eq!(serde_json::to_value(state).unwrap(), state.as_str());
        }
        for state in [UploadState::Receiving, UploadState::Complete, UploadState::Refused] {
            assert_eq!(UploadState::from_name(state.as_str()), Some(state));
            assert_eq!(serde_json::to_value(state).unwrap(), state.as_str());
        }
        assert_eq!(JobState::from_name("done"), None);
    }
}
