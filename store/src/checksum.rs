//! A CRC-32 per row, written beside every row of a data file and checked when a read decodes
//! all of a row's columns: a flipped byte in a data file is found by the read that would
//! serve it, not only by `verify`. arrow-rs reads Parquet page checksums but does not write
//! them, so the check lives in the data instead.
//!
//! The checksum is over the row's arrow row-format encoding (`arrow::row`), which is the same
//! for the same values of the same schema, however the file splits them into pages. The
//! column is a storage detail: writers append it, readers strip it, tables' schemas (and
//! their fingerprints) do not name it; files written before it existed carry none and are
//! read unchecked.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef, UInt32Type};
use arrow::row::{RowConverter, SortField};

use crate::error::{Result, StoreError};

/// The name of the checksum column, last in every data file written with it.
pub const ROW_CHECKSUM: &str = "_row_crc32";

/// The file schema of a table: its columns, then the checksum.
pub(crate) fn with_checksum(schema: &Schema) -> SchemaRef {
    let mut fields: Vec<Arc<Field>> = schema.fields().iter().cloned().collect();
    fields.push(Arc::new(Field::new(ROW_CHECKSUM, DataType::UInt32, false)));
    Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
}

/// Whether a file's schema ends with the checksum column.
pub(crate) fn has_checksum(schema: &Schema) -> bool {
    schema.fields().last().is_some_and(|f| f.name() == ROW_CHECKSUM)
}

fn checksums(path: &str, columns: &[ArrayRef]) -> Result<Vec<u32>> {
    let arrow = |source| StoreError::Arrow {
        context: format!("{path}: row checksums"),
        source,
    };
    let fields = columns.iter().map(|c| SortField::new(c.data_type().clone())).collect();
    let converter = RowConverter::new(fields).map_err(arrow)?;
    let rows = converter.convert_columns(columns).map_err(arrow)?;
    Ok(rows.iter().map(|row| crc32fast::hash(row.as_ref())).collect())
}

/// `batch` (of the table's schema) with its checksum column appended.
pub(crate) fn append(path: &str, batch: &RecordBatch) -> Result<RecordBatch> {
    let sums: ArrayRef = Arc::new(UInt32Array::from(checksums(path, batch.columns())?));
    let mut columns = batch.columns().to_vec();
    columns.push(sums);
    RecordBatch::try_new(with_checksum(&batch.schema()), columns).map_err(|source| StoreError::Arrow {
        context: format!("{path}: row checksums"),
        source,
    })
}

/// Checks every row of a batch read with all its columns against its checksum column, and
/// returns the batch without it. A mismatch names the file and the row's episode and frame.
pub(crate) fn verify_and_strip(path: &str, batch: RecordBatch) -> Result<RecordBatch> {
    let Some(last) = batch.num_columns().checked_sub(1) else {
        return Ok(batch);
    };
    if !has_checksum(&batch.schema()) {
        return Ok(batch);
    }
    let stored = batch
        .column(last)
        .as_primitive_opt::<UInt32Type>()
        .ok_or_else(|| StoreError::CorruptDataFile {
            path: path.to_owned(),
            reason: format!("column {ROW_CHECKSUM} is not uint32"),
        })?
        .clone();
    let data = batch
        .project(&(0..last).collect::<Vec<_>>())
        .map_err(|source| StoreError::Arrow {
            context: format!("{path}: row checksums"),
            source,
        })?;
    let computed = checksums(path, data.columns())?;
    if let Some(row) = computed
        .iter()
        .zip(stored.values().iter())
        .position(|(computed, stored)| computed != stored)
    {
        return Err(StoreError::RowChecksum {
            path: path.to_owned(),
            row: describe_row(&data, row),
        });
    }
    Ok(data)
}

/// `episode E frame K` where the columns say so, else the row's place in the batch read.
fn describe_row(batch: &RecordBatch, row: usize) -> String {
    let episode = batch
        .column_by_name("episode_id")
        .and_then(|c| c.as_string_opt::<i32>())
        .filter(|c| row < c.len())
        .map(|c| c.value(row).to_owned());
    let frame = batch
        .column_by_name("frame_index")
        .and_then(|c| c.as_primitive_opt::<UInt32Type>())
        .filter(|c| row < c.len())
        .map(|c| c.value(row));
    match (episode, frame) {
        (Some(e), Some(f)) => format!("the row of episode {e} frame {f}"),
        (Some(e), None) => format!("the row of episode {e}"),
        _ => format!("row {row} of the rows read"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{BinaryArray, StringArray};

    fn batch() -> RecordBatch {
        let schema = Arc::new(Schema::new(vec![
            Field::new("episode_id", DataType::Utf8, false),
            Field::new("frame_index", DataType::UInt32, false),
            Field::new("bytes", DataType::Binary, false),
        ]));
        RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from(vec!["a", "a"])),
                Arc::new(UInt32Array::from(vec![0, 1])),
                Arc::new(BinaryArray::from(vec![&b"one"[..], &b"two"[..]])),
            ],
        )
        .unwrap()
    }

    #[test]
    fn a_checked_batch_comes_back_as_written_and_a_changed_byte_is_named() {
        let written = append("f.parquet", &batch()).unwrap();
        assert!(has_checksum(&written.schema()));
        assert_eq!(verify_and_strip("f.parquet", written.clone()).unwrap(), batch());
        // The same values sliced differently check the same.
        assert_eq!(
            verify_and_strip("f.parquet", written.slice(1, 1)).unwrap(),
            batch().slice(1, 1)
        );

        let mut columns = written.columns().to_vec();
        columns[2] = Arc::new(BinaryArray::from(vec![&b"one"[..], &b"twO"[..]]));
        let flipped = RecordBatch::try_new(written.schema(), columns).unwrap();
        let err = verify_and_strip("f.parquet", flipped).unwrap_err();
        assert!(matches!(err, StoreError::RowChecksum { .. }), "{err}");
        assert_eq!(
            err.to_string(),
            "f.parquet: the row of episode a frame 1 does not match its checksum (the file changed after it was written)"
        );
    }

    #[test]
    fn files_without_the_column_are_read_unchecked() {
        assert_eq!(verify_and_strip("old.parquet", batch()).unwrap(), batch());
    }
}
