//! Pair batches (docs/FORMAT.md, "Pair batches") to the tensors the CPM reads.

use arrow::array::{Array, AsArray, FixedSizeListArray, RecordBatch};
use arrow::datatypes::{ArrowPrimitiveType, Float32Type, UInt8Type, UInt32Type};
use burn::prelude::*;

use crate::cpm::{CpmConfig, FORCE_FIELD_VALUES, Observation, StreamData, StreamInput};
use crate::error::{Result, TrainError};
use crate::nn::images_to_tensor;

/// Which action column the positive pair takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionColumn {
    /// `noised_action`: training (the paper's noise pretraining).
    Noised,
    /// `action`: clean chunks (validation retrieval).
    Clean,
}

/// One batch as tensors.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// The observations.
    pub observation: Observation,
    /// Action chunks `[batch, horizon, action_dim]`, in the batch's normalised space.
    pub actions: Tensor<3>,
    /// `(i, j)` true where `i != j` come from one episode nearer than `min_dt` frames.
    pub mask: Tensor<2, Bool>,
    /// Samples.
    pub len: usize,
}

fn batch_error(column: &str, expected: impl Into<String>, got: impl Into<String>) -> TrainError {
    TrainError::Batch {
        column: column.to_string(),
        expected: expected.into(),
        got: got.into(),
    }
}

fn list<'a>(batch: &'a RecordBatch, name: &str) -> Result<&'a FixedSizeListArray> {
    batch
        .column_by_name(name)
        .ok_or_else(|| batch_error(name, "a column of the pair batch", "no such column"))?
        .as_fixed_size_list_opt()
        .ok_or_else(|| batch_error(name, "a fixed-size list", "another type"))
}

/// The values of a fixed-size list column of `T`, sample-major, checked to be `per_row` per row.
fn list_values<T: ArrowPrimitiveType>(batch: &RecordBatch, name: &str, per_row: usize) -> Result<Vec<T::Native>> {
    let column = list(batch, name)?;
    if column.value_length() as usize != per_row {
        return Err(batch_error(
            name,
            format!("{per_row} values per row"),
            column.value_length().to_string(),
        ));
    }
    let values = column.values().slice(column.offset() * per_row, column.len() * per_row);
    let values = values
        .as_primitive_opt::<T>()
        .ok_or_else(|| batch_error(name, format!("{} values", T::DATA_TYPE), values.data_type().to_string()))?;
    Ok(values.values().to_vec())
}

/// The image stream columns of a pair batch schema, in order.
pub fn image_columns(batch: &RecordBatch) -> Vec<String> {
    columns_with(batch, "observation.images.")
}

/// The embedding stream columns of a pair batch schema (a spec with `embeddings`), in order.
pub fn embedding_columns(batch: &RecordBatch) -> Vec<String> {
    columns_with(batch, "observation.embeddings.")
}

fn columns_with(batch: &RecordBatch, prefix: &str) -> Vec<String> {
    batch
        .schema()
        .fields()
        .iter()
        .filter(|f| f.name().starts_with(prefix))
        .map(|f| f.name().clone())
        .collect()
}

/// Sample-major, then column, then `per_row` values: the token order of the model.
fn interleave<T: Copy>(columns: &[Vec<T>], rows: usize, per_row: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(rows * columns.len() * per_row);
    for row in 0..rows {
        for column in columns {
            out.extend_from_slice(column.get(row * per_row..(row + 1) * per_row).unwrap_or_default());
        }
    }
    out
}

impl TrainBatch {
    /// Reads the columns `config` needs from `batch`; `min_dt` (frames) makes the mask.
    pub fn from_record_batch(
        batch: &RecordBatch,
        config: &CpmConfig,
        action: ActionColumn,
        min_dt: usize,
        device: &Device,
    ) -> Result<Self> {
        let b = batch.num_rows();
        let side = config.image_side;
        let per_stream = if config.streams.is_empty() {
            Vec::new()
        } else {
            stream_data(batch, config, device)?
        };
        let (prefix, streams) = if !config.streams.is_empty() {
            ("", Vec::new())
        } else if config.embedding_width > 0 {
            ("observation.embeddings.*", embedding_columns(batch))
        } else {
            ("observation.images.*", image_columns(batch))
        };
        if config.streams.is_empty() && streams.len() != config.image_streams {
            return Err(batch_error(
                prefix,
                format!("{} image streams (the model's)", config.image_streams),
                format!("{}: {}", streams.len(), streams.join(", ")),
            ));
        }
        let (mut images, mut embeddings) = (None, None);
        if !streams.is_empty() && config.embedding_width > 0 {
            let per_stream = config.n_obs * config.embedding_width;
            let columns: Vec<Vec<f32>> = streams
                .iter()
                .map(|name| list_values::<Float32Type>(batch, name, per_stream))
                .collect::<Result<_>>()?;
            embeddings = Some(Tensor::from_data(
                TensorData::new(
                    interleave(&columns, b, per_stream),
                    [b, streams.len() * config.n_obs, config.embedding_width],
                ),
                device,
            ));
        } else if !streams.is_empty() {
            let per_stream = config.n_obs * side * side * 3;
            let columns: Vec<Vec<u8>> = streams
                .iter()
                .map(|name| list_values::<UInt8Type>(batch, name, per_stream))
                .collect::<Result<_>>()?;
            images = Some(images_to_tensor(
                &interleave(&columns, b, per_stream),
                b * streams.len() * config.n_obs,
                side,
                side,
                device,
            ));
        }
        let force = if config.use_force && config.force_sensors > 0 {
            let per = config.n_obs * config.force_sensors * FORCE_FIELD_VALUES;
            let values = list_values::<Float32Type>(batch, "observation.force_fields", per)?;
            Some(Tensor::from_data(
                TensorData::new(values, [b, config.n_obs * config.force_sensors, FORCE_FIELD_VALUES]),
                device,
            ))
        } else {
            None
        };
        let name = match action {
            ActionColumn::Noised => "noised_action",
            ActionColumn::Clean => "action",
        };
        let values = list_values::<Float32Type>(batch, name, config.horizon * config.action_dim)?;
        let actions = Tensor::from_data(TensorData::new(values, [b, config.horizon, config.action_dim]), device);
        let mask = near_frame_mask(batch, min_dt)?;
        Ok(TrainBatch {
            observation: Observation {
                images,
                embeddings,
                streams: per_stream,
                force,
                batch: b,
            },
            actions,
            mask: Tensor::<2, Bool>::from_data(TensorData::new(mask, [b, b]), device),
            len: b,
        })
    }
}

/// Each of `config.streams` from its column: pixels (`observation.images.<name>`) or embedding
/// tokens (`observation.embeddings.<name>`); the batch must hold exactly those streams.
fn stream_data(batch: &RecordBatch, config: &CpmConfig, device: &Device) -> Result<Vec<StreamData>> {
    let b = batch.num_rows();
    let given: Vec<String> = image_columns(batch)
        .into_iter()
        .chain(embedding_columns(batch))
        .collect();
    let wanted: Vec<String> = config
        .streams
        .iter()
        .map(|s| match s.input {
            StreamInput::Pixels { .. } => format!("observation.images.{}", s.name),
            StreamInput::Embeddings { .. } => format!("observation.embeddings.{}", s.name),
        })
        .collect();
    let mut sorted = (given.clone(), wanted.clone());
    sorted.0.sort();
    sorted.1.sort();
    if sorted.0 != sorted.1 {
        return Err(batch_error(
            "observation.images.* / observation.embeddings.*",
            format!("the model's streams: {}", wanted.join(", ")),
            given.join(", "),
        ));
    }
    config
        .streams
        .iter()
        .zip(&wanted)
        .map(|(stream, column)| match stream.input {
            StreamInput::Pixels { .. } => {
                let side = config.image_side;
                let pixels = list_values::<UInt8Type>(batch, column, config.n_obs * side * side * 3)?;
                Ok(StreamData::Pixels(images_to_tensor(
                    &pixels,
                    b * config.n_obs,
                    side,
                    side,
                    device,
                )))
            }
            StreamInput::Embeddings { width, tokens } => {
                let values = list_values::<Float32Type>(batch, column, config.n_obs * tokens * width)?;
                Ok(StreamData::Embeddings(Tensor::from_data(
                    TensorData::new(values, [b, config.n_obs * tokens, width]),
                    device,
                )))
            }
        })
        .collect()
}

/// docs/FORMAT.md's false-negative mask: same episode, `|frame_i - frame_j| < min_dt`, `i != j`.
pub fn near_frame_mask(batch: &RecordBatch, min_dt: usize) -> Result<Vec<bool>> {
    let episodes = batch
        .column_by_name("episode_id")
        .and_then(|c| c.as_string_opt::<i32>())
        .ok_or_else(|| batch_error("episode_id", "a utf8 column", "missing or another type"))?;
    let frames = batch
        .column_by_name("frame_index")
        .and_then(|c| c.as_primitive_opt::<UInt32Type>())
        .ok_or_else(|| batch_error("frame_index", "a uint32 column", "missing or another type"))?;
    let b = batch.num_rows();
    let mut mask = vec![false; b * b];
    for i in 0..b {
        for j in 0..b {
            if i != j
                && episodes.value(i) == episodes.value(j)
                && (i64::from(frames.value(i)) - i64::from(frames.value(j))).unsigned_abs() < min_dt as u64
                && let Some(slot) = mask.get_mut(i * b + j)
            {
                *slot = true;
            }
        }
    }
    Ok(mask)
}
