//! What a LeRobot dataset of the selection holds: its features (in the recorder's names where
//! the store kept the recorded vectors), checked to be the same for every selected episode,
//! and one episode's frames as a record batch of those features.

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray, RecordBatch,
    StringArray, StructArray,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Fields, Schema, SchemaRef};
use serde_json::{Value as Json, json};
use touchline_store::nalgebra::Rotation3;
use touchline_store::{EpisodeRecord, FORCE_FIELD_LEN, FrameRecord, MediaRecord, StreamName};

use crate::error::{ExportError, Result};
use crate::stats::{FeatureStats, StatsShape, count_pixels, sample_indices};

/// lerobot's `DEFAULT_CHUNK_SIZE`: files per chunk directory.
pub(crate) const CHUNKS_SIZE: u64 = 1000;

/// LeRobot's key of the state vector.
pub(crate) const STATE: &str = "observation.state";
/// LeRobot's key of the action vector.
pub(crate) const ACTION: &str = "action";

/// Which resolution image features are written at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageSize {
    /// The recorded bytes where the store kept them (PNG, JPEG as recorded), else the training copy.
    #[default]
    Original,
    /// The store's training copies (224 x 224 by default), PNG-encoded, for every stream.
    Training,
}

/// How a stream without a recorded video (raw ROS images, JPEG or JPEG XL frames, a store of
/// an earlier layout, `--image-size training`) is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Encode {
    /// An `image` feature: each frame a PNG (or its recorded PNG/JPEG bytes), lossless.
    #[default]
    Png,
    /// A `video` feature encoded in process (AV1 by rav1e, yuv444p, a keyframe every 2
    /// frames as lerobot's encoder writes them) at [`AV1_QUANTIZER`], every frame at least
    /// [`AV1_MIN_PSNR_DB`] against the frame the PNG export writes: each frame's
    /// reconstruction is checked, and a pair of frames short of it encoded again at a lower
    /// quantizer (docs/EXPORT.md).
    Av1,
}

/// rav1e's base quantizer of `Encode::Av1` (0 ..= 255, lower is better): what most frames
/// are written at; small or busy ones need a lower one, which the PSNR floor gives them.
pub const AV1_QUANTIZER: usize = 60;

/// The PSNR (dB, 8-bit peak, over RGB) that every frame of an `Encode::Av1` export reaches
/// against the frame a PNG export writes (the stated quality).
pub const AV1_MIN_PSNR_DB: f64 = 40.0;

/// Where an episode's state and action vectors come from.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Vectors {
    /// The source's vectors as recorded, with their names (empty: the source named none).
    Recorded {
        state: Vec<String>,
        action: Option<Vec<String>>,
    },
    /// Built from the stored poses (docs/EXPORT.md): per arm x, y, z, the first two columns of
    /// R, the gripper width in metres; the action is the same vector (UMI's convention: the
    /// action of a frame is the pose it reached).
    FromPoses { arms: usize },
    /// Built from the stored joints: every joint, then every arm's gripper width.
    FromJoints { joints: Vec<String>, arms: usize },
}

impl Vectors {
    /// `posed`: whether the episodes' frames hold end-effector poses (joints are the state
    /// only where they do not: arms recorded in joint space, stored by an earlier build).
    fn of(e: &EpisodeRecord, posed: bool) -> Self {
        match &e.recorded_state_names {
            Some(state) => Vectors::Recorded {
                state: state.clone(),
                action: e.recorded_action_names.clone(),
            },
            None if !posed && !e.joint_names.is_empty() => Vectors::FromJoints {
                joints: e.joint_names.clone(),
                arms: usize::from(e.arms),
            },
            None => Vectors::FromPoses {
                arms: usize::from(e.arms),
            },
        }
    }

    fn state_names(&self) -> Vec<String> {
        match self {
            Vectors::Recorded { state, .. } => state.clone(),
            // The fork's names (tcp = the end effector in the robot base, r1..r6 the first two
            // columns of R), with the gripper in metres: what touchline's ingest reads back.
            Vectors::FromPoses { arms } => (0..*arms)
                .flat_map(|a| {
                    let prefix = if *arms == 1 {
                        String::new()
                    } else {
                        format!("robot{a}_")
                    };
                    [
                        "tcp.x",
                        "tcp.y",
                        "tcp.z",
                        "tcp.r1",
                        "tcp.r2",
                        "tcp.r3",
                        "tcp.r4",
                        "tcp.r5",
                        "tcp.r6",
                        "gripper.width_m",
                    ]
                    .map(|n| format!("{prefix}{n}"))
                })
                .collect(),
            Vectors::FromJoints { joints, arms } => joints
                .iter()
                .cloned()
                .chain((0..*arms).map(|a| format!("gripper{a}.width_m")))
                .collect(),
        }
    }

    fn describe(&self) -> String {
        match self {
            Vectors::Recorded { state, .. } => format!("recorded state [{}]", state.join(", ")),
            Vectors::FromPoses { arms } => format!("poses of {arms} arm(s)"),
            Vectors::FromJoints { joints, .. } => format!("joints [{}]", joints.join(", ")),
        }
    }
}

/// A stream written as a LeRobot video feature (its recording re-muxed).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct VideoFeature {
    /// FFmpeg's codec name (`av1`, `h264`, ...).
    pub(crate) codec: &'static str,
    /// FFmpeg's pixel format name.
    pub(crate) pix_fmt: String,
    pub(crate) height: u32,
    pub(crate) width: u32,
    /// Encoded by the export (`Encode::Av1`), not re-muxed from a recording.
    pub(crate) encoded: bool,
}

impl VideoFeature {
    /// The feature of a stream whose first kept sample carries `sample_entry`.
    pub(crate) fn of(sample_entry: &[u8]) -> Option<Self> {
        let info = touchline_video::TrackFormat::describe(sample_entry)?;
        Some(VideoFeature {
            codec: info.codec,
            pix_fmt: info.pix_fmt,
            height: info.height,
            width: info.width,
            encoded: false,
        })
    }

    /// The feature of a stream the export encodes (AV1, yuv444p) at `height` x `width`.
    pub(crate) fn encoded(height: u32, width: u32) -> Self {
        VideoFeature {
            codec: "av1",
            pix_fmt: "yuv444p".into(),
            height,
            width,
            encoded: true,
        }
    }
}

/// The features every selected episode shares.
#[derive(Debug, Clone)]
pub(crate) struct Layout {
    pub(crate) fps: u32,
    pub(crate) vectors: Vectors,
    pub(crate) force_sensors: Vec<String>,
    pub(crate) streams: Vec<StreamName>,
    /// float64 where a recorded value is not exactly a float32 (nothing is rounded).
    pub(crate) wide: bool,
    pub(crate) state_len: usize,
    pub(crate) action_len: usize,
    /// Each stream's image (height, width), set from the first episode written.
    pub(crate) image_sizes: Vec<Option<(u32, u32)>>,
    /// The streams written as video features (their recordings re-muxed), by position in
    /// `streams`; `None`: an image feature.
    pub(crate) videos: Vec<Option<VideoFeature>>,
}

/// The value a layout field compares by, and its description for an error.
fn differ(first: &EpisodeRecord, other: &EpisodeRecord, what: &'static str, a: String, b: String) -> ExportError {
    ExportError::MixedLayouts {
        first: first.id.to_string(),
        second: other.id.to_string(),
        what,
        first_has: a,
        second_has: b,
    }
}

impl Layout {
    /// The layout of `episodes` (`posed`: whether their frames hold poses), or the first pair
    /// of episodes whose layouts differ.
    pub(crate) fn of(episodes: &[&EpisodeRecord], posed: bool) -> Result<Self> {
        let Some(first) = episodes.first() else {
            return Err(ExportError::Inconsistent {
                episode: "(none)".into(),
                field: "selection".into(),
                expected: "at least one episode".into(),
                got: "none".into(),
            });
        };
        let fps = whole_fps(first)?;
        let vectors = Vectors::of(first, posed);
        for e in episodes {
            if whole_fps(e)? != fps {
                return Err(differ(
                    first,
                    e,
                    "frame rates",
                    first.fps.to_string(),
                    e.fps.to_string(),
                ));
            }
            let other = Vectors::of(e, posed);
            if other != vectors {
                return Err(differ(first, e, "state vectors", vectors.describe(), other.describe()));
            }
            if e.force_sensors != first.force_sensors {
                return Err(differ(
                    first,
                    e,
                    "force sensors",
                    first.force_sensors.join(", "),
                    e.force_sensors.join(", "),
                ));
            }
            if e.media_streams != first.media_streams {
                return Err(differ(first, e, "image streams", stream_list(first), stream_list(e)));
            }
        }
        let state_len = vectors.state_names().len();
        let action_len = match &vectors {
            Vectors::Recorded {
                action: Some(names), ..
            } => names.len(),
            _ => state_len,
        };
        Ok(Layout {
            fps,
            force_sensors: first.force_sensors.clone(),
            streams: first.media_streams.clone(),
            image_sizes: vec![None; first.media_streams.len()],
            videos: vec![None; first.media_streams.len()],
            vectors,
            wide: false,
            state_len,
            action_len,
        })
    }

    /// Whether an episode recorded an action vector of its own.
    pub(crate) fn recorded_action(&self) -> bool {
        matches!(self.vectors, Vectors::Recorded { action: Some(_), .. })
    }

    /// The feature key of a media stream.
    pub(crate) fn image_key(stream: &StreamName) -> String {
        format!("observation.images.{}", stream.as_str())
    }

    /// The feature key of a force sensor.
    pub(crate) fn force_key(sensor: &str) -> String {
        format!("observation.force.{sensor}")
    }

    fn float(&self) -> &'static str {
        if self.wide { "float64" } else { "float32" }
    }

    /// `features` of info.json, in the column order of the data files.
    pub(crate) fn features(&self) -> Json {
        let mut out = serde_json::Map::new();
        let names = |n: Vec<String>| if n.is_empty() { Json::Null } else { json!(n) };
        let state_names = self.vectors.state_names();
        out.insert(
            STATE.into(),
            json!({"dtype": self.float(), "shape": [self.state_len], "names": names(state_names.clone())}),
        );
        let action_names = match &self.vectors {
            Vectors::Recorded { action: Some(a), .. } => a.clone(),
            _ => state_names,
        };
        out.insert(
            ACTION.into(),
            json!({"dtype": self.float(), "shape": [self.action_len], "names": names(action_names)}),
        );
        for sensor in &self.force_sensors {
            out.insert(
                Self::force_key(sensor),
                json!({"dtype": "float32", "shape": [35, 20, 3], "names": null}),
            );
        }
        for ((stream, size), video) in self.streams.iter().zip(&self.image_sizes).zip(&self.videos) {
            let names = json!(["height", "width", "channels"]);
            let feature = match video {
                // lerobot's `get_video_info` keys, as it writes them.
                Some(v) => json!({"dtype": "video", "shape": [v.height, v.width, 3], "names": names, "info": {
                    "video.height": v.height,
                    "video.width": v.width,
                    "video.codec": v.codec,
                    "video.pix_fmt": v.pix_fmt,
                    "video.is_depth_map": false,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": false,
                }}),
                None => {
                    let (h, w) = size.unwrap_or((0, 0));
                    json!({"dtype": "image", "shape": [h, w, 3], "names": names})
                }
            };
            out.insert(Self::image_key(stream), feature);
        }
        for (key, dtype) in INDEX_COLUMNS {
            out.insert(key.into(), json!({"dtype": dtype, "shape": [1], "names": null}));
        }
        Json::Object(out)
    }

    /// The Arrow schema of the data files (what `datasets` casts these features to).
    pub(crate) fn schema(&self) -> SchemaRef {
        let float = if self.wide {
            DataType::Float64
        } else {
            DataType::Float32
        };
        let vector =
            |len: usize| DataType::FixedSizeList(Arc::new(Field::new("item", float.clone(), true)), len as i32);
        let mut fields = vec![
            Field::new(STATE, vector(self.state_len), true),
            Field::new(ACTION, vector(self.action_len), true),
        ];
        for sensor in &self.force_sensors {
            fields.push(Field::new(Self::force_key(sensor), force_type(), true));
        }
        // Video features live in videos/, not in the data files.
        for (stream, video) in self.streams.iter().zip(&self.videos) {
            if video.is_none() {
                fields.push(Field::new(
                    Self::image_key(stream),
                    DataType::Struct(image_fields()),
                    true,
                ));
            }
        }
        fields.push(Field::new("timestamp", DataType::Float32, true));
        for (key, _) in INDEX_COLUMNS.iter().skip(1) {
            fields.push(Field::new(*key, DataType::Int64, true));
        }
        Arc::new(Schema::new(fields))
    }

    /// Widens the vectors to float64 if a recorded value of `frames` is not a float32.
    /// Also sets the vectors' lengths where the source named none of their values (the
    /// names are then empty): the first frame's recorded lengths, which every other frame
    /// must match (checked as the batches are built).
    pub(crate) fn widen_for(&mut self, frames: &[FrameRecord]) {
        if let (Vectors::Recorded { state, action }, Some(first)) = (&self.vectors, frames.first()) {
            if state.is_empty() && self.state_len == 0 {
                self.state_len = first.recorded_state.as_ref().map_or(0, Vec::len);
            }
            match action {
                Some(names) if names.is_empty() && self.action_len == 0 => {
                    self.action_len = first.recorded_action.as_ref().map_or(0, Vec::len);
                }
                None => self.action_len = self.state_len,
                Some(_) => {}
            }
        }
        let narrow = |v: &f64| f64::from(*v as f32).to_bits() == v.to_bits() || v.is_nan();
        self.wide |= frames.iter().any(|f| {
            f.recorded_state.iter().flatten().any(|v| !narrow(v))
                || f.recorded_action.iter().flatten().any(|v| !narrow(v))
        });
    }
}

/// The columns every LeRobot dataset has after its features, with their dtypes.
const INDEX_COLUMNS: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

/// LeRobot's integer `fps` for an episode: its frame rate rounded, where that is within 0.2 %
/// (NTSC's 59.94 and 29.97 Hz, the GoPro's, become 60 and 30; the `timestamp` column keeps
/// the recorded clock, which is what lerobot's video queries use).
pub(crate) fn whole_fps(e: &EpisodeRecord) -> Result<u32> {
    let rounded = e.fps.round();
    if !(1.0..=10_000.0).contains(&rounded) || (e.fps - rounded).abs() > 0.002 * e.fps {
        return Err(ExportError::FractionalFps {
            episode: e.id.to_string(),
            fps: e.fps,
        });
    }
    Ok(rounded as u32)
}

fn force_type() -> DataType {
    let item = |t: DataType| Arc::new(Field::new("item", t, true));
    DataType::List(item(DataType::List(item(DataType::List(item(DataType::Float32))))))
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// One episode's frames and images, read from the store, ready to become a batch.
#[derive(Debug)]
pub(crate) struct EpisodeRows {
    pub(crate) episode: EpisodeRecord,
    pub(crate) frames: Vec<FrameRecord>,
    /// Per stream of the layout (empty for a video stream).
    pub(crate) media: Vec<Vec<MediaRecord>>,
    pub(crate) episode_index: i64,
    pub(crate) first_index: i64,
    pub(crate) task_index: i64,
}

/// One stream's image column of an episode.
struct ImageColumn {
    column: ArrayRef,
    /// (height, width) of its images.
    size: (u32, u32),
    /// Whether the recorded bytes were written (else the training copies).
    original: bool,
    /// Statistics of lerobot's samples.
    stats: Option<FeatureStats>,
}

/// An episode as a batch of the data files' schema, with its per-feature statistics.
#[derive(Debug)]
pub(crate) struct EpisodeBatch {
    pub(crate) batch: RecordBatch,
    pub(crate) stats: Vec<(String, StatsShape, FeatureStats)>,
    /// Each image stream's position in the layout's streams, its image size and whether the
    /// recorded bytes were written.
    pub(crate) images: Vec<(usize, (u32, u32), bool)>,
}

impl EpisodeRows {
    fn inconsistent(&self, field: &str, expected: impl ToString, got: impl ToString) -> ExportError {
        ExportError::Inconsistent {
            episode: self.episode.id.to_string(),
            field: field.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }

    /// A frame's recorded vector, which must be there with `len` values.
    fn recorded<'v>(&self, values: Option<&'v Vec<f64>>, field: &str, len: usize) -> Result<&'v [f64]> {
        let values = values.ok_or_else(|| self.inconsistent(field, "a recorded vector", "null"))?;
        if values.len() != len {
            return Err(self.inconsistent(field, len, values.len()));
        }
        Ok(values)
    }

    /// The state and action vectors of every frame, row-major.
    fn vectors(&self, layout: &Layout) -> Result<(Vec<f64>, Vec<f64>)> {
        let mut state = Vec::with_capacity(self.frames.len() * layout.state_len);
        let mut action = Vec::with_capacity(self.frames.len() * layout.action_len);
        for f in &self.frames {
            let at = |what: &str| format!("frames.{what} of frame {}", f.index.0);
            match &layout.vectors {
                Vectors::Recorded { .. } => {
                    let s = self.recorded(f.recorded_state.as_ref(), &at("recorded_state"), layout.state_len)?;
                    state.extend_from_slice(s);
                    if layout.recorded_action() {
                        let a = self.recorded(f.recorded_action.as_ref(), &at("recorded_action"), layout.action_len)?;
                        action.extend_from_slice(a);
                    } else {
                        action.extend_from_slice(s);
                    }
                }
                Vectors::FromPoses { arms } => {
                    if f.arms.len() != *arms {
                        return Err(self.inconsistent(&at("arms"), arms, f.arms.len()));
                    }
                    for arm in &f.arms {
                        let pose = arm
                            .base_from_ee
                            .ok_or_else(|| self.inconsistent(&at("position"), "a pose per arm", "none"))?;
                        let r: Rotation3<f64> = pose.rotation.to_rotation_matrix();
                        let m = r.matrix();
                        let t = pose.translation.vector;
                        state.extend_from_slice(&[
                            t.x,
                            t.y,
                            t.z,
                            m[(0, 0)],
                            m[(1, 0)],
                            m[(2, 0)],
                            m[(0, 1)],
                            m[(1, 1)],
                            m[(2, 1)],
                        ]);
                        state.push(f64::from(arm.gripper_width));
                    }
                }
                Vectors::FromJoints { joints, arms } => {
                    if f.arms.len() != *arms {
                        return Err(self.inconsistent(&at("arms"), arms, f.arms.len()));
                    }
                    let j = f
                        .joint_positions
                        .as_ref()
                        .ok_or_else(|| self.inconsistent(&at("joint_positions"), "joints", "null"))?;
                    if j.len() != joints.len() {
                        return Err(self.inconsistent(&at("joint_positions"), joints.len(), j.len()));
                    }
                    state.extend(j.iter().map(|v| f64::from(*v)));
                    state.extend(f.arms.iter().map(|a| f64::from(a.gripper_width)));
                }
            }
            if state.len() % layout.state_len.max(1) != 0 {
                return Err(self.inconsistent(&at("arms"), layout.state_len, state.len() % layout.state_len.max(1)));
            }
        }
        if !matches!(layout.vectors, Vectors::Recorded { .. }) {
            action.clone_from(&state);
        }
        Ok((state, action))
    }

    /// The episode as a batch, its images encoded (CPU work: run off the async runtime).
    pub(crate) fn into_batch(self, layout: &Layout, size: crate::ImageSize) -> Result<EpisodeBatch> {
        let n = self.frames.len();
        let schema = layout.schema();
        let (state, action) = self.vectors(layout)?;
        let mut stats = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::with_capacity(schema.fields().len());
        let count = n as u64;
        for (key, values, len) in [(STATE, &state, layout.state_len), (ACTION, &action, layout.action_len)] {
            if let Some(s) = FeatureStats::of_rows(&narrowed(values, layout.wide), len, count) {
                stats.push((key.to_owned(), StatsShape::Vector, s));
            }
            columns.push(vector_column(values, len, layout.wide)?);
        }
        for (k, sensor) in layout.force_sensors.iter().enumerate() {
            let mut values = Vec::with_capacity(n * FORCE_FIELD_LEN);
            for f in &self.frames {
                let field = f.force_fields.get(k).ok_or_else(|| {
                    self.inconsistent(
                        &format!("force_fields of frame {}", f.index.0),
                        layout.force_sensors.len(),
                        f.force_fields.len(),
                    )
                })?;
                values.extend_from_slice(field.values());
            }
            let rows: Vec<f64> = values.iter().map(|v| f64::from(*v)).collect();
            if let Some(s) = FeatureStats::of_rows(&rows, 3, count) {
                stats.push((Layout::force_key(sensor), StatsShape::Vector, s));
            }
            columns.push(force_column(values, n)?);
        }
        let mut images = Vec::with_capacity(layout.streams.len());
        for (s, ((stream, rows), video)) in layout.streams.iter().zip(&self.media).zip(&layout.videos).enumerate() {
            if video.is_some() {
                continue;
            }
            if rows.len() != n {
                return Err(self.inconsistent(&format!("media.{stream} rows"), n, rows.len()));
            }
            let image = self.image_column(stream, rows, size)?;
            if let Some(s) = image.stats {
                stats.push((Layout::image_key(stream), StatsShape::Image, s));
            }
            columns.push(image.column);
            images.push((s, image.size, image.original));
        }
        let timestamps: Vec<f64> = self.frames.iter().map(|f| f.timestamp_s).collect();
        let frame_index: Vec<i64> = self.frames.iter().map(|f| i64::from(f.index.0)).collect();
        let index: Vec<i64> = (0..n as i64).map(|k| self.first_index + k).collect();
        let scalars: [(&str, Vec<f64>); 5] = [
            ("timestamp", timestamps.iter().map(|t| f64::from(*t as f32)).collect()),
            ("frame_index", frame_index.iter().map(|v| *v as f64).collect()),
            ("episode_index", vec![self.episode_index as f64; n]),
            ("index", index.iter().map(|v| *v as f64).collect()),
            ("task_index", vec![self.task_index as f64; n]),
        ];
        for (key, values) in &scalars {
            if let Some(s) = FeatureStats::of_rows(values, 1, count) {
                stats.push(((*key).to_owned(), StatsShape::Scalar, s));
            }
        }
        columns.push(Arc::new(Float32Array::from_iter_values(
            timestamps.iter().map(|t| *t as f32),
        )));
        columns.push(Arc::new(Int64Array::from(frame_index)));
        columns.push(Arc::new(Int64Array::from(vec![self.episode_index; n])));
        columns.push(Arc::new(Int64Array::from(index)));
        columns.push(Arc::new(Int64Array::from(vec![self.task_index; n])));
        let batch =
            RecordBatch::try_new(schema, columns).map_err(|e| self.inconsistent("data batch", "the data schema", e))?;
        Ok(EpisodeBatch { batch, stats, images })
    }

    /// A stream's image column: the recorded bytes where kept and readable by lerobot
    /// (PNG, JPEG), else the training copy as PNG; and the statistics of lerobot's samples.
    fn image_column(&self, stream: &StreamName, rows: &[MediaRecord], size: crate::ImageSize) -> Result<ImageColumn> {
        let bad = |frame: u32, reason: String| ExportError::Image {
            episode: self.episode.id.to_string(),
            stream: stream.to_string(),
            frame,
            reason,
        };
        let original = keeps_recorded(rows, size);
        let mut bytes = Vec::with_capacity(rows.len());
        let mut dims = None;
        for r in rows {
            let (encoded, h, w) = match (&r.original, original) {
                (Some(o), true) => (o.clone(), r.source_height, r.source_width),
                _ => (
                    png(r).map_err(|e| bad(r.index.0, e))?,
                    r.image.height(),
                    r.image.width(),
                ),
            };
            if *dims.get_or_insert((h, w)) != (h, w) {
                return Err(bad(r.index.0, format!("{h} x {w} pixels, frame 0 had {:?}", dims)));
            }
            bytes.push(encoded);
        }
        // lerobot's samples, as value counts per channel (the training copies' pixels are at
        // hand; recorded bytes are decoded).
        let samples = sample_indices(bytes.len());
        let mut counts = [[0u64; 256]; 3];
        for &k in &samples {
            let (Some(encoded), Some(row)) = (bytes.get(k), rows.get(k)) else {
                continue;
            };
            let decoded;
            let (pixels, height, width) = if original {
                decoded = image::load_from_memory(encoded)
                    .map_err(|e| bad(k as u32, e.to_string()))?
                    .to_rgb8();
                (
                    decoded.as_raw().as_slice(),
                    decoded.height() as usize,
                    decoded.width() as usize,
                )
            } else {
                (
                    row.image.pixels(),
                    row.image.height() as usize,
                    row.image.width() as usize,
                )
            };
            count_pixels(&mut counts, pixels, height, width);
        }
        let stats = FeatureStats::of_u8_counts(&counts, samples.len() as u64);
        let values = BinaryArray::from_iter_values(bytes.iter());
        let paths = StringArray::new_null(rows.len());
        let column = StructArray::try_new(image_fields(), vec![Arc::new(values), Arc::new(paths)], None)
            .map_err(|e| bad(0, e.to_string()))?;
        Ok(ImageColumn {
            column: Arc::new(column),
            size: dims.unwrap_or((0, 0)),
            original,
            stats,
        })
    }
}

/// Whether an episode's stream is written from the bytes it was recorded as: the export wants
/// the original size and every frame kept PNG or JPEG bytes (what lerobot reads); else from
/// the training copies.
pub(crate) fn keeps_recorded(rows: &[MediaRecord], size: crate::ImageSize) -> bool {
    size == crate::ImageSize::Original
        && rows
            .iter()
            .all(|r| r.original.is_some() && matches!(r.encoding.as_deref(), Some("png" | "jpeg")))
}

/// The (height, width) a frame is written at (see [`keeps_recorded`]).
pub(crate) fn frame_size(r: &MediaRecord, recorded: bool) -> (u32, u32) {
    if recorded {
        (r.source_height, r.source_width)
    } else {
        (r.image.height(), r.image.width())
    }
}

/// A frame's RGB24 pixels and their (height, width).
pub(crate) type FramePixels<'a> = (std::borrow::Cow<'a, [u8]>, (u32, u32));

/// A frame's RGB24 pixels as the export writes them: its recorded bytes decoded, or its
/// training copy; and their (height, width).
pub(crate) fn frame_rgb(r: &MediaRecord, recorded: bool) -> std::result::Result<FramePixels<'_>, String> {
    match (&r.original, recorded) {
        (Some(bytes), true) => {
            let decoded = image::load_from_memory(bytes).map_err(|e| e.to_string())?.to_rgb8();
            let size = (decoded.height(), decoded.width());
            Ok((std::borrow::Cow::Owned(decoded.into_raw()), size))
        }
        _ => Ok((
            std::borrow::Cow::Borrowed(r.image.pixels()),
            (r.image.height(), r.image.width()),
        )),
    }
}

/// The values as their column stores them (float32 unless the layout is wide).
fn narrowed(values: &[f64], wide: bool) -> Vec<f64> {
    if wide {
        values.to_vec()
    } else {
        values.iter().map(|v| f64::from(*v as f32)).collect()
    }
}

fn vector_column(values: &[f64], len: usize, wide: bool) -> Result<ArrayRef> {
    let (item, array): (DataType, ArrayRef) = if wide {
        (DataType::Float64, Arc::new(Float64Array::from(values.to_vec())))
    } else {
        (
            DataType::Float32,
            Arc::new(Float32Array::from_iter_values(values.iter().map(|v| *v as f32))),
        )
    };
    FixedSizeListArray::try_new(Arc::new(Field::new("item", item, true)), len as i32, array, None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| ExportError::Inconsistent {
            episode: "(batch)".into(),
            field: "state/action".into(),
            expected: format!("{len} values per frame"),
            got: e.to_string(),
        })
}

/// A (35, 20, 3) force field per row as `datasets`' Array3D storage (nested lists).
fn force_column(values: Vec<f32>, rows: usize) -> Result<ArrayRef> {
    let item = |t: DataType| Arc::new(Field::new("item", t, true));
    let build = || -> std::result::Result<ArrayRef, arrow::error::ArrowError> {
        let inner = ListArray::try_new(
            item(DataType::Float32),
            OffsetBuffer::from_lengths(std::iter::repeat_n(3, rows * 700)),
            Arc::new(Float32Array::from(values)),
            None,
        )?;
        let middle = ListArray::try_new(
            item(inner.data_type().clone()),
            OffsetBuffer::from_lengths(std::iter::repeat_n(20, rows * 35)),
            Arc::new(inner),
            None,
        )?;
        let outer = ListArray::try_new(
            item(middle.data_type().clone()),
            OffsetBuffer::from_lengths(std::iter::repeat_n(35, rows)),
            Arc::new(middle),
            None,
        )?;
        Ok(Arc::new(outer))
    };
    build().map_err(|e| ExportError::Inconsistent {
        episode: "(batch)".into(),
        field: "force_fields".into(),
        expected: "35 x 20 x 3 values per field".into(),
        got: e.to_string(),
    })
}

/// The training copy of a frame as PNG.
fn png(r: &MediaRecord) -> std::result::Result<Vec<u8>, String> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(
        r.image.pixels(),
        r.image.width(),
        r.image.height(),
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| e.to_string())?;
    Ok(out)
}

use image::ImageEncoder as _;

/// An episode's image streams, for an error that says how two episodes differ.
pub(crate) fn stream_list(e: &EpisodeRecord) -> String {
    e.media_streams
        .iter()
        .map(|s| s.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use touchline_store::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
    use touchline_store::{ArmState, EpisodeId, FrameIndex, TrackingState};

    use super::*;

    fn episode(arms: u8) -> EpisodeRecord {
        let mut e = touchline_testkit::episode_record("pose-0", touchline_store::CollectionSystem::VrTeleop, 1);
        e.arms = arms;
        e
    }

    #[test]
    fn vectors_from_poses_are_position_the_first_two_columns_of_r_and_the_width() {
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -0.7);
        let pose = Isometry3::from_parts(Translation3::new(0.4, -0.1, 0.25), rotation);
        let frame = FrameRecord {
            episode: EpisodeId::new("pose-0").unwrap(),
            index: FrameIndex(0),
            timestamp_s: 0.0,
            arms: vec![ArmState::new(pose, 0.042, TrackingState::Ok).unwrap()],
            joint_positions: None,
            force_fields: vec![],
            wrench: vec![],
            recorded_state: None,
            recorded_action: None,
        };
        let e = episode(1);
        let layout = Layout::of(&[&e], true).unwrap();
        assert_eq!(layout.vectors.state_names()[9], "gripper.width_m");
        let rows = EpisodeRows {
            episode: e,
            frames: vec![frame],
            media: vec![],
            episode_index: 0,
            first_index: 0,
            task_index: 0,
        };
        let (state, action) = rows.vectors(&layout).unwrap();
        let r = rotation.to_rotation_matrix();
        let m = r.matrix();
        let want = [
            0.4,
            -0.1,
            0.25,
            m[(0, 0)],
            m[(1, 0)],
            m[(2, 0)],
            m[(0, 1)],
            m[(1, 1)],
            m[(2, 1)],
            f64::from(0.042f32),
        ];
        assert_eq!(state.len(), 10);
        for (got, want) in state.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{state:?}");
        }
        assert_eq!(action, state, "no recorded action: the action is the pose reached");
    }

    #[test]
    fn recorded_vectors_without_names_take_their_length_from_the_frames() {
        let mut e = episode(1);
        e.recorded_state_names = Some(vec![]);
        e.recorded_action_names = Some(vec![]);
        let mut layout = Layout::of(&[&e], true).unwrap();
        assert_eq!(layout.state_len, 0);
        let frame = FrameRecord {
            episode: EpisodeId::new("pose-0").unwrap(),
            index: FrameIndex(0),
            timestamp_s: 0.0,
            arms: vec![],
            joint_positions: None,
            force_fields: vec![],
            wrench: vec![],
            recorded_state: Some(vec![0.5; 10]),
            recorded_action: Some(vec![0.25; 7]),
        };
        layout.widen_for(std::slice::from_ref(&frame));
        assert_eq!((layout.state_len, layout.action_len, layout.wide), (10, 7, false));
        assert_eq!(layout.features()["observation.state"]["names"], serde_json::Value::Null);
        let mut wide = frame;
        wide.recorded_state = Some(vec![0.1; 10]);
        layout.widen_for(&[wide]);
        assert!(layout.wide, "0.1 is not a float32: the vectors stay float64");
    }

    #[test]
    fn layouts_that_differ_name_both_episodes_and_fractional_clocks_are_refused() {
        let (one, mut two) = (episode(1), episode(2));
        two.id = EpisodeId::new("pose-1").unwrap();
        let err = Layout::of(&[&one, &two], true).unwrap_err().to_string();
        assert!(
            err.contains("pose-0") && err.contains("pose-1") && err.contains("state vectors"),
            "{err}"
        );
        let mut odd = episode(1);
        odd.fps = 12.5;
        assert!(matches!(
            Layout::of(&[&odd], true),
            Err(ExportError::FractionalFps { .. })
        ));
        odd.fps = 59.94;
        assert_eq!(Layout::of(&[&odd], true).unwrap().fps, 60);
    }
}
