//! The Arrow schemas of every table, defined once. docs/FORMAT.md documents them.

use std::sync::{Arc, LazyLock};

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sha2::{Digest, Sha256};

use crate::ids::TableName;

/// Default side of the training-resolution copy of every image (224 x 224 x 3, uint8).
pub const TRAIN_IMAGE_SIDE: u32 = 224;

/// Version of the table layout (8: episode edits, `episode_edits` in the manifest, no table
/// changed; 7: `_value_crc32` a fixed-size binary of little-endian u32s
/// instead of a list of uint32, the same values; 6: `video.<stream>` tables, the recorded video streams' samples;
/// 5: the source's recorded state and action vectors appended
/// to `frames`, their names and the robot type to `episodes`; 4: a CRC-32 per value,
/// `_value_crc32`, in every data file written; 3: joint-space metrics appended to `episodes`). Columns are only ever appended,
/// nullable: files of an earlier layout read on, their missing columns null (files without
/// value checksums: their projections unchecked); a build older than a store's layout refuses
/// it by this number. The checksum columns are outside the tables' schemas and fingerprints.
pub const FORMAT_VERSION: u32 = 8;

/// The schema of built-in columns: the fields of `columns` built from no rows (which cannot
/// fail: the tests pin every table's fingerprint, which an empty schema would change).
fn schema_of(columns: crate::error::Result<crate::records::TableColumns>) -> SchemaRef {
    columns.map_or_else(|_| Arc::new(Schema::empty()), |c| c.schema())
}

static EPISODES: LazyLock<SchemaRef> = LazyLock::new(|| schema_of(crate::records::episodes_columns(&[])));
static FRAMES: LazyLock<SchemaRef> = LazyLock::new(|| schema_of(crate::records::frames_columns(&[])));
static MEDIA: LazyLock<SchemaRef> = LazyLock::new(|| schema_of(Ok(crate::records::media_columns(&[]))));
static VIDEO: LazyLock<SchemaRef> = LazyLock::new(|| schema_of(Ok(crate::records::video_columns(&[]))));
static SCORES: LazyLock<SchemaRef> = LazyLock::new(crate::records::scores_schema);
static EMBEDDINGS: LazyLock<SchemaRef> = LazyLock::new(|| schema_of_result(crate::records::embeddings_schema()));

/// A schema built from no rows, which cannot fail (see [`schema_of`]).
fn schema_of_result(schema: crate::error::Result<SchemaRef>) -> SchemaRef {
    schema.unwrap_or_else(|_| Arc::new(Schema::empty()))
}

/// `embeddings.<stream>.<encoder>`: one row per frame of the stream, its frozen encoder's
/// pooled embedding (the width is the encoder's, named in the manifest attachment
/// `embeddings` with the encoder's weight hash).
pub fn embeddings_schema() -> SchemaRef {
    EMBEDDINGS.clone()
}

/// `scores`: one row per frame; `scores[k]` is the CPM feasibility score of the frame's
/// recorded action against the observation of frame `frame_index + observation_offsets[k]`
/// (NaN where that frame is outside the episode), by the checkpoint named.
pub fn scores_schema() -> SchemaRef {
    SCORES.clone()
}

/// `episodes`: one row per episode (columns: `records::episodes_columns`).
pub fn episodes_schema() -> SchemaRef {
    EPISODES.clone()
}

/// `frames`: one row per frame; per-arm values are lists with one entry per arm.
pub fn frames_schema() -> SchemaRef {
    FRAMES.clone()
}

/// `media.<stream>`: one row per frame of that stream.
pub fn media_schema() -> SchemaRef {
    MEDIA.clone()
}

/// `video.<stream>`: one row per compressed sample of an episode's recorded video stream.
pub fn video_schema() -> SchemaRef {
    VIDEO.clone()
}

/// The schema every file of `table` must have.
pub fn schema_for(table: &TableName) -> SchemaRef {
    match table {
        TableName::Episodes => episodes_schema(),
        TableName::Frames => frames_schema(),
        TableName::Media(_) => media_schema(),
        TableName::Video(_) => video_schema(),
        TableName::Scores => scores_schema(),
        TableName::Embeddings { .. } => embeddings_schema(),
    }
}

/// A short, stable description of a schema's fields, recorded in manifests and compared by `verify`.
pub fn schema_fingerprint(schema: &Schema) -> String {
    let mut hasher = Sha256::new();
    for field in schema.fields() {
        hasher.update(describe_field(field).as_bytes());
        hasher.update(b";");
    }
    hex::encode(hasher.finalize().get(..8).unwrap_or_default())
}

/// Field list as text, for error messages.
pub(crate) fn describe_schema(schema: &Schema) -> String {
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
/// (names, types, nullability; field metadata and list item names are ignored), or those
/// of an earlier layout: the expected fields less trailing nullable ones appended since.
pub(crate) fn schemas_agree(expected: &Schema, found: &Schema) -> bool {
    let (e, f) = (expected.fields(), found.fields());
    f.len() <= e.len()
        && e.iter().skip(f.len()).all(|field| field.is_nullable())
        && e.iter().zip(f).all(|(e, f)| describe_field(e) == describe_field(f))
}

/// `batch`, read from a file of `table` of this or an earlier layout, in this build's layout:
/// the columns appended since (nullable, by the layout rule) added as nulls. A batch that is
/// not of an earlier layout of the table is refused naming what differs.
pub(crate) fn conform(
    table: &TableName,
    batch: &arrow::array::RecordBatch,
) -> crate::error::Result<arrow::array::RecordBatch> {
    let expected = schema_for(table);
    if batch.schema().fields() == expected.fields() {
        return Ok(batch.clone());
    }
    if !schemas_agree(&expected, &batch.schema()) {
        return Err(crate::error::StoreError::SchemaMismatch {
            path: format!("(rows of table {table})"),
            table: table.to_string(),
            expected: describe_schema(&expected),
            found: describe_schema(&batch.schema()),
        });
    }
    let mut columns = batch.columns().to_vec();
    for field in expected.fields().iter().skip(columns.len()) {
        columns.push(arrow::array::new_null_array(field.data_type(), batch.num_rows()));
    }
    arrow::array::RecordBatch::try_new(Arc::clone(&expected), columns)
        .map_err(|e| crate::error::StoreError::arrow(format!("table {table}: the rows in this layout"), e))
}

/// Whether `fingerprint` is that of `schema` or of one of its earlier layouts (the schema
/// less trailing nullable fields): what `verify` accepts of a version's table.
pub(crate) fn fingerprint_is_compatible(schema: &Schema, fingerprint: &str) -> bool {
    let fields = schema.fields();
    let mut keep = fields.len();
    loop {
        let prefix = Schema::new(fields.iter().take(keep).cloned().collect::<Vec<_>>());
        if schema_fingerprint(&prefix) == fingerprint {
            return true;
        }
        match keep.checked_sub(1) {
            Some(shorter) if fields.get(shorter).is_some_and(|f| f.is_nullable()) => keep = shorter,
            _ => return false,
        }
    }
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
        // The layout of FORMAT_VERSION 5, as manifests record it: the tables are built from
        // their columns, and these must not move.
        assert_eq!(
            [episodes.as_str(), frames.as_str(), media.as_str()],
            ["ee44a74af0137e81", "9fe86c1076f5dba6", "23c936a7636b2330"]
        );
        // FORMAT_VERSION 3 and 4 (4 added only checksum columns, which schemas do not name).
        assert!(fingerprint_is_compatible(&episodes_schema(), "38a651871ff54428"));
        assert!(fingerprint_is_compatible(&frames_schema(), "ca30dcc2055d844f"));
        // Manifests of FORMAT_VERSION 2 name the episodes layout before the joint metrics.
        assert!(fingerprint_is_compatible(&episodes_schema(), "bbc9db155ead2e51"));
        assert!(!fingerprint_is_compatible(&episodes_schema(), "ca30dcc2055d844f"));
        assert!(!fingerprint_is_compatible(&frames_schema(), &episodes));
    }

    #[test]
    fn video_tables_keep_the_layout_of_format_6() {
        let fields = describe_schema(&video_schema());
        assert_eq!(
            fields,
            "episode_id: Utf8, sample_index: UInt32, frame_index: UInt32?, dts: Int64, pts: Int64, \
             duration: UInt32, keyframe: Boolean, timescale: UInt32, sample_entry: Binary, data: Binary"
        );
        assert_eq!(schema_fingerprint(&video_schema()), VIDEO_FINGERPRINT);
        assert!(!schemas_agree(&video_schema(), &media_schema()));
    }

    /// What manifests of layout 6 record for a video table.
    const VIDEO_FINGERPRINT: &str = "885cbb472f778786";

    #[test]
    fn scores_and_embeddings_keep_the_layout_their_files_were_written_with() {
        // The fields these tables had when they were written field by field: the column
        // lists must give exactly these (list items nullable, named "item").
        let list = |item: DataType| DataType::List(Arc::new(Field::new("item", item, true)));
        let scores = Schema::new(vec![
            Field::new("episode_id", DataType::Utf8, false),
            Field::new("frame_index", DataType::UInt32, false),
            Field::new("observation_offsets", list(DataType::Int32), false),
            Field::new("scores", list(DataType::Float32), false),
            Field::new("checkpoint", DataType::Utf8, false),
        ]);
        let embeddings = Schema::new(vec![
            Field::new("episode_id", DataType::Utf8, false),
            Field::new("frame_index", DataType::UInt32, false),
            Field::new("embedding", list(DataType::Float32), false),
        ]);
        assert_eq!(*scores_schema(), scores);
        assert_eq!(*embeddings_schema(), embeddings);
    }

    #[test]
    fn files_of_an_earlier_layout_agree_and_others_do_not() {
        let episodes = episodes_schema();
        let earlier = Schema::new(
            episodes
                .fields()
                .iter()
                .take(episodes.fields().len() - 4)
                .cloned()
                .collect::<Vec<_>>(),
        );
        assert!(schemas_agree(&episodes, &earlier));
        // A missing column that is not nullable, or one in the middle, is not an earlier layout.
        let gap = Schema::new(episodes.fields().iter().skip(1).cloned().collect::<Vec<_>>());
        assert!(!schemas_agree(&episodes, &gap));
        let frames = frames_schema();
        let short = Schema::new(frames.fields().iter().take(3).cloned().collect::<Vec<_>>());
        assert!(!schemas_agree(&frames, &short));
        // A file with more columns than this build knows is from a newer one.
        assert!(!schemas_agree(&earlier, &episodes));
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
        assert_eq!(crate::records::FORCE_FIELD_LEN, 2100);
    }
}
