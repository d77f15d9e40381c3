//! Reading columns of other tools' Parquet files whatever nesting and string width they chose.

use std::path::Path;

use touchline_store::arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use touchline_store::arrow::compute::cast;
use touchline_store::arrow::datatypes::{DataType, Float64Type, Int64Type};

use crate::error::{IngestError, Result};

/// Reads a whole Parquet file (small metadata tables) into batches.
pub(crate) fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = crate::sink::open_regular(path)?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.with_batch_size(4096).build())
        .map_err(|e| IngestError::codec(path, "parquet", e))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| IngestError::codec(path, "parquet", e))
}

pub(crate) fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    batch.column_by_name(name).ok_or_else(|| IngestError::Missing {
        path: path.to_owned(),
        what: "column",
        expected: name.to_owned(),
        available: column_names(batch),
    })
}

/// The batch's column names, for errors that say what is there.
pub(crate) fn column_names(batch: &RecordBatch) -> String {
    batch
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Any integer column as i64.
pub(crate) fn i64_values(path: &Path, name: &str, array: &ArrayRef) -> Result<Vec<i64>> {
    let cast = cast(array, &DataType::Int64)
        .map_err(|e| IngestError::field(path, name, "an integer column", e.to_string()))?;
    let values = cast.as_primitive::<Int64Type>();
    (0..values.len())
        .map(|i| {
            if values.is_valid(i) {
                Ok(values.value(i))
            } else {
                Err(IngestError::field(path, name, "no nulls", format!("null at row {i}")))
            }
        })
        .collect()
}

/// Any float column as f64.
pub(crate) fn f64_values(path: &Path, name: &str, array: &ArrayRef) -> Result<Vec<f64>> {
    let cast = cast(array, &DataType::Float64)
        .map_err(|e| IngestError::field(path, name, "a numeric column", e.to_string()))?;
    let values = cast.as_primitive::<Float64Type>();
    Ok((0..values.len())
        .map(|i| if values.is_valid(i) { values.value(i) } else { f64::NAN })
        .collect())
}

/// Any string column (utf8, large utf8, dictionary) as owned strings.
pub(crate) fn string_values(path: &Path, name: &str, array: &ArrayRef) -> Result<Vec<String>> {
    let cast =
        cast(array, &DataType::Utf8).map_err(|e| IngestError::field(path, name, "a string column", e.to_string()))?;
    let strings = cast
        .as_string_opt::<i32>()
        .ok_or_else(|| IngestError::field(path, name, "a string column", "other"))?;
    Ok(strings.iter().map(|s| s.unwrap_or_default().to_owned()).collect())
}

/// A list-of-strings column (LeRobot's `tasks`), one list per row.
pub(crate) fn string_lists(path: &Path, name: &str, array: &ArrayRef) -> Result<Vec<Vec<String>>> {
    match array.data_type() {
        DataType::List(_) => {
            let list = array.as_list::<i32>();
            (0..list.len())
                .map(|i| string_values(path, name, &list.value(i)))
                .collect()
        }
        DataType::LargeList(_) => {
            let list = array.as_list::<i64>();
            (0..list.len())
                .map(|i| string_values(path, name, &list.value(i)))
                .collect()
        }
        _ => string_values(path, name, array).map(|v| v.into_iter().map(|s| vec![s]).collect()),
    }
}

/// All numbers of row `row` of a (possibly nested) list column, flattened in row-major order.
pub(crate) fn flat_row(path: &Path, name: &str, array: &ArrayRef, row: usize) -> Result<Vec<f64>> {
    let bad = |got: String| IngestError::field(path, name, "a (nested) list of numbers", got);
    if row >= array.len() {
        return Err(bad(format!("{} rows, no row {row}", array.len())));
    }
    let child: ArrayRef = match array.data_type() {
        DataType::List(_) => array.as_list::<i32>().value(row),
        DataType::LargeList(_) => array.as_list::<i64>().value(row),
        DataType::FixedSizeList(_, _) => array.as_fixed_size_list().value(row),
        dt if dt.is_numeric() => return f64_values(path, name, &array.slice(row, 1)),
        other => return Err(bad(other.to_string())),
    };
    let mut out = Vec::new();
    flatten_all(path, name, &child, &mut out)?;
    Ok(out)
}

fn flatten_all(path: &Path, name: &str, array: &ArrayRef, out: &mut Vec<f64>) -> Result<()> {
    match array.data_type() {
        DataType::List(_) | DataType::LargeList(_) | DataType::FixedSizeList(_, _) => {
            for row in 0..array.len() {
                out.extend(flat_row(path, name, array, row)?);
            }
            Ok(())
        }
        dt if dt.is_numeric() => {
            out.extend(f64_values(path, name, array)?);
            Ok(())
        }
        other => Err(IngestError::field(path, name, "numbers", other.to_string())),
    }
}

/// The encoded bytes of row `row` of a LeRobot `image` column (`struct<bytes, path>`).
pub(crate) fn image_bytes(path: &Path, name: &str, array: &ArrayRef, row: usize) -> Result<Vec<u8>> {
    let bad = |got: &str| IngestError::field(path, name, "struct<bytes: binary, path: string> with bytes set", got);
    let fields = array.as_struct_opt().ok_or_else(|| bad("not a struct"))?;
    let bytes = fields.column_by_name("bytes").ok_or_else(|| bad("no `bytes` field"))?;
    let bytes = cast(bytes, &DataType::Binary).map_err(|e| bad(&e.to_string()))?;
    let binary = bytes.as_binary_opt::<i32>().ok_or_else(|| bad("bytes is not binary"))?;
    if row >= binary.len() {
        return Err(bad(&format!("{} rows, no row {row}", binary.len())));
    }
    if binary.is_null(row) {
        return Err(bad(&format!("null bytes at row {row}")));
    }
    Ok(binary.value(row).to_vec())
}
