//! The Arrow schemas of every table, defined once. docs/FORMAT.md documents them.

use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sha2::{Digest, Sha256};

use crate::ids::TableName;

/// Values per Xense force field: a 3-D force vector on a 35 x 20 grid.
pub const FORCE_FIELD_ROWS: usize = 35;
pub const FORCE_FIELD_COLS: usize = 20;
pub const FORCE_FIELD_LEN: usize = FORCE_FIELD_ROWS * FORCE_FIELD_COLS * 3;

/// Default side of the training-resolution copy of every image (224 x 224 x 3, uint8).
pub const TRAIN_IMAGE_SIDE: u32 = 224;

/// Version of the table layout; bumped when a schema changes incompatibly.
pub const FORMAT_VERSION: u32 = 2;

fn fixed_f64(len: i32) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float64, false)), len)
}

fn list_of(item: DataType) -> DataType {
    DataType::List(Arc::new(Field::new("item", item, false)))
}

fn utf8_list() -> DataType {
    list_of(DataType::Utf8)
}

/// `episodes`: one row per episode.
pub fn episodes_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("system", DataType::Utf8, false),
        Field::new("task", DataType::Utf8, false),
        Field::new("operator", DataType::Utf8, true),
        Field::new("source_sha256", DataType::Utf8, false),
        Field::new("source_name", DataType::Utf8, false),
        Field::new("fps", DataType::Float64, false),
        Field::new("frame_count", DataType::UInt32, false),
        Field::new("duration_s", DataType::Float64, false),
        Field::new("arms", DataType::UInt8, false),
        Field::new("valid", DataType::Boolean, false),
        Field::new("invalid_reason", DataType::Utf8, true),
        Field::new("success", DataType::Boolean, true),
        Field::new("joint_names", utf8_list(), false),
        Field::new("force_sensors", utf8_list(), false),
        Field::new("media_streams", utf8_list(), false),
        // Trajectory-quality metrics (docs/METRICS.md); null until `touchline quality` ran.
        Field::new("lost_fraction", DataType::Float64, true),
        Field::new("interpolated_fraction", DataType::Float64, true),
        Field::new("longest_gap_s", DataType::Float64, true),
        Field::new("speed_outliers", DataType::UInt32, true),
        Field::new("hampel_outliers", DataType::UInt32, true),
        Field::new("jerk_rms", DataType::Float64, true),
        Field::new("sparc", DataType::Float64, true),
        Field::new("idle_fraction", DataType::Float64, true),
        Field::new("gripper_noise_mm", DataType::Float64, true),
        Field::new("path_length_m", DataType::Float64, true),
    ]))
}

/// `frames`: one row per frame; per-arm values are lists with one entry per arm.
pub fn frames_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("frame_index", DataType::UInt32, false),
        Field::new("timestamp_s", DataType::Float64, false),
        Field::new("position", list_of(fixed_f64(3)), false),
        Field::new("orientation_xyzw", list_of(fixed_f64(4)), false),
        Field::new("gripper_width", list_of(DataType::Float32), false),
        Field::new("tracking", list_of(DataType::UInt8), false),
        Field::new("joint_positions", list_of(DataType::Float32), true),
        Field::new(
            "force_fields",
            list_of(DataType::FixedSizeList(
                Arc::new(Field::new("item", DataType::Float32, false)),
                FORCE_FIELD_LEN as i32,
            )),
            false,
        ),
        // Per arm where recorded (F/T sensor or robot estimate): fx, fy, fz (N), tx, ty, tz (N m).
        Field::new(
            "wrench",
            list_of(DataType::FixedSizeList(
                Arc::new(Field::new("item", DataType::Float32, false)),
                6,
            )),
            false,
        ),
    ]))
}

/// `media.<stream>`: one row per frame of that stream.
pub fn media_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("frame_index", DataType::UInt32, false),
        Field::new("timestamp_s", DataType::Float64, false),
        Field::new("encoding", DataType::Utf8, true),
        Field::new("original", DataType::Binary, true),
        Field::new("source_height", DataType::UInt32, false),
        Field::new("source_width", DataType::UInt32, false),
        Field::new("height", DataType::UInt32, false),
        Field::new("width", DataType::UInt32, false),
        Field::new("pixels", DataType::Binary, false),
    ]))
}

/// The schema every file of `table` must have.
pub fn schema_for(table: &TableName) -> SchemaRef {
    match table {
        TableName::Episodes => episodes_schema(),
        TableName::Frames => frames_schema(),
        TableName::Media(_) => media_schema(),
    }
}

/// A short, stable description of a schema's fields, recorded in manifests and compared by `verify`.
pub fn schema_fingerprint(schema: &Schema) -> String {
    let mut hasher = Sha256::new();
    for field in schema.fields() {
        hasher.update(describe_field(field).as_bytes());
        hasher.update(b";");
    }
    hex::encode(&hasher.finalize()[..8])
}

/// Field list as text, for error messages.
pub fn describe_schema(schema: &Schema) -> String {
    schema
        .fields()
        .iter()
        .map(|f| describe_field(f))
        .collect::<Vec<_>>()
        .join(", ")
}

fn describe_field(field: &Field) -> String {
    let null = if field.is_nullable() { "?" } else { "" };
    format!("{}: {}{null}", field.name(), describe_type(field.data_type()))
}

fn describe_type(data_type: &DataType) -> String {
    match data_type {
        DataType::List(item) => format!("list<{}>", describe_type(item.data_type())),
        DataType::FixedSizeList(item, len) => format!("{}[{len}]", describe_type(item.data_type())),
        other => other.to_string(),
    }
}

/// Whether a schema read back from a file carries the same fields as the expected one
/// (names, types, nullability; field metadata and list item names are ignored).
pub fn schemas_agree(expected: &Schema, found: &Schema) -> bool {
    expected.fields().len() == found.fields().len()
        && expected
            .fields()
            .iter()
            .zip(found.fields())
            .all(|(e, f)| describe_field(e) == describe_field(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprints_differ_between_tables_and_are_stable() {
        let episodes = schema_fingerprint(&episodes_schema());
        let frames = schema_fingerprint(&frames_schema());
        let media = schema_fingerprint(&media_schema());
        assert_ne!(episodes, frames);
        assert_ne!(frames, media);
        assert_eq!(episodes, schema_fingerprint(&episodes_schema()));
        assert_eq!(episodes.len(), 16);
    }

    #[test]
    fn schema_agreement_notices_type_changes() {
        let frames = frames_schema();
        assert!(schemas_agree(&frames, &frames_schema()));
        assert!(!schemas_agree(&frames, &media_schema()));
        let renamed = Schema::new(
            frames
                .fields()
                .iter()
                .map(|f| {
                    if f.name() == "timestamp_s" {
                        Arc::new(Field::new("timestamp_s", DataType::Float32, false))
                    } else {
                        f.clone()
                    }
                })
                .collect::<Vec<_>>(),
        );
        assert!(!schemas_agree(&frames, &renamed));
        assert!(describe_schema(&renamed).contains("timestamp_s: Float32"));
    }

    #[test]
    fn force_field_is_xense_shape() {
        assert_eq!(FORCE_FIELD_LEN, 2100);
    }
}
