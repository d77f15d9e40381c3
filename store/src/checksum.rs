//! A CRC-32 per row, written beside every row of a data file and checked when a read decodes
//! all of a row's columns: a flipped byte in a data file is found by the read that would
//! serve it, not only by `verify`. arrow-rs reads Parquet page checksums but does not write
//! them, so the check lives in the data instead.
//!
//! The checksum is over the row's values in column order (docs/FORMAT.md gives the byte
//! encoding): the same for the same values of the same schema, however the file splits them
//! into pages or a read slices them, and one contiguous update for the large fixed-width
//! columns (pixels, force fields). The column is a storage detail: writers append it, readers strip it, tables' schemas (and
//! their fingerprints) do not name it; files written before it existed carry none and are
//! read unchecked.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch, UInt32Array};
use arrow::datatypes::{ArrowPrimitiveType, DataType, Field, Schema, SchemaRef, UInt32Type};

use crate::error::{Result, StoreError};

/// The name of the checksum column, last in every data file written with it.
pub const ROW_CHECKSUM: &str = "_row_crc32";

/// The file schema of a table: its columns, then the checksum.
pub(crate) fn with_checksum(schema: &Schema) -> SchemaRef {
    let mut fields: Vec<Arc<Field>> = schema.fields().iter().cloned().collect();
    fields.push(Arc::new(Field::new(ROW_CHECKSUM, DataType::UInt32, false)));
    Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
}

/// A file's table columns: its schema less the checksum column, where it has one.
pub(crate) fn without_checksum(schema: &Schema) -> Schema {
    let keep = schema.fields().len() - usize::from(has_checksum(schema));
    Schema::new(schema.fields().iter().take(keep).cloned().collect::<Vec<_>>())
}

/// Whether a file's schema ends with the checksum column.
pub(crate) fn has_checksum(schema: &Schema) -> bool {
    schema.fields().last().is_some_and(|f| f.name() == ROW_CHECKSUM)
}

fn checksums(path: &str, columns: &[ArrayRef], fields: &[Arc<Field>]) -> Result<Vec<u32>> {
    let rows = columns.first().map_or(0, |c| c.len());
    let mut out = Vec::with_capacity(rows);
    for row in 0..rows {
        let mut hasher = crc32fast::Hasher::new();
        for (column, field) in columns.iter().zip(fields) {
            hash_one(&mut hasher, column.as_ref(), field.is_nullable(), row).map_err(|reason| {
                StoreError::CorruptDataFile {
                    path: path.to_owned(),
                    reason: format!("row checksum of column {}: {reason}", field.name()),
                }
            })?;
        }
        out.push(hasher.finalize());
    }
    Ok(out)
}

/// The little-endian bytes of `len` values of a primitive array from `start`.
fn primitive_bytes<T: ArrowPrimitiveType>(array: &dyn Array, start: usize, len: usize) -> Option<&[u8]> {
    let width = std::mem::size_of::<T::Native>();
    let values = array.as_primitive_opt::<T>()?.values();
    values.inner().as_slice().get(start * width..(start + len) * width)
}

/// The bytes of `len` values from `start` where the type is fixed-width primitive.
fn fixed_width(array: &dyn Array, start: usize, len: usize) -> Option<Option<&[u8]>> {
    use arrow::datatypes::{
        Float32Type, Float64Type, Int8Type, Int16Type, Int32Type, Int64Type, UInt8Type, UInt16Type, UInt64Type,
    };
    Some(match array.data_type() {
        DataType::UInt8 => primitive_bytes::<UInt8Type>(array, start, len),
        DataType::UInt16 => primitive_bytes::<UInt16Type>(array, start, len),
        DataType::UInt32 => primitive_bytes::<UInt32Type>(array, start, len),
        DataType::UInt64 => primitive_bytes::<UInt64Type>(array, start, len),
        DataType::Int8 => primitive_bytes::<Int8Type>(array, start, len),
        DataType::Int16 => primitive_bytes::<Int16Type>(array, start, len),
        DataType::Int32 => primitive_bytes::<Int32Type>(array, start, len),
        DataType::Int64 => primitive_bytes::<Int64Type>(array, start, len),
        DataType::Float32 => primitive_bytes::<Float32Type>(array, start, len),
        DataType::Float64 => primitive_bytes::<Float64Type>(array, start, len),
        _ => return None,
    })
}

/// Hashes `len` values from `start`: one contiguous update for non-null fixed-width values
/// (the pixels, force fields and poses), value by value otherwise.
fn hash_range(
    hasher: &mut crc32fast::Hasher,
    array: &dyn Array,
    nullable: bool,
    start: usize,
    len: usize,
) -> std::result::Result<(), String> {
    if !nullable && let Some(bytes) = fixed_width(array, start, len) {
        hasher.update(bytes.ok_or("values past the array's end")?);
        return Ok(());
    }
    for i in start..start + len {
        hash_one(hasher, array, nullable, i)?;
    }
    Ok(())
}

/// Hashes value `i`: nullable values start with a validity byte (a null is that byte only,
/// whatever its slot holds); strings, binaries and lists with their length (u32 LE).
fn hash_one(
    hasher: &mut crc32fast::Hasher,
    array: &dyn Array,
    nullable: bool,
    i: usize,
) -> std::result::Result<(), String> {
    if i >= array.len() {
        return Err(format!("value {i} past the array's {} values", array.len()));
    }
    if nullable {
        if array.is_null(i) {
            hasher.update(&[0]);
            return Ok(());
        }
        hasher.update(&[1]);
    }
    let length = |n: usize| u32::try_from(n).unwrap_or(u32::MAX).to_le_bytes();
    if let Some(bytes) = fixed_width(array, i, 1) {
        hasher.update(bytes.ok_or("value past the array's end")?);
        return Ok(());
    }
    match array.data_type() {
        DataType::Boolean => {
            let bools = array.as_boolean_opt().ok_or("not a boolean array")?;
            hasher.update(&[u8::from(bools.value(i))]);
        }
        DataType::Utf8 => {
            let value = array
                .as_string_opt::<i32>()
                .ok_or("not a utf8 array")?
                .value(i)
                .as_bytes();
            hasher.update(&length(value.len()));
            hasher.update(value);
        }
        DataType::Binary => {
            let value = array.as_binary_opt::<i32>().ok_or("not a binary array")?.value(i);
            hasher.update(&length(value.len()));
            hasher.update(value);
        }
        DataType::List(item) => {
            let list = array.as_list_opt::<i32>().ok_or("not a list array")?;
            let offsets = list.value_offsets();
            let (Some(&a), Some(&b)) = (offsets.get(i), offsets.get(i + 1)) else {
                return Err("list offsets end early".into());
            };
            let (a, b) = (usize::try_from(a).unwrap_or(0), usize::try_from(b).unwrap_or(0));
            hasher.update(&length(b.saturating_sub(a)));
            hash_range(
                hasher,
                list.values().as_ref(),
                item.is_nullable(),
                a,
                b.saturating_sub(a),
            )?;
        }
        DataType::FixedSizeList(item, size) => {
            let list = array.as_fixed_size_list_opt().ok_or("not a fixed-size list array")?;
            let size = usize::try_from(*size).unwrap_or(0);
            let start = usize::try_from(list.value_offset(i)).unwrap_or(0);
            hash_range(hasher, list.values().as_ref(), item.is_nullable(), start, size)?;
        }
        other => return Err(format!("type {other} has no checksum encoding")),
    }
    Ok(())
}

/// `batch` (of the table's schema) with its checksum column appended.
pub(crate) fn append(path: &str, batch: &RecordBatch) -> Result<RecordBatch> {
    let schema = batch.schema();
    let sums: ArrayRef = Arc::new(UInt32Array::from(checksums(path, batch.columns(), schema.fields())?));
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
    let computed = checksums(path, data.columns(), data.schema().fields())?;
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
