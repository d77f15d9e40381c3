//! CRC-32s written beside the values of every data file and checked by every read that
//! decodes them: a flipped byte in a data file is found by the read that would serve it, not
//! only by `verify`. arrow-rs reads Parquet page checksums but does not write them (parquet
//! 58: `crc: None`), so the checks live in the data instead.
//!
//! Two columns follow a table's own (docs/FORMAT.md gives the byte encoding):
//!
//! - `_value_crc32`: per row, one CRC-32 per table column, of that value's encoding. A read
//!   of a few columns (the pair sampler's pixels, embeddings and force fields, the arm
//!   tracks) reads this one column beside them and checks just the values it decodes.
//! - `_row_crc32`: the CRC-32 of the whole row's encoding, value checksums included. A read
//!   of whole rows (`take`, scans) checks it, one pass over the row.
//!
//! Why a checksum per value rather than widening a projection to whole rows and checking the
//! row checksum: a projection reads a small part of a row (the sampler's 150 KiB of pixels
//! without the encoded `original`; arm poses without the 17 KiB of force fields per frame),
//! and the row checksum would read and decode every other column as well. The value checksums
//! cost one small page per table read (40 bytes per media row) and one CRC pass over exactly
//! the bytes served. Why one list column rather than a checksum column per table column: a
//! take of whole rows then reads one more page per table instead of one per column (media
//! tables write a page per row and column), and footers grow by one column.
//!
//! Both are the same for the same values of the same schema, however the file splits them
//! into pages or a read slices them, with one contiguous update for the large fixed-width
//! values (pixels, force fields). The columns are a storage detail: writers append them,
//! readers strip them, tables' schemas (and their fingerprints) do not name them. Files
//! written before `_value_crc32` existed (format 3) have the row checksum only: their whole
//! rows are checked, their projections read unchecked; files before `_row_crc32` have none.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeBinaryArray, RecordBatch, UInt32Array};
use arrow::datatypes::{ArrowPrimitiveType, DataType, Field, FieldRef, Schema, SchemaRef, UInt32Type};

use crate::error::{Result, StoreError};

/// The name of the row checksum column, last in every data file written with it.
pub const ROW_CHECKSUM: &str = "_row_crc32";

/// The name of the value checksum column (one CRC-32 per table column), just before
/// [`ROW_CHECKSUM`] in every data file written with it.
pub const VALUE_CHECKSUMS: &str = "_value_crc32";

/// Whether `name` is one of the checksum columns (the store's, not a table's).
pub(crate) fn is_checksum_column(name: &str) -> bool {
    name == ROW_CHECKSUM || name == VALUE_CHECKSUMS
}

/// The item of the value checksum list of layouts 4 to 6: one uint32 per table column, never
/// null.
#[cfg(test)]
fn value_item() -> FieldRef {
    Arc::new(Field::new("item", DataType::UInt32, false))
}

/// The number of entries of `_value_crc32` for `columns` table columns (a table has a few
/// dozen).
fn list_size(columns: usize) -> i32 {
    i32::try_from(columns).unwrap_or(i32::MAX)
}

/// The file schema of a table: its columns, their value checksums, then the row checksum.
pub(crate) fn with_checksums(schema: &Schema) -> SchemaRef {
    let mut fields: Vec<FieldRef> = schema.fields().iter().cloned().collect();
    let width = list_size(schema.fields().len());
    // One fixed-size binary of little-endian u32s, not a list of them (layouts 4 to 6): a flat
    // column has no repetition levels to decode, which made reading it beside a take's
    // pixels a third of the checks' cost (docs/BENCHMARKS.md, "Value checksums").
    fields.push(Arc::new(Field::new(
        VALUE_CHECKSUMS,
        DataType::FixedSizeBinary(width.saturating_mul(4)),
        false,
    )));
    fields.push(Arc::new(Field::new(ROW_CHECKSUM, DataType::UInt32, false)));
    Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
}

/// How many of a file's columns are its table's: all but the trailing checksum columns, of
/// whichever layout wrote it (none; `_row_crc32`; `_value_crc32`, `_row_crc32`).
pub(crate) fn table_columns(schema: &Schema) -> usize {
    let fields = schema.fields();
    let mut keep = fields.len();
    for name in [ROW_CHECKSUM, VALUE_CHECKSUMS] {
        if let Some(last) = keep.checked_sub(1)
            && fields.get(last).is_some_and(|f| f.name() == name)
        {
            keep = last;
        }
    }
    keep
}

/// A file's table columns: its schema less the checksum columns, where it has them.
pub(crate) fn without_checksums(schema: &Schema) -> Schema {
    let keep = table_columns(schema);
    Schema::new(schema.fields().iter().take(keep).cloned().collect::<Vec<_>>())
}

/// Where a file's schema has the value checksums (files written before them have none).
pub(crate) fn value_checksums_at(schema: &Schema) -> Option<usize> {
    let at = schema.fields().iter().position(|f| f.name() == VALUE_CHECKSUMS)?;
    (at >= table_columns(schema)).then_some(at)
}

fn encoding_error(path: &str, column: &str, reason: String) -> StoreError {
    StoreError::CorruptDataFile {
        path: path.to_owned(),
        reason: format!("checksum of column {column}: {reason}"),
    }
}

fn checksums(path: &str, columns: &[ArrayRef], fields: &[Arc<Field>]) -> Result<Vec<u32>> {
    let rows = columns.first().map_or(0, |c| c.len());
    let mut out = Vec::with_capacity(rows);
    for row in 0..rows {
        let mut hasher = crc32fast::Hasher::new();
        for (column, field) in columns.iter().zip(fields) {
            hash_one(&mut hasher, column.as_ref(), field.is_nullable(), row)
                .map_err(|reason| encoding_error(path, field.name(), reason))?;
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
        // Fixed-size binaries (the value checksums of layout 7) are their bytes, as
        // fixed-width values are.
        DataType::FixedSizeBinary(_) => {
            let value = array
                .as_fixed_size_binary_opt()
                .ok_or("not a fixed-size binary array")?;
            hasher.update(value.value(i));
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

/// `batch` (of the table's schema) with its value and row checksums appended.
pub(crate) fn append(path: &str, batch: &RecordBatch) -> Result<RecordBatch> {
    let schema = batch.schema();
    let (rows, width) = (batch.num_rows(), batch.num_columns());
    let mut values: Vec<u32> = Vec::with_capacity(rows * width);
    let mut row_sums: Vec<u32> = Vec::with_capacity(rows);
    for row in 0..rows {
        let first = values.len();
        let mut whole = crc32fast::Hasher::new();
        for (column, field) in batch.columns().iter().zip(schema.fields()) {
            let mut one = crc32fast::Hasher::new();
            hash_one(&mut one, column.as_ref(), field.is_nullable(), row)
                .map_err(|reason| encoding_error(path, field.name(), reason))?;
            // A row's encoding is its values' encodings one after the other: combining their
            // CRCs gives the row's without hashing the values twice.
            whole.combine(&one);
            values.push(one.finalize());
        }
        // The row checksum covers the value checksums too (they are columns of the row, as
        // other readers see it: docs/FORMAT.md).
        for sum in values.get(first..).unwrap_or_default() {
            whole.update(&sum.to_le_bytes());
        }
        row_sums.push(whole.finalize());
    }
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let sums = FixedSizeBinaryArray::try_new(list_size(width).saturating_mul(4), bytes.into(), None)
        .map_err(|e| StoreError::arrow(format!("{path}: value checksums"), e))?;
    let mut columns = batch.columns().to_vec();
    columns.push(Arc::new(sums));
    columns.push(Arc::new(UInt32Array::from(row_sums)));
    RecordBatch::try_new(with_checksums(&schema), columns)
        .map_err(|e| StoreError::arrow(format!("{path}: checksums"), e))
}

/// What files of layouts 4 to 6 held: `append`'s value checksums as a list of uint32 (the
/// same values, so the same row checksums).
#[cfg(test)]
pub(crate) fn append_list_checksums(path: &str, batch: &RecordBatch) -> Result<RecordBatch> {
    let written = append(path, batch)?;
    let at = batch.num_columns();
    let bytes = written.column(at).as_fixed_size_binary();
    let values: Vec<u32> = bytes
        .value_data()
        .chunks_exact(4)
        .filter_map(|b| b.try_into().ok().map(u32::from_le_bytes))
        .collect();
    let list = arrow::array::FixedSizeListArray::try_new(
        value_item(),
        list_size(at),
        Arc::new(UInt32Array::from(values)),
        None,
    )
    .map_err(|e| StoreError::arrow(format!("{path}: value checksums"), e))?;
    let mut fields: Vec<FieldRef> = written.schema().fields().iter().cloned().collect();
    fields[at] = Arc::new(Field::new(
        VALUE_CHECKSUMS,
        DataType::FixedSizeList(value_item(), list_size(at)),
        false,
    ));
    let mut columns = written.columns().to_vec();
    columns[at] = Arc::new(list);
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
        .map_err(|e| StoreError::arrow(format!("{path}: checksums"), e))
}

/// What files of format 3 held: `batch` with the row checksum (over its own columns) only.
#[cfg(test)]
pub(crate) fn append_row_checksum_only(path: &str, batch: &RecordBatch) -> Result<RecordBatch> {
    let schema = batch.schema();
    let sums: ArrayRef = Arc::new(UInt32Array::from(checksums(path, batch.columns(), schema.fields())?));
    let mut fields: Vec<FieldRef> = schema.fields().iter().cloned().collect();
    fields.push(Arc::new(Field::new(ROW_CHECKSUM, DataType::UInt32, false)));
    let mut columns = batch.columns().to_vec();
    columns.push(sums);
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).map_err(|source| StoreError::Arrow {
        context: format!("{path}: row checksums"),
        source,
    })
}

/// What a read of one data file checks its batches against, and how it names a row.
pub(crate) struct ReadCheck<'a> {
    /// The data file.
    pub(crate) path: &'a str,
    /// Its table.
    pub(crate) table: &'a str,
    /// The file's schema: a column's entry in `_value_crc32` is its place among the table's
    /// columns.
    pub(crate) file_schema: &'a Schema,
    /// Row `k` of the rows the read returned (all batches counted) in words, for errors:
    /// called only when a value does not match.
    pub(crate) describe: &'a (dyn Fn(usize) -> String + Sync),
}

/// Checks a batch read from a data file and returns it without the checksum columns. A read
/// of whole rows (the batch ends with `_row_crc32`) checks each row's checksum; a projection
/// (it reads `_value_crc32` beside its columns, where the file has one) checks each value it
/// holds. A batch without either, from a file written before them, comes back as it is.
/// `first` is the place of the batch's first row among the rows read.
pub(crate) fn verify_and_strip(check: &ReadCheck<'_>, batch: RecordBatch, first: usize) -> Result<RecordBatch> {
    let schema = batch.schema();
    let keep: Vec<usize> = schema
        .fields()
        .iter()
        .enumerate()
        .filter(|(_, f)| !is_checksum_column(f.name()))
        .map(|(i, _)| i)
        .collect();
    let Some(last) = schema.fields().len().checked_sub(1) else {
        return Ok(batch);
    };
    if keep.len() == schema.fields().len() {
        return Ok(batch);
    }
    if schema.fields().get(last).is_some_and(|f| f.name() == ROW_CHECKSUM) {
        verify_rows(check.path, &batch, last)?;
    } else if let Some(at) = schema.fields().iter().position(|f| f.name() == VALUE_CHECKSUMS) {
        verify_values(check, &batch, at, first)?;
    }
    batch.project(&keep).map_err(|source| StoreError::Arrow {
        context: format!("{}: checksums", check.path),
        source,
    })
}

/// Checks every row of a batch read with all its columns against its row checksum (column
/// `last`, over every column before it). A mismatch names the file and the row's episode
/// and frame.
fn verify_rows(path: &str, batch: &RecordBatch, last: usize) -> Result<()> {
    let stored = batch
        .column(last)
        .as_primitive_opt::<UInt32Type>()
        .ok_or_else(|| StoreError::CorruptDataFile {
            path: path.to_owned(),
            reason: format!("column {ROW_CHECKSUM} is not uint32"),
        })?;
    let schema = batch.schema();
    let fields = schema.fields().get(..last).unwrap_or_default();
    let columns = batch.columns().get(..last).unwrap_or_default();
    let computed = checksums(path, columns, fields)?;
    if let Some(row) = computed
        .iter()
        .zip(stored.values().iter())
        .position(|(computed, stored)| computed != stored)
    {
        return Err(StoreError::RowChecksum {
            path: path.to_owned(),
            row: describe_row(batch, row),
        });
    }
    Ok(())
}

/// Checks every value of a projected batch against its entry in the value checksums (column
/// `at`). A mismatch names the file, table, column and row, and both CRCs.
fn verify_values(check: &ReadCheck<'_>, batch: &RecordBatch, at: usize, first: usize) -> Result<()> {
    let corrupt = |reason: String| StoreError::CorruptDataFile {
        path: check.path.to_owned(),
        reason,
    };
    let width = table_columns(check.file_schema);
    let stored = stored_value_checksums(batch.column(at).as_ref(), width).map_err(corrupt)?;
    let schema = batch.schema();
    for (column, field) in batch.columns().iter().zip(schema.fields()) {
        if is_checksum_column(field.name()) {
            continue;
        }
        let entry = check
            .file_schema
            .index_of(field.name())
            .ok()
            .filter(|&k| k < width)
            .ok_or_else(|| corrupt(format!("column {} has no entry in {VALUE_CHECKSUMS}", field.name())))?;
        for row in 0..batch.num_rows() {
            let mut hasher = crc32fast::Hasher::new();
            hash_one(&mut hasher, column.as_ref(), field.is_nullable(), row)
                .map_err(|reason| encoding_error(check.path, field.name(), reason))?;
            let got = hasher.finalize();
            let expected = stored
                .get(row * width + entry)
                .ok_or_else(|| corrupt(format!("column {VALUE_CHECKSUMS} ends before row {row} of the batch")))?;
            if got != expected {
                return Err(StoreError::ValueChecksum {
                    path: check.path.to_owned(),
                    table: check.table.to_owned(),
                    column: field.name().clone(),
                    row: (check.describe)(first + row),
                    expected,
                    got,
                });
            }
        }
    }
    Ok(())
}

/// The value checksums of a batch, `width` per row, in either layout: `fixed_size_binary(4n)`
/// (little-endian u32s, layout 7) or `uint32[n]` (layouts 4 to 6).
enum StoredSums<'a> {
    Bytes(&'a [u8]),
    List(&'a [u32]),
}

impl StoredSums<'_> {
    fn get(&self, k: usize) -> Option<u32> {
        match self {
            Self::Bytes(bytes) => {
                let b: [u8; 4] = bytes.get(k * 4..k * 4 + 4)?.try_into().ok()?;
                Some(u32::from_le_bytes(b))
            }
            Self::List(values) => values.get(k).copied(),
        }
    }
}

fn stored_value_checksums(column: &dyn Array, width: usize) -> std::result::Result<StoredSums<'_>, String> {
    if let Some(bytes) = column.as_fixed_size_binary_opt() {
        if usize::try_from(bytes.value_length()).ok() != Some(width * 4) {
            return Err(format!(
                "column {VALUE_CHECKSUMS} holds {} bytes per row for {width} table columns",
                bytes.value_length()
            ));
        }
        let first = usize::try_from(bytes.value_offset(0)).unwrap_or(0);
        return Ok(StoredSums::Bytes(bytes.value_data().get(first..).unwrap_or_default()));
    }
    let sums = column
        .as_fixed_size_list_opt()
        .ok_or_else(|| format!("column {VALUE_CHECKSUMS} is neither fixed-size binary nor a fixed-size list"))?;
    if usize::try_from(sums.value_length()).ok() != Some(width) {
        return Err(format!(
            "column {VALUE_CHECKSUMS} holds {} checksums per row for {width} table columns",
            sums.value_length()
        ));
    }
    let values = sums
        .values()
        .as_primitive_opt::<UInt32Type>()
        .ok_or_else(|| format!("column {VALUE_CHECKSUMS} does not hold uint32"))?
        .values();
    let first = usize::try_from(sums.value_offset(0)).unwrap_or(0);
    Ok(StoredSums::List(values.get(first..).unwrap_or_default()))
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

    /// `batch` with its second `bytes` value changed from `two` to `twO`.
    fn with_changed_byte(batch: &RecordBatch, bytes: usize) -> RecordBatch {
        let mut columns = batch.columns().to_vec();
        columns[bytes] = Arc::new(BinaryArray::from(vec![&b"one"[..], &b"twO"[..]]));
        RecordBatch::try_new(batch.schema(), columns).unwrap()
    }

    fn read_check<'a>(schema: &'a Schema, describe: &'a (dyn Fn(usize) -> String + Sync)) -> ReadCheck<'a> {
        ReadCheck {
            path: "f.parquet",
            table: "media.cam",
            file_schema: schema,
            describe,
        }
    }

    #[test]
    fn files_name_their_table_columns_then_the_checksums() {
        let table = batch().schema();
        let file = with_checksums(&table);
        let names: Vec<&str> = file.fields().iter().map(|f| f.name().as_str()).collect();
        assert_eq!(
            names,
            ["episode_id", "frame_index", "bytes", VALUE_CHECKSUMS, ROW_CHECKSUM]
        );
        assert_eq!(table_columns(&file), 3);
        assert_eq!(without_checksums(&file), *table);
        assert_eq!(value_checksums_at(&file), Some(3));
        // Format 3 (the row checksum only) and format 2 (none).
        let format3 = Schema::new(
            file.fields()
                .iter()
                .filter(|f| f.name() != VALUE_CHECKSUMS)
                .cloned()
                .collect::<Vec<_>>(),
        );
        assert_eq!((table_columns(&format3), value_checksums_at(&format3)), (3, None));
        assert_eq!((table_columns(&table), value_checksums_at(&table)), (3, None));
    }

    #[test]
    fn a_checked_batch_comes_back_as_written_and_a_changed_byte_is_named() {
        let written = append("f.parquet", &batch()).unwrap();
        let schema = written.schema();
        let describe = |k: usize| format!("row {k}");
        let check = read_check(&schema, &describe);
        assert_eq!(verify_and_strip(&check, written.clone(), 0).unwrap(), batch());
        // The same values sliced differently check the same.
        assert_eq!(
            verify_and_strip(&check, written.slice(1, 1), 1).unwrap(),
            batch().slice(1, 1)
        );

        let err = verify_and_strip(&check, with_changed_byte(&written, 2), 0).unwrap_err();
        assert!(matches!(err, StoreError::RowChecksum { .. }), "{err}");
        assert_eq!(
            err.to_string(),
            "f.parquet: the row of episode a frame 1 does not match its checksum (the file changed after it was written)"
        );
    }

    #[test]
    fn the_row_checksum_is_the_rows_encoding_with_its_value_checksums() {
        let written = append("f.parquet", &batch()).unwrap();
        let last = written.num_columns() - 1;
        let schema = written.schema();
        // What `append` got by combining the values' CRCs is what hashing the row in one
        // pass (as whole-row reads and other readers do) gives.
        let in_one_pass = checksums("f.parquet", &written.columns()[..last], &schema.fields()[..last]).unwrap();
        let stored = written.column(last).as_primitive::<UInt32Type>().values().to_vec();
        assert_eq!(in_one_pass, stored);
        // Each value's checksum is the CRC-32 of that value's encoding alone.
        // Each value's checksum is the CRC-32 of that value's encoding alone, as
        // little-endian u32s, one row's after the other.
        let sums = written.column(3).as_fixed_size_binary();
        assert_eq!(sums.value_length(), 12);
        let sums: Vec<u32> = sums
            .value_data()
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(sums[0], crc32fast::hash(&[1, 0, 0, 0, b'a']));
        assert_eq!(sums[1], crc32fast::hash(&0u32.to_le_bytes()));
        assert_eq!(sums[2], crc32fast::hash(&[3, 0, 0, 0, b'o', b'n', b'e']));
        assert_eq!(sums[4], crc32fast::hash(&1u32.to_le_bytes()));
        assert_eq!(sums[5], crc32fast::hash(&[3, 0, 0, 0, b't', b'w', b'o']));
    }

    #[test]
    fn a_projection_checks_the_values_it_reads_and_names_the_one_that_changed() {
        let written = append("f.parquet", &batch()).unwrap();
        let schema = written.schema();
        let describe = |k: usize| format!("episode a frame {k}");
        let check = read_check(&schema, &describe);
        // What a read of `bytes` (or `frame_index`) gets: the column and the value checksums.
        let bytes = written.project(&[2, 3]).unwrap();
        assert_eq!(
            verify_and_strip(&check, bytes.clone(), 0).unwrap(),
            batch().project(&[2]).unwrap()
        );
        assert_eq!(
            verify_and_strip(&check, written.project(&[1, 3]).unwrap(), 0).unwrap(),
            batch().project(&[1]).unwrap()
        );

        let changed = with_changed_byte(&bytes, 0);
        let err = verify_and_strip(&check, changed.clone(), 0).unwrap_err();
        match &err {
            StoreError::ValueChecksum {
                path,
                table,
                column,
                row,
                expected,
                got,
            } => {
                assert_eq!(
                    [path.as_str(), table.as_str(), column.as_str(), row.as_str()],
                    ["f.parquet", "media.cam", "bytes", "episode a frame 1"]
                );
                assert_eq!(*expected, crc32fast::hash(&[3, 0, 0, 0, b't', b'w', b'o']));
                assert_eq!(*got, crc32fast::hash(&[3, 0, 0, 0, b't', b'w', b'O']));
            }
            other => panic!("expected a value checksum error, got {other:?}"),
        }
        let named = "f.parquet: column `bytes` of table `media.cam` at episode a frame 1 does not match its checksum";
        assert!(err.to_string().starts_with(named), "{err}");
        // A later batch of the read names its rows from its own first one on; a read of the
        // other columns of the changed row does not fail.
        let err = verify_and_strip(&check, changed.slice(1, 1), 7).unwrap_err();
        assert!(
            matches!(&err, StoreError::ValueChecksum { row, .. } if row == "episode a frame 7"),
            "{err}"
        );
        assert!(verify_and_strip(&check, written.project(&[0, 1, 3]).unwrap(), 0).is_ok());
    }

    #[test]
    fn files_without_the_columns_are_read_as_before() {
        let describe = |k: usize| format!("row {k}");
        // Format 2: no checksums at all.
        let old = batch();
        let schema = old.schema();
        assert_eq!(
            verify_and_strip(&read_check(&schema, &describe), old.clone(), 0).unwrap(),
            old
        );
        // Format 3: the row checksum only, over the table's columns; whole rows are checked,
        // projections have nothing to check.
        let format3 = append_row_checksum_only("f.parquet", &old).unwrap();
        let schema3 = format3.schema();
        let check = read_check(&schema3, &describe);
        assert_eq!(verify_and_strip(&check, format3.clone(), 0).unwrap(), old);
        assert_eq!(
            verify_and_strip(&check, format3.project(&[2]).unwrap(), 0).unwrap(),
            old.project(&[2]).unwrap()
        );
        let err = verify_and_strip(&check, with_changed_byte(&format3, 2), 0).unwrap_err();
        assert!(matches!(err, StoreError::RowChecksum { .. }), "{err}");
    }

    #[test]
    fn files_of_layouts_4_to_6_check_their_list_of_value_checksums() {
        let describe = |k: usize| format!("row {k}");
        let listed = append_list_checksums("f.parquet", &batch()).unwrap();
        let schema = listed.schema();
        assert!(matches!(schema.field(3).data_type(), DataType::FixedSizeList(_, 3)));
        let check = read_check(&schema, &describe);
        // Whole rows: the same row checksums as layout 7 writes (the same bytes hashed).
        assert_eq!(
            listed.column(4).as_ref(),
            append("f.parquet", &batch()).unwrap().column(4).as_ref()
        );
        assert_eq!(verify_and_strip(&check, listed.clone(), 0).unwrap(), batch());
        // A projection, from a later batch too, checks its values against the list.
        let bytes = listed.project(&[2, 3]).unwrap();
        assert_eq!(
            verify_and_strip(&check, bytes.slice(1, 1), 1).unwrap(),
            batch().project(&[2]).unwrap().slice(1, 1)
        );
        let err = verify_and_strip(&check, with_changed_byte(&bytes, 0), 0).unwrap_err();
        assert!(
            matches!(&err, StoreError::ValueChecksum { column, row, .. } if column == "bytes" && row == "row 1"),
            "{err}"
        );
    }

    #[test]
    fn value_checksums_of_the_wrong_width_are_a_corrupt_file_not_a_panic() {
        let written = append("f.parquet", &batch()).unwrap();
        let describe = |k: usize| format!("row {k}");
        // A file whose schema claims two table columns while its checksums hold three.
        let schema = Schema::new(vec![
            written.schema().field(1).clone(),
            written.schema().field(2).clone(),
            written.schema().field(3).clone(),
            written.schema().field(4).clone(),
        ]);
        let check = read_check(&schema, &describe);
        let err = verify_and_strip(&check, written.project(&[2, 3]).unwrap(), 0).unwrap_err();
        assert!(
            matches!(&err, StoreError::CorruptDataFile { reason, .. } if reason.contains("12 bytes per row for 2 table columns")),
            "{err}"
        );
    }
}
