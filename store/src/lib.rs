//! The versioned columnar store of touchline: every demonstration as Arrow tables in
//! Parquet files (`episodes`, `frames`, one `media.<stream>` table per camera or tactile
//! sensor), behind manifests that make each commit one atomic create-if-absent.
//!
//! Data files are immutable and uniquely named; version `N` is the manifest
//! `_versions/N.json`; a reader holds a [`Snapshot`] of one version whatever is committed
//! meanwhile. Storage goes through `object_store`, so a bucket is a configuration change:
//! [`Store::builder`] takes a [`StoreLocation`] (`s3://bucket/prefix` or a directory) and
//! refuses an S3 server that does not honour conditional puts.
//!
//! ```
//! use touchline_store::{ArmState, EpisodeId, FrameIndex, FrameRecord, Store, TrackingState, frames_to_batch, TableName};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! # let dir = tempfile::tempdir()?;
//! let runtime = tokio::runtime::Runtime::new()?;
//! runtime.block_on(async {
//!     let store = Store::builder(dir.path()).init_if_missing().open().await?;
//!     let episode = EpisodeId::new("demo-0")?;
//!     let frame = FrameRecord {
//!         episode: episode.clone(),
//!         index: FrameIndex(0),
//!         timestamp_s: 0.0,
//!         arms: vec![ArmState::from_parts([0.4, 0.0, 0.2], [0.0, 0.0, 0.0, 1.0], 0.08, TrackingState::Ok)?],
//!         joint_positions: None,
//!         force_fields: vec![],
//!         wrench: vec![],
//!         recorded_state: None,
//!         recorded_action: None,
//!     };
//!     let mut txn = store.begin().await?;
//!     txn.write_table(TableName::Frames, &[frames_to_batch(&[frame.clone()])?]).await?;
//!     txn.commit("one frame").await?;
//!     let snapshot = store.snapshot(None).await?;
//!     assert_eq!(snapshot.frames(&episode).await?, vec![frame]);
//!     Ok::<_, touchline_store::StoreError>(())
//! })?;
//! # Ok(())
//! # }
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod checksum;
mod compact;
mod cpu;
mod curate;
mod edits;
mod error;
mod ids;
mod lineage;
mod location;
mod maintenance;
mod manifest;
mod merge;
mod query;
mod ratings;
mod records;
mod retention;
mod schema;
mod store;
mod writer;

pub use checksum::{ROW_CHECKSUM, VALUE_CHECKSUMS};
pub use compact::{
    CompactReport, CompactRequest, CompactedFile, DEFAULT_COMPACT_AFTER, DEFAULT_MIN_DELETED_FRACTION, compact,
};
pub use cpu::{
    CpuTask, cpu_threads, init_cpu_threads, par_map, par_map_on, spawn_cpu, spawn_cpu_future, spawn_cpu_long,
};
pub use curate::{EditReport, EditRequest, EpisodeChange, EpisodeSelection, UsedBy, edit_episodes};
pub use edits::{EditEntry, EpisodeCuration, EpisodeEdit, Outcome, Tag};
pub use error::{Result, StoreError, error_line};
pub use ids::{CollectionSystem, EpisodeId, FrameIndex, StreamName, TableName, TrackingState};
pub use lineage::{EpisodeLineage, LINEAGE_DIR, Lineage, UseKind, UseRecord, use_id};
pub use location::{S3Settings, StoreLocation};
pub use maintenance::{
    GcReport, LogEntry, SizeInfo, SnapshotFile, SqlDialect, StoreInfo, TableInfo, VerifyReport, sql_views,
};
pub use manifest::{
    DATA_DIR, DataFile, EpisodeSpan, Manifest, Operation, OperationKind, SourceRecord, TableState, UploadOrigin,
    VERSIONS_DIR, manifest_path,
};
pub use merge::{MergeReport, MergeRequest, merge_store};
pub use query::{
    Column as QueryColumn, ColumnKind as QueryColumnKind, Comparison as QueryComparison, EpisodeQuery,
    Expr as QueryExpr, Literal as QueryLiteral,
};
pub use ratings::{MAX_SATISFACTION, OperatorRating, OperatorRatings, RATINGS_ATTACHMENT, rate_operator};
pub use records::{
    ARM_COLUMNS, ArmState, EpisodeEmbeddings, EpisodeQuality, EpisodeRecord, EpisodeScores, FORCE_FIELD_COLS,
    FORCE_FIELD_LEN, FORCE_FIELD_ROWS, ForceField, FrameRecord, JointQuality, MediaRecord, QUATERNION_NORM_TOLERANCE,
    RgbImage, VideoSampleRecord, arms_from_batch, embeddings_to_batch, episodes_from_batch, episodes_to_batch,
    frames_from_batch, frames_to_batch, joints_from_batch, media_from_batch, media_to_batch, scores_to_batch,
    video_from_batch, video_to_batch,
};
pub use retention::{DEFAULT_RETENTION, EXPIRED_MARKER, Expiry};
pub use schema::{
    FORMAT_VERSION, TRAIN_IMAGE_SIDE, embeddings_schema, episodes_schema, frames_schema, media_schema,
    schema_fingerprint, schema_for, scores_schema, video_schema,
};
pub use store::{CommitOutcome, FrameSample, Snapshot, Store, StoreBuilder, StoreOptions, Transaction};
pub use writer::{TableWriter, writer_properties};

/// Re-exported so that callers build batches with the same arrow version.
pub use arrow;
pub use nalgebra;
