//! Writing one immutable Parquet data file of a table, streaming through a local spool file.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::sync::Arc;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::UInt32Type;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, WriteMultipart};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use sha2::{Digest, Sha256};

use crate::error::{Result, StoreError};
use crate::ids::{EpisodeId, TableName};
use crate::manifest::{DATA_DIR, DataFile, EpisodeSpan};
use crate::schema::{describe_schema, schema_for, schemas_agree};

/// Rows per data page of `frames`: small pages keep a single-frame read to a few KiB of
/// low-dimensional columns; the force-field column is bounded by bytes instead.
const FRAMES_PAGE_ROWS: usize = 256;
const FRAMES_PAGE_BYTES: usize = 64 * 1024;
const FRAMES_ROW_GROUP_ROWS: usize = 16 * 1024;
const FRAMES_ROW_GROUP_BYTES: usize = 8 * 1024 * 1024;
/// Media rows are 100+ KiB each: one row per page, so a random take reads one image only.
const MEDIA_ROW_GROUP_ROWS: usize = 64;
/// Samples per row group of a video table: a row group is what a reader decompresses to reach
/// one episode's run, and compressed samples are small (a few kB each at lerobot's sizes).
const VIDEO_ROW_GROUP_ROWS: usize = 1024;
/// Pages of `frames`' value checksums (40 bytes a row): a take of one frame's force fields
/// then reads about a kilobyte of checksums beside its 64 KiB page, not the 10 KiB of 256 rows.
const FRAMES_CHECKSUM_PAGE_BYTES: usize = 1024;
pub(crate) const UPLOAD_CHUNK: usize = 8 * 1024 * 1024;

/// Parquet settings of each table (measured in docs/BENCHMARKS.md).
/// Compression of training-resolution pixels (TOUCHLINE_PIXEL_CODEC=zstd1|lz4|none, for the
/// benchmark that picks the default).
fn pixel_compression() -> Compression {
    match std::env::var("TOUCHLINE_PIXEL_CODEC").as_deref() {
        Ok("lz4") => Compression::LZ4_RAW,
        Ok("none") => Compression::UNCOMPRESSED,
        _ => Compression::ZSTD(ZstdLevel::try_new(1).unwrap_or_default()),
    }
}

/// The leaf of the value checksums (`_value_crc32`, a list of uint32) in the Parquet schema.
fn value_checksums_leaf() -> ColumnPath {
    ColumnPath::from(crate::checksum::VALUE_CHECKSUMS)
}

/// The Parquet writer settings of `table` (compression, page index, statistics).
pub fn writer_properties(table: &TableName) -> WriterProperties {
    let zstd = |level| Compression::ZSTD(ZstdLevel::try_new(level).unwrap_or_default());
    let base = WriterProperties::builder()
        .set_created_by(format!("touchline {}", env!("CARGO_PKG_VERSION")))
        .set_statistics_enabled(EnabledStatistics::Page)
        .set_compression(zstd(3))
        // Checksums are random: no dictionary, no min/max worth keeping, and nothing for
        // compression to gain (the value checksums are read beside every projection).
        .set_column_dictionary_enabled(ColumnPath::from(crate::checksum::ROW_CHECKSUM), false)
        .set_column_statistics_enabled(ColumnPath::from(crate::checksum::ROW_CHECKSUM), EnabledStatistics::None)
        .set_column_dictionary_enabled(value_checksums_leaf(), false)
        .set_column_statistics_enabled(value_checksums_leaf(), EnabledStatistics::None)
        .set_column_compression(value_checksums_leaf(), Compression::UNCOMPRESSED);
    match table {
        TableName::Episodes | TableName::Scores => base.build(),
        // Embeddings are read a frame at a time, like media: small pages.
        TableName::Embeddings { .. } => base
            .set_max_row_group_row_count(Some(FRAMES_ROW_GROUP_ROWS))
            .set_data_page_row_count_limit(FRAMES_PAGE_ROWS)
            .set_write_batch_size(FRAMES_PAGE_ROWS)
            .set_column_dictionary_enabled(
                ColumnPath::from(vec!["embedding".into(), "list".into(), "item".into()]),
                false,
            )
            .build(),
        TableName::Frames => base
            .set_max_row_group_row_count(Some(FRAMES_ROW_GROUP_ROWS))
            // Force fields make rows 17 KiB: bound the writer's buffered row group by bytes too.
            .set_max_row_group_bytes(Some(FRAMES_ROW_GROUP_BYTES))
            .set_data_page_row_count_limit(FRAMES_PAGE_ROWS)
            .set_write_batch_size(FRAMES_PAGE_ROWS)
            .set_data_page_size_limit(FRAMES_PAGE_BYTES)
            .set_column_data_page_size_limit(value_checksums_leaf(), FRAMES_CHECKSUM_PAGE_BYTES)
            .set_column_dictionary_enabled(
                ColumnPath::from(vec![
                    "force_fields".into(),
                    "list".into(),
                    "item".into(),
                    "list".into(),
                    "item".into(),
                ]),
                false,
            )
            .build(),
        TableName::Media(_) => base
            .set_max_row_group_row_count(Some(MEDIA_ROW_GROUP_ROWS))
            .set_data_page_row_count_limit(1)
            .set_write_batch_size(1)
            .set_column_compression(ColumnPath::from("pixels"), pixel_compression())
            .set_column_dictionary_enabled(ColumnPath::from("pixels"), false)
            .set_column_dictionary_enabled(ColumnPath::from("original"), false)
            .set_column_statistics_enabled(ColumnPath::from("pixels"), EnabledStatistics::None)
            .set_column_statistics_enabled(ColumnPath::from("original"), EnabledStatistics::None)
            .build(),
        // Samples are compressed already; the sample entry repeats on every row (a dictionary
        // holds it once).
        TableName::Video(_) => base
            .set_max_row_group_row_count(Some(VIDEO_ROW_GROUP_ROWS))
            .set_column_compression(ColumnPath::from("data"), Compression::UNCOMPRESSED)
            .set_column_dictionary_enabled(ColumnPath::from("data"), false)
            .set_column_statistics_enabled(ColumnPath::from("data"), EnabledStatistics::None)
            .set_column_statistics_enabled(ColumnPath::from("sample_entry"), EnabledStatistics::None)
            .build(),
    }
}

/// A `Write` that hashes what passes through it.
struct HashingFile {
    file: BufWriter<File>,
    hasher: Sha256,
    written: u64,
}

impl Write for HashingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        // `write` returns at most `buf.len()`.
        self.hasher.update(buf.get(..n).unwrap_or(buf));
        self.written += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Streams record batches of one table into a new data file.
///
/// Rows of one episode must be contiguous and, for `frames` and media tables, numbered
/// `0, 1, 2, ...` by `frame_index`: that is what lets a reader find frame `k` of an episode
/// at row `first_row + k` without scanning.
pub struct TableWriter {
    table: TableName,
    path: String,
    spool: tempfile::NamedTempFile,
    /// The local store's root where the spool sits inside it: the finished file is renamed
    /// into place rather than copied through the object store.
    local_root: Option<std::path::PathBuf>,
    writer: ArrowWriter<HashingFile>,
    spans: Vec<EpisodeSpan>,
    rows: u64,
}

impl std::fmt::Debug for TableWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TableWriter")
            .field("table", &self.table)
            .field("path", &self.path)
            .field("rows", &self.rows)
            .finish()
    }
}

impl TableWriter {
    /// A writer spooling to a file in a local store's `_staging/` (where `gc` finds what a
    /// killed writer left; `local_root` is the store's root), or the system's temporary folder
    /// for any other store.
    pub(crate) fn new(table: TableName, local_root: Option<&std::path::Path>) -> Result<Self> {
        let path = format!("{DATA_DIR}/{table}/{}.parquet", uuid::Uuid::new_v4().simple());
        let dir = local_root.map_or_else(std::env::temp_dir, |root| root.join(crate::manifest::STAGING_DIR));
        std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io {
            path: dir.clone(),
            source,
        })?;
        let spool = tempfile::Builder::new()
            .prefix("spool-")
            .suffix(".parquet")
            .tempfile_in(&dir)
            .map_err(|source| StoreError::Io { path: dir, source })?;
        let file = spool.reopen().map_err(|source| StoreError::Io {
            path: spool.path().to_owned(),
            source,
        })?;
        let sink = HashingFile {
            file: BufWriter::new(file),
            hasher: Sha256::new(),
            written: 0,
        };
        let writer = ArrowWriter::try_new(
            sink,
            crate::checksum::with_checksums(&schema_for(&table)),
            Some(writer_properties(&table)),
        )
        .map_err(|source| StoreError::Parquet {
            path: path.clone(),
            source,
        })?;
        Ok(TableWriter {
            table,
            path,
            spool,
            local_root: local_root.map(std::path::Path::to_owned),
            writer,
            spans: Vec::new(),
            rows: 0,
        })
    }

    /// The table this writer writes.
    pub fn table(&self) -> &TableName {
        &self.table
    }

    /// Appends a batch; its schema must be the table's.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        let expected = schema_for(&self.table);
        if !schemas_agree(&expected, &batch.schema()) {
            return Err(StoreError::SchemaMismatch {
                path: self.path.clone(),
                table: self.table.to_string(),
                expected: describe_schema(&expected),
                found: describe_schema(&batch.schema()),
            });
        }
        self.track_spans(batch)?;
        let checked = crate::checksum::append(&self.path, batch)?;
        self.writer.write(&checked).map_err(|source| StoreError::Parquet {
            path: self.path.clone(),
            source,
        })
    }

    fn track_spans(&mut self, batch: &RecordBatch) -> Result<()> {
        let table = self.table.to_string();
        let bad = |column: &str, expected: &str| StoreError::BadColumn {
            table: table.clone(),
            column: column.into(),
            expected: expected.into(),
        };
        let episodes = batch
            .column_by_name("episode_id")
            .and_then(|c| c.as_string_opt::<i32>())
            .ok_or_else(|| bad("episode_id", "utf8"))?;
        // The column that numbers an episode's rows from 0: frames in every per-frame table,
        // samples in decode order in a video table.
        let sequence = match self.table {
            TableName::Episodes => None,
            TableName::Video(_) => Some("sample_index"),
            _ => Some("frame_index"),
        };
        let frame_index = match sequence {
            None => None,
            Some(name) => Some(
                batch
                    .column_by_name(name)
                    .and_then(|c| c.as_primitive_opt::<UInt32Type>())
                    .ok_or_else(|| bad(name, "uint32"))?,
            ),
        };
        for row in 0..batch.num_rows() {
            let id = episodes.value(row);
            let continues = self.spans.last().is_some_and(|s| s.episode.as_str() == id);
            if !continues {
                if self.spans.iter().any(|s| s.episode.as_str() == id) {
                    return Err(StoreError::invalid(
                        "episode_id",
                        format!("the rows of episode {id} contiguous in table {table}"),
                        "rows of another episode in between",
                    ));
                }
                self.spans.push(EpisodeSpan {
                    episode: EpisodeId::new(id)?,
                    first_row: self.rows + row as u64,
                    rows: 0,
                });
            }
            let Some(span) = self.spans.last_mut() else {
                continue;
            };
            if let Some(frames) = frame_index
                && (frames.is_null(row) || u64::from(frames.value(row)) != span.rows)
            {
                return Err(StoreError::invalid(
                    sequence.unwrap_or("frame_index"),
                    format!(
                        "row {} of episode {id} in table {table} (numbered from 0 without gaps)",
                        span.rows
                    ),
                    frames.value(row).to_string(),
                ));
            }
            span.rows += 1;
        }
        self.rows += batch.num_rows() as u64;
        Ok(())
    }

    /// Closes the file and uploads it under its unique name; the file belongs to no version
    /// until a transaction that lists it commits.
    pub(crate) async fn finish(self, objects: &Arc<dyn ObjectStore>) -> Result<DataFile> {
        let TableWriter {
            path,
            spool,
            local_root,
            writer,
            spans,
            rows,
            ..
        } = self;
        let mut sink = writer.into_inner().map_err(|source| StoreError::Parquet {
            path: path.clone(),
            source,
        })?;
        sink.flush().map_err(|source| StoreError::Io {
            path: spool.path().to_owned(),
            source,
        })?;
        let sha256 = hex::encode(sink.hasher.finalize());
        let size = sink.written;
        drop(sink.file);

        let io_err = |source| StoreError::Io {
            path: spool.path().to_owned(),
            source,
        };
        let file = DataFile {
            path,
            size,
            sha256,
            rows,
            added_in: 0,
            episodes: spans,
        };
        if let Some(root) = local_root {
            // Same filesystem (the spool is in the store's `_staging/`): a rename, where the
            // upload would read and write every byte again. The name is new (a UUID), and
            // `noclobber` keeps it that way.
            let target = root.join(&file.path);
            if let Some(parent) = target.parent() {
                std::fs::create_dir_all(parent).map_err(|source| StoreError::Io {
                    path: parent.to_owned(),
                    source,
                })?;
            }
            spool.persist_noclobber(&target).map_err(|e| StoreError::Io {
                path: target,
                source: e.error,
            })?;
            return Ok(file);
        }
        let path = file.path.clone();
        let location = ObjectPath::from(path.as_str());
        let upload = objects
            .put_multipart(&location)
            .await
            .map_err(|e| StoreError::object_store(&path, e))?;
        let mut upload = WriteMultipart::new_with_chunk_size(upload, UPLOAD_CHUNK);
        let mut spooled = spool.reopen().map_err(io_err)?;
        let mut buffer = vec![0u8; UPLOAD_CHUNK];
        loop {
            let n = spooled.read(&mut buffer).map_err(io_err)?;
            if n == 0 {
                break;
            }
            upload
                .wait_for_capacity(4)
                .await
                .map_err(|e| StoreError::object_store(&path, e))?;
            upload.write(buffer.get(..n).unwrap_or(&buffer));
        }
        upload.finish().await.map_err(|e| StoreError::object_store(&path, e))?;
        Ok(file)
    }
}
