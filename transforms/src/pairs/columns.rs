//! A batch's columns: the values assembled per sample, laid out as the Arrow arrays of the pair schema (docs/FORMAT.md, "Pair batches"), and the image resizing they need.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array, RecordBatch,
    StringArray, UInt8Array, UInt32Array, UInt64Array,
};
use arrow::buffer::{BooleanBuffer, NullBuffer};
use arrow::datatypes::{DataType, Field, Float32Type, Schema, SchemaRef, UInt32Type};
use serde::Serialize;
use touchline_store::{EpisodeId, FORCE_FIELD_LEN, FrameIndex, Snapshot, StreamName, TableName};

use crate::error::{Result, TransformError};
use crate::normalize::FittedNormalizer;

use super::spec::*;

/// Shapes every selected episode shares.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PairLayout {
    /// Arms per frame.
    pub arms: usize,
    /// Values per action step.
    pub action_dim: usize,
    /// Values per observation step's state.
    pub state_dim: usize,
    /// Force sensors in the observation (0: none).
    pub force_sensors: usize,
    /// Joint names of `observation.joints` / `action.joints` (empty: not included).
    pub joint_names: Vec<String>,
    /// Image streams in the observation.
    pub streams: Vec<StreamName>,
    /// Side of the square images (`None`: the store's 224).
    pub image_side: Option<u32>,
    /// Per stream (the order of `streams`): its embeddings where the spec serves them
    /// instead of pixels.
    pub embeddings: Vec<Option<EmbeddingShape>>,
}

pub(crate) fn image_len(side: u32) -> usize {
    side as usize * side as usize * 3
}

/// The values of every column of one batch, flat and sample-major ([`pair_columns`] gives
/// them their fields). Empty, it makes the schema.
#[derive(Debug, Default)]
pub(crate) struct BatchParts {
    pub(crate) sample_index: Vec<u64>,
    pub(crate) group_index: Vec<u32>,
    pub(crate) episode_ids: Vec<String>,
    pub(crate) frame_index: Vec<u32>,
    pub(crate) timestamps: Vec<f64>,
    pub(crate) obs_index: Vec<u32>,
    pub(crate) obs_pad: Vec<bool>,
    pub(crate) state: Vec<f32>,
    /// Per stream of the layout, in its order.
    pub(crate) images: Vec<Vec<u8>>,
    /// Per stream, where the spec serves embeddings instead of images.
    pub(crate) embeddings: Vec<Vec<f32>>,
    pub(crate) obs_joints: Vec<f32>,
    pub(crate) force_fields: Vec<f32>,
    pub(crate) action: Vec<f32>,
    pub(crate) action_pad: Vec<bool>,
    pub(crate) action_joints: Vec<f32>,
    pub(crate) noised: Vec<f32>,
    pub(crate) noise: Vec<f32>,
    pub(crate) noise_valid: Vec<bool>,
    pub(crate) noise_step: Vec<Option<i32>>,
    pub(crate) flow_t: Vec<Option<f32>>,
    pub(crate) negative_dt: Vec<i32>,
    pub(crate) negative: Vec<f32>,
    pub(crate) noised_negative: Vec<f32>,
}

pub(crate) fn wrong_type(column: &'static str) -> TransformError {
    invalid(column, "the store's column type", "another type")
}

/// The one value of `name` in a one-row batch.
pub(crate) fn cell<'a, T>(
    row: &'a RecordBatch,
    name: &'static str,
    cast: impl Fn(&'a dyn Array) -> Option<&'a T>,
) -> Result<&'a T> {
    row.column_by_name(name)
        .filter(|c| !c.is_empty())
        .and_then(|c| cast(c.as_ref()))
        .ok_or_else(|| wrong_type(name))
}

/// Pixels of the `requests` rows of one stream at `side` x `side`, request order.
pub(crate) fn images(
    stream: &StreamName,
    rows: &[Option<RecordBatch>],
    requests: &[(EpisodeId, FrameIndex)],
    side: u32,
) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(requests.len() * image_len(side));
    for (row, (episode, frame)) in rows.iter().zip(requests) {
        let row = row.as_ref().ok_or_else(|| TransformError::MissingRow {
            table: format!("media.{stream}"),
            episode: episode.to_string(),
            frame: frame.0,
        })?;
        let height = cell(row, "height", |c| c.as_primitive_opt::<UInt32Type>())?.value(0);
        let width = cell(row, "width", |c| c.as_primitive_opt::<UInt32Type>())?.value(0);
        let pixels = cell(row, "pixels", |c| c.as_binary_opt::<i32>())?.value(0);
        if height == side && width == side {
            out.extend_from_slice(pixels);
        } else {
            out.extend(resize_rgb(pixels, width, height, side).ok_or_else(|| {
                invalid(
                    "media pixels",
                    format!(
                        "{height} x {width} x 3 bytes in media.{stream} of {episode} frame {}",
                        frame.0
                    ),
                    format!("{} bytes", pixels.len()),
                )
            })?);
        }
    }
    Ok(out)
}

/// The embeddings each of `streams` is served as under `spec.embeddings`: every table named
/// must be in the snapshot with its entry in the `embeddings` attachment (`width` values per
/// token, `tokens` per image; an entry of an earlier build has no `tokens`: one).
pub(crate) fn embedding_shapes(
    snapshot: &Snapshot,
    spec: &PairSpec,
    streams: &[StreamName],
) -> Result<Vec<Option<EmbeddingShape>>> {
    let Some(choice) = &spec.embeddings else {
        return Ok(vec![None; streams.len()]);
    };
    if let EmbeddingChoice::PerStream(map) = choice
        && let Some(unknown) = map.keys().find(|s| !streams.contains(s))
    {
        return Err(invalid(
            "embeddings",
            format!(
                "streams of the observation: {}",
                streams.iter().map(StreamName::as_str).collect::<Vec<_>>().join(", ")
            ),
            unknown.as_str(),
        ));
    }
    let attachment = snapshot.manifest().attachments.get("embeddings");
    let mut shapes = Vec::with_capacity(streams.len());
    for stream in streams {
        let Some(encoder) = choice.for_stream(stream) else {
            shapes.push(None);
            continue;
        };
        let table = TableName::Embeddings {
            stream: stream.clone(),
            encoder: encoder.clone(),
        };
        let entry = attachment
            .and_then(|a| a.get(table.to_string()))
            .filter(|_| snapshot.manifest().tables.contains_key(&table));
        let Some(width) = entry.and_then(|e| e.get("width")).and_then(serde_json::Value::as_u64) else {
            return Err(invalid(
                "embeddings",
                format!(
                    "table {table} in version {} (run `touchline embed --name {encoder}`)",
                    snapshot.version()
                ),
                "no such table",
            ));
        };
        let tokens = entry
            .and_then(|e| e.get("tokens"))
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(1);
        shapes.push(Some(EmbeddingShape {
            encoder: encoder.clone(),
            width: width as usize,
            tokens: tokens.max(1) as usize,
            identity: entry.cloned(),
        }));
    }
    Ok(shapes)
}

/// Embeddings of the `requests` rows of one embeddings table, request order.
pub(crate) fn embeddings(
    table: &TableName,
    rows: &[Option<RecordBatch>],
    requests: &[(EpisodeId, FrameIndex)],
    width: usize,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(requests.len() * width);
    for (row, (episode, frame)) in rows.iter().zip(requests) {
        let row = row.as_ref().ok_or_else(|| TransformError::MissingRow {
            table: table.to_string(),
            episode: episode.to_string(),
            frame: frame.0,
        })?;
        let list = cell(row, "embedding", |c| c.as_list_opt::<i32>())?;
        let values = list.value(0);
        let values = values
            .as_primitive_opt::<Float32Type>()
            .ok_or_else(|| wrong_type("embedding"))?;
        if values.len() != width {
            return Err(invalid(
                "embedding",
                format!("{width} values in {table} for {episode} frame {}", frame.0),
                values.len().to_string(),
            ));
        }
        out.extend_from_slice(values.values());
    }
    Ok(out)
}

/// Force fields of the `requests` rows of `frames`, sensors concatenated, request order.
pub(crate) fn force_fields(
    sensors: usize,
    rows: &[Option<RecordBatch>],
    requests: &[(EpisodeId, FrameIndex)],
) -> Result<Vec<f32>> {
    let per_frame = sensors * FORCE_FIELD_LEN;
    let mut out = Vec::with_capacity(requests.len() * per_frame);
    for (row, (episode, frame)) in rows.iter().zip(requests) {
        let row = row.as_ref().ok_or_else(|| TransformError::MissingRow {
            table: "frames".into(),
            episode: episode.to_string(),
            frame: frame.0,
        })?;
        let fields = cell(row, "force_fields", |c| c.as_list_opt::<i32>())?.value(0);
        let values = fields
            .as_fixed_size_list_opt()
            .and_then(|fixed| fixed.values().as_primitive_opt::<Float32Type>())
            .ok_or_else(|| wrong_type("force_fields"))?;
        if values.len() != per_frame {
            return Err(TransformError::EpisodeMismatch {
                episode: episode.to_string(),
                field: "force_fields",
                expected: format!("{sensors} sensors at frame {}", frame.0),
                got: format!("{}", values.len() / FORCE_FIELD_LEN),
            });
        }
        out.extend_from_slice(values.values());
    }
    Ok(out)
}

/// RGB bytes of a `width` x `height` image resized to `side` x `side` by a bilinear
/// convolution whose support widens with the reduction (Pillow's `BILINEAR`, `image`'s
/// Triangle filter), as the sampler serves images; `None` where `pixels` is not
/// `width * height * 3` bytes or `side` is 0. SIMD (fast_image_resize): `image`'s scalar resize was over a
/// third of a demo training step.
pub fn resize_rgb(pixels: &[u8], width: u32, height: u32, side: u32) -> Option<Vec<u8>> {
    use fast_image_resize::images::{TypedImage, TypedImageRef};
    use fast_image_resize::pixels::U8x3;
    use fast_image_resize::{FilterType, ResizeAlg, ResizeOptions, Resizer};
    thread_local! {
        // The resizer keeps its scratch buffers between calls.
        static RESIZER: std::cell::RefCell<Resizer> = std::cell::RefCell::new(Resizer::new());
    }
    if side == 0 {
        return None;
    }
    if (width, height) == (side, side) {
        return (pixels.len() == width as usize * height as usize * 3).then(|| pixels.to_vec());
    }
    let source = TypedImageRef::<U8x3>::from_buffer(width, height, pixels).ok()?;
    let mut out = vec![0u8; side as usize * side as usize * 3];
    let mut target = TypedImage::<U8x3>::from_buffer(side, side, &mut out).ok()?;
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    RESIZER
        .with_borrow_mut(|resizer| resizer.resize_typed(&source, &mut target, &options))
        .ok()?;
    Some(out)
}

/// A batch's columns, each field beside its array so that the schema and the arrays cannot
/// disagree on order, type or shape.
#[derive(Default)]
pub(crate) struct Columns(Vec<(Field, ArrayRef)>);

impl Columns {
    fn plain(&mut self, name: &str, array: ArrayRef, nullable: bool) {
        self.0
            .push((Field::new(name, array.data_type().clone(), nullable), array));
    }

    /// A fixed-size list column of row-major `shape` per row (field metadata `shape`).
    fn fixed(&mut self, name: &str, shape: &[usize], values: ArrayRef, nulls: Option<NullBuffer>) -> Result<()> {
        let len: usize = shape.iter().product();
        let size = i32::try_from(len).map_err(|_| invalid("list size", "< 2^31", len.to_string()))?;
        let item = Arc::new(Field::new("item", values.data_type().clone(), false));
        let nullable = nulls.is_some();
        let array =
            FixedSizeListArray::try_new(Arc::clone(&item), size, values, nulls).map_err(|e| TransformError::Arrow {
                context: format!("pair column {name}"),
                source: Box::new(e),
            })?;
        let field = Field::new(name, DataType::FixedSizeList(item, size), nullable).with_metadata(HashMap::from([(
            "shape".to_string(),
            serde_json::to_string(shape).unwrap_or_default(),
        )]));
        self.0.push((field, Arc::new(array)));
        Ok(())
    }

    /// Adds `key` to the metadata of the column pushed last.
    fn annotate_last(&mut self, key: &str, value: String) {
        if let Some((field, _)) = self.0.last_mut() {
            let mut metadata = field.metadata().clone();
            metadata.insert(key.to_owned(), value);
            *field = field.clone().with_metadata(metadata);
        }
    }
}

/// Each stream's observation column: its images, or its embeddings where the spec asks.
pub(crate) fn stream_columns(
    c: &mut Columns,
    layout: &PairLayout,
    [n_obs, side]: [usize; 2],
    images: Vec<Vec<u8>>,
    embeddings: Vec<Vec<f32>>,
) -> Result<()> {
    let (mut images, mut embeddings) = (images.into_iter(), embeddings.into_iter());
    for (stream, shape) in layout.streams.iter().zip(&layout.embeddings) {
        match shape {
            // A pooled embedding is a vector per step, patch tokens a matrix per step.
            Some(shape) => {
                c.fixed(
                    &format!("observation.embeddings.{stream}"),
                    &if shape.tokens > 1 {
                        vec![n_obs, shape.tokens, shape.width]
                    } else {
                        vec![n_obs, shape.width]
                    },
                    Arc::new(Float32Array::from(embeddings.next().unwrap_or_default())),
                    None,
                )?;
                if let Some(identity) = &shape.identity {
                    c.annotate_last("encoder", identity.to_string());
                }
            }
            None => c.fixed(
                &format!("observation.images.{stream}"),
                &[n_obs, side, side, 3],
                Arc::new(UInt8Array::from(images.next().unwrap_or_default())),
                None,
            )?,
        }
    }
    Ok(())
}

/// Every column of a pair batch in wire order (docs/FORMAT.md, "Pair batches").
pub(crate) fn pair_columns(spec: &PairSpec, layout: &PairLayout, p: BatchParts) -> Result<Vec<(Field, ArrayRef)>> {
    let n_obs = spec.chunk.n_obs_steps;
    let horizon = spec.chunk.horizon;
    let chunk = [horizon, layout.action_dim];
    let side = spec.image_side.unwrap_or(touchline_store::TRAIN_IMAGE_SIDE) as usize;
    let n_joints = layout.joint_names.len();
    let mut c = Columns::default();
    c.plain("sample_index", Arc::new(UInt64Array::from(p.sample_index)), false);
    c.plain("group_index", Arc::new(UInt32Array::from(p.group_index)), false);
    c.plain("episode_id", Arc::new(StringArray::from(p.episode_ids)), false);
    c.plain("frame_index", Arc::new(UInt32Array::from(p.frame_index)), false);
    c.plain("timestamp_s", Arc::new(Float64Array::from(p.timestamps)), false);
    c.fixed(
        "observation.frame_index",
        &[n_obs],
        Arc::new(UInt32Array::from(p.obs_index)),
        None,
    )?;
    c.fixed(
        "observation.is_pad",
        &[n_obs],
        Arc::new(BooleanArray::from(p.obs_pad)),
        None,
    )?;
    c.fixed(
        "observation.state",
        &[n_obs, layout.state_dim],
        Arc::new(Float32Array::from(p.state)),
        None,
    )?;
    stream_columns(&mut c, layout, [n_obs, side], p.images, p.embeddings)?;
    if n_joints > 0 {
        c.fixed(
            "observation.joints",
            &[n_obs, n_joints],
            Arc::new(Float32Array::from(p.obs_joints)),
            None,
        )?;
    }
    if layout.force_sensors > 0 {
        let shape = [
            n_obs,
            layout.force_sensors,
            touchline_store::FORCE_FIELD_ROWS,
            touchline_store::FORCE_FIELD_COLS,
            3,
        ];
        c.fixed(
            "observation.force_fields",
            &shape,
            Arc::new(Float32Array::from(p.force_fields)),
            None,
        )?;
    }
    c.fixed("action", &chunk, Arc::new(Float32Array::from(p.action)), None)?;
    c.fixed(
        "action_is_pad",
        &[horizon],
        Arc::new(BooleanArray::from(p.action_pad)),
        None,
    )?;
    if n_joints > 0 {
        c.fixed(
            "action.joints",
            &[horizon, n_joints],
            Arc::new(Float32Array::from(p.action_joints)),
            None,
        )?;
    }
    c.fixed("noised_action", &chunk, Arc::new(Float32Array::from(p.noised)), None)?;
    let noise_nulls = NullBuffer::new(BooleanBuffer::from(p.noise_valid));
    c.fixed(
        "noise",
        &chunk,
        Arc::new(Float32Array::from(p.noise)),
        Some(noise_nulls),
    )?;
    c.plain("noise_step", Arc::new(Int32Array::from(p.noise_step)), true);
    c.plain("flow_t", Arc::new(Float32Array::from(p.flow_t)), true);
    c.plain("negative_dt", Arc::new(Int32Array::from(p.negative_dt)), false);
    c.fixed(
        "negative_action",
        &chunk,
        Arc::new(Float32Array::from(p.negative)),
        None,
    )?;
    c.fixed(
        "noised_negative_action",
        &chunk,
        Arc::new(Float32Array::from(p.noised_negative)),
        None,
    )?;
    Ok(c.0)
}

/// The schema of pair batches: the fields of an empty batch's columns. Field metadata
/// `shape` gives each fixed-size list's row-major shape; schema metadata `touchline.pairs`
/// the spec, layout, store version and the sampled episode ids as JSON, `touchline.normalizer` the fitted normaliser.
pub(crate) fn pair_schema(
    spec: &PairSpec,
    layout: &PairLayout,
    normalizer: &FittedNormalizer,
    version: u64,
    episodes: &[&str],
) -> Result<SchemaRef> {
    let fields: Vec<Field> = pair_columns(spec, layout, BatchParts::default())?
        .into_iter()
        .map(|(field, _)| field)
        .collect();
    let description = serde_json::json!({
        "spec": spec,
        "layout": layout,
        "store_version": version,
        // The spec's episode filter as resolved on that version: the ids sampled.
        "episodes": episodes,
    });
    let normalizer =
        serde_json::to_string(normalizer).map_err(|e| invalid("normalizer", "serialisable", e.to_string()))?;
    let metadata = HashMap::from([
        ("touchline.pairs".to_string(), description.to_string()),
        ("touchline.normalizer".to_string(), normalizer),
    ]);
    Ok(Arc::new(Schema::new(fields).with_metadata(metadata)))
}
