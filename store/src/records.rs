//! Typed rows of every table and their conversion to and from Arrow record batches.
//!
//! Constructors check their input (finite values, unit quaternions, image sizes), so a record
//! that exists is one the store can hold.

use std::ops::Range;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, ArrowPrimitiveType, AsArray, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array,
    Float64Array, Int64Array, ListArray, PrimitiveArray, RecordBatch, StringArray, UInt8Array, UInt32Array,
};
use arrow::buffer::{NullBuffer, OffsetBuffer};
use arrow::datatypes::{
    Field, FieldRef, Float32Type, Float64Type, Int32Type, Int64Type, Schema, SchemaRef, UInt8Type, UInt32Type,
};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::error::{Result, StoreError};
use crate::ids::{CollectionSystem, EpisodeId, FrameIndex, StreamName, TrackingState};

/// Values per Xense force field: a 3-D force vector on a 35 x 20 grid.
pub const FORCE_FIELD_ROWS: usize = 35;
/// Columns of the force grid.
pub const FORCE_FIELD_COLS: usize = 20;
/// Values per force field.
pub const FORCE_FIELD_LEN: usize = FORCE_FIELD_ROWS * FORCE_FIELD_COLS * 3;

/// How far from 1 a quaternion's norm may be before it is rejected rather than normalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Pose, gripper and tracking state of one arm (gripper) at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmState {
    /// End-effector pose in the robot base frame; `None` for an arm recorded in joint space
    /// only (the fork's `bi_arx5`), where no pose is invented.
    pub base_from_ee: Option<Isometry3<f64>>,
    /// Gripper opening in metres.
    pub gripper_width: f32,
    /// Whether the pose was tracked, interpolated or lost.
    pub tracking: TrackingState,
}

impl ArmState {
    /// Builds an arm state from a position (m) and an `[x, y, z, w]` quaternion, which must be
    /// finite and of unit norm within [`QUATERNION_NORM_TOLERANCE`].
    pub fn from_parts(
        position: [f64; 3],
        quaternion_xyzw: [f64; 4],
        gripper_width: f32,
        tracking: TrackingState,
    ) -> Result<Self> {
        if position.iter().any(|v| !v.is_finite()) {
            return Err(StoreError::invalid(
                "position",
                "finite metres",
                format!("{position:?}"),
            ));
        }
        let [x, y, z, w] = quaternion_xyzw;
        let quaternion = Quaternion::new(w, x, y, z);
        let norm = quaternion.norm();
        if !norm.is_finite() || (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(StoreError::invalid(
                "orientation_xyzw",
                format!("a unit quaternion (|q| within {QUATERNION_NORM_TOLERANCE} of 1)"),
                format!("{quaternion_xyzw:?} with norm {norm}"),
            ));
        }
        Self::new(
            Isometry3::from_parts(
                Translation3::new(position[0], position[1], position[2]),
                UnitQuaternion::new_normalize(quaternion),
            ),
            gripper_width,
            tracking,
        )
    }

    /// Builds an arm state from a pose; the gripper width must be finite.
    pub fn new(base_from_ee: Isometry3<f64>, gripper_width: f32, tracking: TrackingState) -> Result<Self> {
        if !gripper_width.is_finite() {
            return Err(StoreError::invalid(
                "gripper_width",
                "finite metres",
                gripper_width.to_string(),
            ));
        }
        if base_from_ee.translation.vector.iter().any(|v| !v.is_finite()) {
            return Err(StoreError::invalid(
                "position",
                "finite metres",
                format!("{:?}", base_from_ee.translation.vector),
            ));
        }
        Ok(ArmState {
            base_from_ee: Some(base_from_ee),
            gripper_width,
            tracking,
        })
    }

    /// An arm recorded in joint space only: its gripper width, no pose.
    pub fn without_pose(gripper_width: f32) -> Result<Self> {
        if !gripper_width.is_finite() {
            return Err(StoreError::invalid(
                "gripper_width",
                "finite metres",
                gripper_width.to_string(),
            ));
        }
        Ok(ArmState {
            base_from_ee: None,
            gripper_width,
            tracking: TrackingState::Ok,
        })
    }

    /// The end-effector position (m) in the base frame, where there is a pose.
    pub fn position(&self) -> Option<[f64; 3]> {
        self.base_from_ee.map(|pose| {
            let t = &pose.translation.vector;
            [t.x, t.y, t.z]
        })
    }

    /// The end-effector orientation as `[x, y, z, w]`, where there is a pose.
    pub fn quaternion_xyzw(&self) -> Option<[f64; 4]> {
        self.base_from_ee.map(|pose| {
            let q = pose.rotation.quaternion();
            [q.i, q.j, q.k, q.w]
        })
    }
}

/// A force field of one Xense sensor: 35 x 20 x 3 float32 values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ForceField(Vec<f32>);

impl ForceField {
    /// A force field of exactly `FORCE_FIELD_LEN` finite values.
    pub fn new(values: Vec<f32>) -> Result<Self> {
        if values.len() != FORCE_FIELD_LEN {
            return Err(StoreError::invalid(
                "force_fields",
                format!("{FORCE_FIELD_LEN} values (35 x 20 x 3)"),
                format!("{} values", values.len()),
            ));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(StoreError::invalid("force_fields", "finite values", "NaN or infinity"));
        }
        Ok(ForceField(values))
    }

    /// The values, row-major (35 x 20 x 3).
    pub fn values(&self) -> &[f32] {
        &self.0
    }
}

/// One row of `frames`.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// The episode.
    pub episode: EpisodeId,
    /// Frame index within the episode, from 0.
    pub index: FrameIndex,
    /// Time since the episode's first frame (s).
    pub timestamp_s: f64,
    /// One entry per arm, in the episode's arm order.
    pub arms: Vec<ArmState>,
    /// All arms' joints concatenated, in the episode's `joint_names` order.
    pub joint_positions: Option<Vec<f32>>,
    /// One per force sensor, in the episode's `force_sensors` order.
    pub force_fields: Vec<ForceField>,
    /// One per arm where a wrench was recorded (else empty): fx, fy, fz, tx, ty, tz.
    pub wrench: Vec<[f32; 6]>,
    /// The source's state vector exactly as recorded (a LeRobot dataset's `observation.state`,
    /// in its `names` order, which the episode's `recorded_state_names` keeps), where the
    /// source has one: what an export writes back bit for bit, beside the poses parsed from it.
    pub recorded_state: Option<Vec<f64>>,
    /// The source's action vector exactly as recorded (LeRobot `action`; names in the
    /// episode's `recorded_action_names`), where the source has one.
    pub recorded_action: Option<Vec<f64>>,
}

/// One row of `episodes`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The episode's id.
    pub id: EpisodeId,
    /// The system that recorded it.
    pub system: CollectionSystem,
    /// Task label.
    pub task: String,
    /// Who demonstrated, where recorded.
    pub operator: Option<String>,
    /// sha256 of the uploaded source bytes this episode came from.
    pub source_sha256: String,
    /// Display name of the recording.
    pub source_name: String,
    /// Frame rate of the frame clock.
    pub fps: f64,
    /// Frames.
    pub frame_count: u32,
    /// Length (s).
    pub duration_s: f64,
    /// Arms (grippers) per frame.
    pub arms: u8,
    /// Whether the episode passed ingest's checks (gaps, length).
    pub valid: bool,
    /// Why not, where invalid.
    pub invalid_reason: Option<String>,
    /// Whether the attempt succeeded, where the upload says so (failed attempts are kept).
    pub success: Option<bool>,
    /// Names of the joint positions, in order (empty: none recorded).
    pub joint_names: Vec<String>,
    /// Names of the force sensors, in the order of `force_fields`.
    pub force_sensors: Vec<String>,
    /// Image streams with a media table.
    pub media_streams: Vec<StreamName>,
    /// Trajectory-quality metrics of the end effector, once computed (none for an episode
    /// recorded in joint space only).
    pub quality: Option<EpisodeQuality>,
    /// The joint-space metrics, once computed, for an episode that recorded joint positions.
    pub joint_quality: Option<JointQuality>,
    /// The robot type the source names (LeRobot `robot_type`: `xense_flare`, `bi_arx5`).
    pub robot_type: Option<String>,
    /// Names of the frames' `recorded_state` entries, where the source recorded a state vector.
    pub recorded_state_names: Option<Vec<String>>,
    /// Names of the frames' `recorded_action` entries, where the source recorded actions.
    pub recorded_action_names: Option<Vec<String>>,
    /// Tags curation gave the episode (edits, not a column of the table: empty as read from
    /// a file, filled by a snapshot's reads).
    pub tags: Vec<String>,
}

/// Per-episode metrics of the joint-space trajectory (all arms' joints as one vector; rad for
/// revolute joints), on the same analysis clock as [`EpisodeQuality`]: what stands in for the
/// end-effector metrics where an arm was recorded in joint space only (docs/METRICS.md).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct JointQuality {
    /// RMS of the joint vector's jerk (rad/s^3).
    pub jerk_rms: f64,
    /// SPARC of the joint-space speed profile (closer to 0: smoother).
    pub sparc: f64,
    /// Fraction of the episode's middle with the joints idle (hesitation).
    pub idle_fraction: f64,
    /// Length of the smoothed joint-space path (rad).
    pub path_length_rad: f64,
}

/// Per-episode trajectory-quality metrics (definitions and units in docs/METRICS.md).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct EpisodeQuality {
    /// Fraction of frames with tracking lost.
    pub lost_fraction: f64,
    /// Fraction of frames interpolated.
    pub interpolated_fraction: f64,
    /// Longest run of lost frames (s).
    pub longest_gap_s: f64,
    /// Speed and acceleration outliers.
    pub speed_outliers: u32,
    /// Hampel-filter position outliers.
    pub hampel_outliers: u32,
    /// RMS jerk (m/s^3) on the analysis clock.
    pub jerk_rms: f64,
    /// SPARC smoothness (closer to 0: smoother).
    pub sparc: f64,
    /// Fraction of the episode's middle spent idle.
    pub idle_fraction: f64,
    /// Gripper-width noise (mm).
    pub gripper_noise_mm: f64,
    /// Length of the smoothed end-effector path (m).
    pub path_length_m: f64,
}

/// A uint8 RGB image, row-major, `height * width * 3` bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    height: u32,
    width: u32,
    pixels: Vec<u8>,
}

impl RgbImage {
    /// An RGB image; `pixels` must hold `height * width * 3` bytes.
    pub fn new(height: u32, width: u32, pixels: Vec<u8>) -> Result<Self> {
        let expected = height as usize * width as usize * 3;
        if height == 0 || width == 0 || pixels.len() != expected {
            return Err(StoreError::invalid(
                "pixels",
                format!("{height} x {width} x 3 = {expected} bytes"),
                format!("{} bytes", pixels.len()),
            ));
        }
        Ok(RgbImage { height, width, pixels })
    }

    /// Rows.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Columns.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// RGB bytes, row-major.
    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }
}

/// One row of a `media.<stream>` table.
#[derive(Debug, Clone, PartialEq)]
pub struct MediaRecord {
    /// The episode.
    pub episode: EpisodeId,
    /// Frame index within the episode.
    pub index: FrameIndex,
    /// Time since the episode's first frame (s).
    pub timestamp_s: f64,
    /// Encoding of `original` (`png`, `jpeg`, `jxl`), or `None` where the source was a video
    /// stream (the video file itself is kept with the upload).
    pub encoding: Option<String>,
    /// The encoded bytes as recorded (JPEG, PNG), where the source was encoded.
    pub original: Option<Vec<u8>>,
    /// Height of the image as recorded.
    pub source_height: u32,
    /// Width of the image as recorded.
    pub source_width: u32,
    /// The training-resolution copy.
    pub image: RgbImage,
}

// ---------------------------------------------------------------------------------------------
// Arrow conversion helpers.

/// A table's columns, each field beside its array: the table's schema is the fields of its
/// columns built from no rows, so schema and arrays cannot disagree on order, type or
/// nullability.
#[derive(Default)]
pub(crate) struct TableColumns(Vec<(Field, ArrayRef)>);

impl TableColumns {
    fn push(&mut self, name: &str, nullable: bool, array: ArrayRef) {
        self.0
            .push((Field::new(name, array.data_type().clone(), nullable), array));
    }

    pub(crate) fn schema(&self) -> SchemaRef {
        Arc::new(Schema::new(
            self.0.iter().map(|(field, _)| field.clone()).collect::<Vec<_>>(),
        ))
    }

    fn into_batch(self) -> Result<RecordBatch> {
        let schema = self.schema();
        let arrays = self.0.into_iter().map(|(_, array)| array).collect();
        RecordBatch::try_new(schema, arrays).map_err(|e| StoreError::arrow("building record batch", e))
    }
}

fn item(values: &ArrayRef) -> FieldRef {
    Arc::new(Field::new("item", values.data_type().clone(), false))
}

/// A list column with `lengths[row]` items per row.
fn list(lengths: impl IntoIterator<Item = usize>, values: ArrayRef, nulls: Option<NullBuffer>) -> Result<ArrayRef> {
    ListArray::try_new(item(&values), OffsetBuffer::from_lengths(lengths), values, nulls)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| StoreError::arrow("building list column", e))
}

fn fixed(size: usize, values: ArrayRef) -> Result<ArrayRef> {
    let size = i32::try_from(size).map_err(|_| StoreError::invalid("list size", "< 2^31", size.to_string()))?;
    FixedSizeListArray::try_new(item(&values), size, values, None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| StoreError::arrow("building fixed-size list column", e))
}

fn utf8_lists(rows: impl Iterator<Item = Vec<String>>) -> Result<ArrayRef> {
    let rows: Vec<Vec<String>> = rows.collect();
    let values = StringArray::from(rows.iter().flatten().map(String::as_str).collect::<Vec<_>>());
    list(rows.iter().map(Vec::len), Arc::new(values), None)
}

/// A nullable `list<utf8>` column: null where a row has no list.
fn opt_utf8_lists<'r>(rows: impl Iterator<Item = Option<&'r Vec<String>>>) -> Result<ArrayRef> {
    let rows: Vec<Option<&Vec<String>>> = rows.collect();
    let values = StringArray::from(
        rows.iter()
            .flatten()
            .flat_map(|r| r.iter())
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let nulls = NullBuffer::from(rows.iter().map(Option::is_some).collect::<Vec<_>>());
    list(
        rows.iter().map(|r| r.map_or(0, |v| v.len())),
        Arc::new(values),
        Some(nulls),
    )
}

/// A nullable `list<float64>` column: null where a row has no list.
fn opt_f64_lists<'r>(rows: impl Iterator<Item = Option<&'r Vec<f64>>>) -> Result<ArrayRef> {
    let rows: Vec<Option<&Vec<f64>>> = rows.collect();
    let values = Float64Array::from_iter_values(rows.iter().flatten().flat_map(|r| r.iter().copied()));
    let nulls = NullBuffer::from(rows.iter().map(Option::is_some).collect::<Vec<_>>());
    list(
        rows.iter().map(|r| r.map_or(0, |v| v.len())),
        Arc::new(values),
        Some(nulls),
    )
}

/// The rows `row` of `list` covers in its values.
fn span(list: &ListArray, row: usize) -> Option<Range<usize>> {
    let offsets = list.value_offsets();
    let start = usize::try_from(*offsets.get(row)?).ok()?;
    let end = usize::try_from(*offsets.get(row + 1)?).ok()?;
    (start <= end).then_some(start..end)
}

/// Typed access to a record batch's columns with errors that name table and column.
struct Columns<'a> {
    table: &'static str,
    batch: &'a RecordBatch,
}

impl<'a> Columns<'a> {
    fn bad(&self, name: &str, expected: &str) -> StoreError {
        StoreError::BadColumn {
            table: self.table.into(),
            column: name.into(),
            expected: expected.into(),
        }
    }

    fn typed<T: ?Sized>(
        &self,
        name: &str,
        expected: &str,
        cast: impl Fn(&'a dyn Array) -> Option<&'a T>,
    ) -> Result<&'a T> {
        self.batch
            .column_by_name(name)
            .and_then(|c| cast(c.as_ref()))
            .ok_or_else(|| self.bad(name, expected))
    }

    fn strings(&self, name: &str) -> Result<&'a StringArray> {
        self.typed(name, "utf8", |c| c.as_string_opt::<i32>())
    }

    fn primitive<T: ArrowPrimitiveType>(&self, name: &str, expected: &str) -> Result<&'a PrimitiveArray<T>> {
        self.typed(name, expected, |c| c.as_primitive_opt::<T>())
    }

    /// A column appended to the table after its first layout: `None` in older files, which
    /// lack it (the schema check lets only trailing nullable columns be missing).
    fn appended_primitive<T: ArrowPrimitiveType>(
        &self,
        name: &str,
        expected: &str,
    ) -> Result<Option<&'a PrimitiveArray<T>>> {
        match self.batch.column_by_name(name) {
            None => Ok(None),
            Some(_) => self.primitive(name, expected).map(Some),
        }
    }

    /// An appended nullable `list<utf8>` column's value at `row`: `None` where the file lacks
    /// the column or the row is null.
    fn appended_strings_at(&self, name: &str, row: usize) -> Result<Option<Vec<String>>> {
        match self.batch.column_by_name(name) {
            Some(column) if column.is_valid(row) => self.strings_at(name, row).map(Some),
            _ => Ok(None),
        }
    }

    /// An appended nullable `list<float64>` column, parsed per row (`None`: absent or null).
    fn appended_f64_lists(&self, name: &str) -> Result<Vec<Option<Vec<f64>>>> {
        let rows = self.batch.num_rows();
        if self.batch.column_by_name(name).is_none() {
            return Ok(vec![None; rows]);
        }
        let (lists, values) = self.list_of::<Float64Type>(name, "list<float64>")?;
        (0..rows)
            .map(|row| {
                if !lists.is_valid(row) {
                    return Ok(None);
                }
                let range = self.span(lists, name, row)?;
                values
                    .get(range)
                    .map(|v| Some(v.to_vec()))
                    .ok_or_else(|| self.bad(name, "list offsets within the values"))
            })
            .collect()
    }

    fn booleans(&self, name: &str) -> Result<&'a BooleanArray> {
        self.typed(name, "bool", |c| c.as_boolean_opt())
    }

    fn binary(&self, name: &str) -> Result<&'a BinaryArray> {
        self.typed(name, "binary", |c| c.as_binary_opt::<i32>())
    }

    /// A `list<T>` column and its values.
    fn list_of<T: ArrowPrimitiveType>(&self, name: &str, expected: &str) -> Result<(&'a ListArray, &'a [T::Native])> {
        let list = self.typed(name, expected, |c| c.as_list_opt::<i32>())?;
        let values = list
            .values()
            .as_primitive_opt::<T>()
            .ok_or_else(|| self.bad(name, expected))?;
        Ok((list, values.values()))
    }

    /// A `list<T[n]>` column and its flat values.
    fn list_of_fixed<T: ArrowPrimitiveType>(
        &self,
        name: &str,
        expected: &str,
    ) -> Result<(&'a ListArray, &'a [T::Native])> {
        let list = self.typed(name, expected, |c| c.as_list_opt::<i32>())?;
        let values = list
            .values()
            .as_fixed_size_list_opt()
            .and_then(|fixed| fixed.values().as_primitive_opt::<T>())
            .ok_or_else(|| self.bad(name, expected))?;
        Ok((list, values.values()))
    }

    /// The rows `row` of a list column covers, checked against its values.
    fn span(&self, list: &ListArray, name: &str, row: usize) -> Result<Range<usize>> {
        span(list, row).ok_or_else(|| self.bad(name, "list offsets within the values"))
    }

    fn strings_at(&self, name: &str, row: usize) -> Result<Vec<String>> {
        let lists = self.typed(name, "list<utf8>", |c| c.as_list_opt::<i32>())?;
        let strings = lists
            .values()
            .as_string_opt::<i32>()
            .ok_or_else(|| self.bad(name, "list<utf8>"))?;
        let range = self.span(lists, name, row)?;
        if range.end > strings.len() {
            return Err(self.bad(name, "list offsets within the values"));
        }
        Ok(range.map(|k| strings.value(k).to_owned()).collect())
    }
}

fn opt_string(array: &StringArray, row: usize) -> Option<String> {
    array.is_valid(row).then(|| array.value(row).to_owned())
}

/// `values[range]` as an array of `N`, or a column error.
fn chunk<const N: usize, T: Copy>(values: &[T], at: usize, bad: impl Fn() -> StoreError) -> Result<[T; N]> {
    values
        .get(at * N..(at + 1) * N)
        .and_then(|v| <[T; N]>::try_from(v).ok())
        .ok_or_else(bad)
}

// ---------------------------------------------------------------------------------------------
// episodes

/// The columns of `episodes` holding `rows`.
pub(crate) fn episodes_columns(rows: &[EpisodeRecord]) -> Result<TableColumns> {
    let mut c = TableColumns::default();
    let utf8 =
        |f: fn(&EpisodeRecord) -> &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(rows.iter().map(f))) };
    let utf8_opt =
        |f: fn(&EpisodeRecord) -> Option<&str>| -> ArrayRef { Arc::new(StringArray::from_iter(rows.iter().map(f))) };
    c.push("episode_id", false, utf8(|r| r.id.as_str()));
    c.push("system", false, utf8(|r| r.system.as_str()));
    c.push("task", false, utf8(|r| r.task.as_str()));
    c.push("operator", true, utf8_opt(|r| r.operator.as_deref()));
    c.push("source_sha256", false, utf8(|r| r.source_sha256.as_str()));
    c.push("source_name", false, utf8(|r| r.source_name.as_str()));
    c.push(
        "fps",
        false,
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.fps))),
    );
    c.push(
        "frame_count",
        false,
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.frame_count))),
    );
    c.push(
        "duration_s",
        false,
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.duration_s))),
    );
    c.push(
        "arms",
        false,
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.arms))),
    );
    c.push(
        "valid",
        false,
        Arc::new(BooleanArray::from_iter(rows.iter().map(|r| Some(r.valid)))),
    );
    c.push("invalid_reason", true, utf8_opt(|r| r.invalid_reason.as_deref()));
    c.push(
        "success",
        true,
        Arc::new(BooleanArray::from_iter(rows.iter().map(|r| r.success))),
    );
    c.push(
        "joint_names",
        false,
        utf8_lists(rows.iter().map(|r| r.joint_names.clone()))?,
    );
    c.push(
        "force_sensors",
        false,
        utf8_lists(rows.iter().map(|r| r.force_sensors.clone()))?,
    );
    c.push(
        "media_streams",
        false,
        utf8_lists(
            rows.iter()
                .map(|r| r.media_streams.iter().map(|s| s.as_str().to_owned()).collect()),
        )?,
    );
    // Trajectory-quality metrics (docs/METRICS.md); null until `touchline quality` ran.
    let q = |f: fn(&EpisodeQuality) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter(rows.iter().map(|r| r.quality.as_ref().map(f))))
    };
    let n = |f: fn(&EpisodeQuality) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter(rows.iter().map(|r| r.quality.as_ref().map(f))))
    };
    c.push("lost_fraction", true, q(|m| m.lost_fraction));
    c.push("interpolated_fraction", true, q(|m| m.interpolated_fraction));
    c.push("longest_gap_s", true, q(|m| m.longest_gap_s));
    c.push("speed_outliers", true, n(|m| m.speed_outliers));
    c.push("hampel_outliers", true, n(|m| m.hampel_outliers));
    c.push("jerk_rms", true, q(|m| m.jerk_rms));
    c.push("sparc", true, q(|m| m.sparc));
    c.push("idle_fraction", true, q(|m| m.idle_fraction));
    c.push("gripper_noise_mm", true, q(|m| m.gripper_noise_mm));
    c.push("path_length_m", true, q(|m| m.path_length_m));
    // Appended after the pose metrics (FORMAT_VERSION 3): files written before lack them.
    let j = |f: fn(&JointQuality) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| r.joint_quality.as_ref().map(f)),
        ))
    };
    c.push("joint_jerk_rms", true, j(|m| m.jerk_rms));
    c.push("joint_sparc", true, j(|m| m.sparc));
    c.push("joint_idle_fraction", true, j(|m| m.idle_fraction));
    c.push("joint_path_length_rad", true, j(|m| m.path_length_rad));
    // Appended with the recorded vectors (FORMAT_VERSION 5): files written before lack them.
    c.push("robot_type", true, utf8_opt(|r| r.robot_type.as_deref()));
    c.push(
        "recorded_state_names",
        true,
        opt_utf8_lists(rows.iter().map(|r| r.recorded_state_names.as_ref()))?,
    );
    c.push(
        "recorded_action_names",
        true,
        opt_utf8_lists(rows.iter().map(|r| r.recorded_action_names.as_ref()))?,
    );
    Ok(c)
}

/// Converts episode rows into a batch of the `episodes` schema.
pub fn episodes_to_batch(rows: &[EpisodeRecord]) -> Result<RecordBatch> {
    episodes_columns(rows)?.into_batch()
}

/// Parses a batch of the `episodes` schema into rows.
pub fn episodes_from_batch(batch: &RecordBatch) -> Result<Vec<EpisodeRecord>> {
    let c = Columns {
        table: "episodes",
        batch,
    };
    let id = c.strings("episode_id")?;
    let system = c.strings("system")?;
    let task = c.strings("task")?;
    let operator = c.strings("operator")?;
    let sha = c.strings("source_sha256")?;
    let source_name = c.strings("source_name")?;
    let fps = c.primitive::<Float64Type>("fps", "float64")?;
    let frame_count = c.primitive::<UInt32Type>("frame_count", "uint32")?;
    let duration = c.primitive::<Float64Type>("duration_s", "float64")?;
    let arms = c.primitive::<UInt8Type>("arms", "uint8")?;
    let valid = c.booleans("valid")?;
    let invalid_reason = c.strings("invalid_reason")?;
    let success = c.booleans("success")?;
    let float = |name: &str| c.primitive::<Float64Type>(name, "float64");
    let (lost, interpolated, gap) = (
        float("lost_fraction")?,
        float("interpolated_fraction")?,
        float("longest_gap_s")?,
    );
    let (jerk, sparc, idle) = (float("jerk_rms")?, float("sparc")?, float("idle_fraction")?);
    let (gripper_noise, path_length) = (float("gripper_noise_mm")?, float("path_length_m")?);
    let speed_outliers = c.primitive::<UInt32Type>("speed_outliers", "uint32")?;
    let hampel_outliers = c.primitive::<UInt32Type>("hampel_outliers", "uint32")?;
    // Absent in files written before joint-space metrics existed: null there.
    let appended = |name: &str| c.appended_primitive::<Float64Type>(name, "float64");
    let (joint_jerk, joint_sparc) = (appended("joint_jerk_rms")?, appended("joint_sparc")?);
    let (joint_idle, joint_path) = (appended("joint_idle_fraction")?, appended("joint_path_length_rad")?);
    let value = |column: Option<&PrimitiveArray<Float64Type>>, row: usize| {
        column.filter(|c| c.is_valid(row)).map(|c| c.value(row))
    };
    (0..batch.num_rows())
        .map(|row| {
            Ok(EpisodeRecord {
                id: EpisodeId::new(id.value(row))?,
                system: system.value(row).parse()?,
                task: task.value(row).to_owned(),
                operator: opt_string(operator, row),
                source_sha256: sha.value(row).to_owned(),
                source_name: source_name.value(row).to_owned(),
                fps: fps.value(row),
                frame_count: frame_count.value(row),
                duration_s: duration.value(row),
                arms: arms.value(row),
                valid: valid.value(row),
                invalid_reason: opt_string(invalid_reason, row),
                success: success.is_valid(row).then(|| success.value(row)),
                joint_names: c.strings_at("joint_names", row)?,
                force_sensors: c.strings_at("force_sensors", row)?,
                media_streams: c
                    .strings_at("media_streams", row)?
                    .into_iter()
                    .map(StreamName::new)
                    .collect::<Result<_>>()?,
                quality: lost.is_valid(row).then(|| EpisodeQuality {
                    lost_fraction: lost.value(row),
                    interpolated_fraction: interpolated.value(row),
                    longest_gap_s: gap.value(row),
                    speed_outliers: speed_outliers.value(row),
                    hampel_outliers: hampel_outliers.value(row),
                    jerk_rms: jerk.value(row),
                    sparc: sparc.value(row),
                    idle_fraction: idle.value(row),
                    gripper_noise_mm: gripper_noise.value(row),
                    path_length_m: path_length.value(row),
                }),
                joint_quality: value(joint_jerk, row).map(|jerk_rms| JointQuality {
                    jerk_rms,
                    sparc: value(joint_sparc, row).unwrap_or(f64::NAN),
                    idle_fraction: value(joint_idle, row).unwrap_or(f64::NAN),
                    path_length_rad: value(joint_path, row).unwrap_or(f64::NAN),
                }),
                robot_type: c
                    .batch
                    .column_by_name("robot_type")
                    .map(|_| c.strings("robot_type"))
                    .transpose()?
                    .and_then(|types| opt_string(types, row)),
                recorded_state_names: c.appended_strings_at("recorded_state_names", row)?,
                recorded_action_names: c.appended_strings_at("recorded_action_names", row)?,
                tags: Vec::new(),
            })
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// frames

/// The columns of `frames` holding `rows`; per-arm values are lists with one entry per arm.
pub(crate) fn frames_columns(rows: &[FrameRecord]) -> Result<TableColumns> {
    // Arms recorded in joint space only have empty pose lists; a frame has poses for all of
    // its arms or for none.
    if let Some(row) = rows.iter().find(|r| {
        let posed = r.arms.iter().filter(|a| a.base_from_ee.is_some()).count();
        posed != 0 && posed != r.arms.len()
    }) {
        return Err(StoreError::invalid(
            "position",
            "a pose for every arm of a frame or for none",
            format!(
                "episode {} frame {}: some arms without a pose",
                row.episode, row.index.0
            ),
        ));
    }
    let pose_counts = || {
        rows.iter()
            .map(|r| r.arms.iter().filter(|a| a.base_from_ee.is_some()).count())
    };
    let arm_counts = || rows.iter().map(|r| r.arms.len());
    let positions = Float64Array::from_iter_values(
        rows.iter()
            .flat_map(|r| r.arms.iter().filter_map(ArmState::position).flatten()),
    );
    let quaternions = Float64Array::from_iter_values(
        rows.iter()
            .flat_map(|r| r.arms.iter().filter_map(ArmState::quaternion_xyzw).flatten()),
    );
    let grippers = Float32Array::from_iter_values(rows.iter().flat_map(|r| r.arms.iter().map(|a| a.gripper_width)));
    let tracking = UInt8Array::from_iter_values(rows.iter().flat_map(|r| r.arms.iter().map(|a| a.tracking.code())));
    let joints = Float32Array::from_iter_values(rows.iter().flat_map(|r| r.joint_positions.iter().flatten().copied()));
    let joint_nulls = NullBuffer::from(rows.iter().map(|r| r.joint_positions.is_some()).collect::<Vec<_>>());
    let forces = Float32Array::from_iter_values(
        rows.iter()
            .flat_map(|r| r.force_fields.iter().flat_map(|f| f.values().iter().copied())),
    );
    let wrenches = Float32Array::from_iter_values(rows.iter().flat_map(|r| r.wrench.iter().flatten().copied()));

    let mut c = TableColumns::default();
    c.push(
        "episode_id",
        false,
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.episode.as_str()))),
    );
    c.push(
        "frame_index",
        false,
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.index.0))),
    );
    c.push(
        "timestamp_s",
        false,
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.timestamp_s))),
    );
    c.push(
        "position",
        false,
        list(pose_counts(), fixed(3, Arc::new(positions))?, None)?,
    );
    c.push(
        "orientation_xyzw",
        false,
        list(pose_counts(), fixed(4, Arc::new(quaternions))?, None)?,
    );
    c.push("gripper_width", false, list(arm_counts(), Arc::new(grippers), None)?);
    c.push("tracking", false, list(arm_counts(), Arc::new(tracking), None)?);
    c.push(
        "joint_positions",
        true,
        list(
            rows.iter().map(|r| r.joint_positions.as_ref().map_or(0, Vec::len)),
            Arc::new(joints),
            Some(joint_nulls),
        )?,
    );
    c.push(
        "force_fields",
        false,
        list(
            rows.iter().map(|r| r.force_fields.len()),
            fixed(FORCE_FIELD_LEN, Arc::new(forces))?,
            None,
        )?,
    );
    // Per arm where recorded (F/T sensor or robot estimate): fx, fy, fz (N), tx, ty, tz (N m).
    c.push(
        "wrench",
        false,
        list(rows.iter().map(|r| r.wrench.len()), fixed(6, Arc::new(wrenches))?, None)?,
    );
    // Appended with FORMAT_VERSION 5: the source's vectors as recorded, where it has them.
    c.push(
        "recorded_state",
        true,
        opt_f64_lists(rows.iter().map(|r| r.recorded_state.as_ref()))?,
    );
    c.push(
        "recorded_action",
        true,
        opt_f64_lists(rows.iter().map(|r| r.recorded_action.as_ref()))?,
    );
    Ok(c)
}

/// Converts frame rows into a batch of the `frames` schema.
pub fn frames_to_batch(rows: &[FrameRecord]) -> Result<RecordBatch> {
    frames_columns(rows)?.into_batch()
}

/// The columns of `frames` that hold arm states.
pub const ARM_COLUMNS: [&str; 4] = ["position", "orientation_xyzw", "gripper_width", "tracking"];

/// Parses the arm columns ([`ARM_COLUMNS`]) of a `frames` batch, possibly projected to
/// just those: one `Vec<ArmState>` per row.
pub fn arms_from_batch(batch: &RecordBatch) -> Result<Vec<Vec<ArmState>>> {
    let c = Columns { table: "frames", batch };
    let (position, positions) = c.list_of_fixed::<Float64Type>("position", "list<float64[3]>")?;
    let (orientation, quaternions) = c.list_of_fixed::<Float64Type>("orientation_xyzw", "list<float64[4]>")?;
    let (gripper, grippers) = c.list_of::<Float32Type>("gripper_width", "list<float32>")?;
    let (tracking, codes) = c.list_of::<UInt8Type>("tracking", "list<uint8>")?;
    let mut out = Vec::with_capacity(batch.num_rows());
    for row in 0..batch.num_rows() {
        let poses = c.span(position, "position", row)?;
        let orientations = c.span(orientation, "orientation_xyzw", row)?;
        let widths = c.span(gripper, "gripper_width", row)?;
        let states = c.span(tracking, "tracking", row)?;
        let widths = grippers
            .get(widths)
            .ok_or_else(|| c.bad("gripper_width", "list offsets within the values"))?;
        if poses.is_empty() && !widths.is_empty() {
            // Recorded in joint space only.
            out.push(
                widths
                    .iter()
                    .map(|&w| ArmState::without_pose(w))
                    .collect::<Result<Vec<_>>>()?,
            );
            continue;
        }
        if poses.len() != widths.len() || orientations.len() != widths.len() || states.len() != widths.len() {
            return Err(StoreError::BadColumn {
                table: "frames".into(),
                column: "position".into(),
                expected: format!(
                    "{} poses (one per gripper_width) or none, row {row} has {}",
                    widths.len(),
                    poses.len()
                ),
            });
        }
        let mut arms = Vec::with_capacity(widths.len());
        for (k, ((pose, quat), state)) in poses.zip(orientations).zip(states).enumerate() {
            let pos = chunk::<3, f64>(positions, pose, || c.bad("position", "3 values per pose"))?;
            let quat = chunk::<4, f64>(quaternions, quat, || c.bad("orientation_xyzw", "4 values per pose"))?;
            let code = codes
                .get(state)
                .ok_or_else(|| c.bad("tracking", "list offsets within the values"))?;
            let width = widths.get(k).copied().unwrap_or_default();
            arms.push(ArmState::from_parts(
                pos,
                quat,
                width,
                TrackingState::from_code(*code)?,
            )?);
        }
        out.push(arms);
    }
    Ok(out)
}

/// Parses the `joint_positions` column of a `frames` batch, possibly projected to just it.
pub fn joints_from_batch(batch: &RecordBatch) -> Result<Vec<Option<Vec<f32>>>> {
    let c = Columns { table: "frames", batch };
    let (joints, values) = c.list_of::<Float32Type>("joint_positions", "list<float32>")?;
    (0..batch.num_rows())
        .map(|row| {
            if !joints.is_valid(row) {
                return Ok(None);
            }
            let range = c.span(joints, "joint_positions", row)?;
            values
                .get(range)
                .map(|v| Some(v.to_vec()))
                .ok_or_else(|| c.bad("joint_positions", "list offsets within the values"))
        })
        .collect()
}

/// Parses a batch of the `frames` schema into rows.
pub fn frames_from_batch(batch: &RecordBatch) -> Result<Vec<FrameRecord>> {
    let c = Columns { table: "frames", batch };
    let episode = c.strings("episode_id")?;
    let index = c.primitive::<UInt32Type>("frame_index", "uint32")?;
    let timestamp = c.primitive::<Float64Type>("timestamp_s", "float64")?;
    let arms = arms_from_batch(batch)?;
    let joints = joints_from_batch(batch)?;
    let (forces, force_values) = c.list_of_fixed::<Float32Type>("force_fields", "list<float32[2100]>")?;
    let (wrench, wrench_values) = c.list_of_fixed::<Float32Type>("wrench", "list<float32[6]>")?;
    let states = c.appended_f64_lists("recorded_state")?;
    let actions = c.appended_f64_lists("recorded_action")?;
    let mut out = Vec::with_capacity(batch.num_rows());
    for (row, (((arms, joint_positions), recorded_state), recorded_action)) in
        arms.into_iter().zip(joints).zip(states).zip(actions).enumerate()
    {
        let force_fields = c
            .span(forces, "force_fields", row)?
            .map(|f| {
                let values = force_values
                    .get(f * FORCE_FIELD_LEN..(f + 1) * FORCE_FIELD_LEN)
                    .ok_or_else(|| c.bad("force_fields", "2100 values per field"))?;
                ForceField::new(values.to_vec())
            })
            .collect::<Result<Vec<_>>>()?;
        let wrench = c
            .span(wrench, "wrench", row)?
            .map(|w| chunk::<6, f32>(wrench_values, w, || c.bad("wrench", "6 values per wrench")))
            .collect::<Result<Vec<_>>>()?;
        out.push(FrameRecord {
            episode: EpisodeId::new(episode.value(row))?,
            index: FrameIndex(index.value(row)),
            timestamp_s: timestamp.value(row),
            arms,
            joint_positions,
            force_fields,
            wrench,
            recorded_state,
            recorded_action,
        });
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// media

/// The columns of a `media.<stream>` table holding `rows`.
pub(crate) fn media_columns(rows: &[MediaRecord]) -> TableColumns {
    let mut c = TableColumns::default();
    let u32s = |f: fn(&MediaRecord) -> u32| -> ArrayRef { Arc::new(UInt32Array::from_iter_values(rows.iter().map(f))) };
    c.push(
        "episode_id",
        false,
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.episode.as_str()))),
    );
    c.push("frame_index", false, u32s(|r| r.index.0));
    c.push(
        "timestamp_s",
        false,
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.timestamp_s))),
    );
    c.push(
        "encoding",
        true,
        Arc::new(StringArray::from_iter(rows.iter().map(|r| r.encoding.as_deref()))),
    );
    c.push(
        "original",
        true,
        Arc::new(BinaryArray::from_iter(rows.iter().map(|r| r.original.as_deref()))),
    );
    c.push("source_height", false, u32s(|r| r.source_height));
    c.push("source_width", false, u32s(|r| r.source_width));
    c.push("height", false, u32s(|r| r.image.height));
    c.push("width", false, u32s(|r| r.image.width));
    // Sized up front: grown by doubling, the copies were 2 % of an ingest's CPU time.
    let bytes = rows.iter().map(|r| r.image.pixels.len()).sum();
    let mut pixels = arrow::array::BinaryBuilder::with_capacity(rows.len(), bytes);
    for r in rows {
        pixels.append_value(&r.image.pixels);
    }
    c.push("pixels", false, Arc::new(pixels.finish()));
    c
}

/// Converts media rows into a batch of the media schema.
pub fn media_to_batch(rows: &[MediaRecord]) -> Result<RecordBatch> {
    media_columns(rows).into_batch()
}

/// Parses a batch of the media schema into rows.
pub fn media_from_batch(batch: &RecordBatch) -> Result<Vec<MediaRecord>> {
    let c = Columns { table: "media", batch };
    let episode = c.strings("episode_id")?;
    let index = c.primitive::<UInt32Type>("frame_index", "uint32")?;
    let timestamp = c.primitive::<Float64Type>("timestamp_s", "float64")?;
    let encoding = c.strings("encoding")?;
    let original = c.binary("original")?;
    let source_height = c.primitive::<UInt32Type>("source_height", "uint32")?;
    let source_width = c.primitive::<UInt32Type>("source_width", "uint32")?;
    let height = c.primitive::<UInt32Type>("height", "uint32")?;
    let width = c.primitive::<UInt32Type>("width", "uint32")?;
    let pixels = c.binary("pixels")?;
    (0..batch.num_rows())
        .map(|row| {
            Ok(MediaRecord {
                episode: EpisodeId::new(episode.value(row))?,
                index: FrameIndex(index.value(row)),
                timestamp_s: timestamp.value(row),
                encoding: opt_string(encoding, row),
                original: original.is_valid(row).then(|| original.value(row).to_vec()),
                source_height: source_height.value(row),
                source_width: source_width.value(row),
                image: RgbImage::new(height.value(row), width.value(row), pixels.value(row).to_vec())?,
            })
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// video.<stream>

/// One row of a `video.<stream>` table: one compressed sample of an episode's recorded video
/// stream, as the recorder wrote it (the MP4 sample's bytes and times, the track's sample
/// entry), so that an export re-muxes the recording without re-encoding it.
#[derive(Clone, PartialEq, Eq)]
pub struct VideoSampleRecord {
    /// The episode.
    pub episode: EpisodeId,
    /// Position in decode order within the episode's run, from 0.
    pub sample_index: u32,
    /// The episode frame this sample shows; `None` for a sample outside the episode that
    /// decoding its frames needs (from the keyframe before its first frame).
    pub frame_index: Option<FrameIndex>,
    /// Decode time in the source track's timescale.
    pub dts: i64,
    /// Presentation time in the source track's timescale.
    pub pts: i64,
    /// Duration in the source track's timescale.
    pub duration: u32,
    /// A sync sample (decodable on its own).
    pub keyframe: bool,
    /// Ticks a second of the source track.
    pub timescale: u32,
    /// The source track's sample entry box (`av01` + `av1C`, `avc1` + `avcC`, ...), as written.
    pub sample_entry: Arc<[u8]>,
    /// The sample's bytes.
    pub data: Vec<u8>,
}

impl std::fmt::Debug for VideoSampleRecord {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoSampleRecord")
            .field("episode", &self.episode)
            .field("sample_index", &self.sample_index)
            .field("frame_index", &self.frame_index)
            .field("dts", &self.dts)
            .field("pts", &self.pts)
            .field("keyframe", &self.keyframe)
            .field("bytes", &self.data.len())
            .finish_non_exhaustive()
    }
}

pub(crate) fn video_columns(rows: &[VideoSampleRecord]) -> TableColumns {
    let mut c = TableColumns::default();
    let u32s =
        |f: fn(&VideoSampleRecord) -> u32| -> ArrayRef { Arc::new(UInt32Array::from_iter_values(rows.iter().map(f))) };
    let i64s =
        |f: fn(&VideoSampleRecord) -> i64| -> ArrayRef { Arc::new(Int64Array::from_iter_values(rows.iter().map(f))) };
    c.push(
        "episode_id",
        false,
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.episode.as_str()))),
    );
    c.push("sample_index", false, u32s(|r| r.sample_index));
    c.push(
        "frame_index",
        true,
        Arc::new(UInt32Array::from_iter(rows.iter().map(|r| r.frame_index.map(|k| k.0)))),
    );
    c.push("dts", false, i64s(|r| r.dts));
    c.push("pts", false, i64s(|r| r.pts));
    c.push("duration", false, u32s(|r| r.duration));
    c.push(
        "keyframe",
        false,
        Arc::new(BooleanArray::from_iter(rows.iter().map(|r| Some(r.keyframe)))),
    );
    c.push("timescale", false, u32s(|r| r.timescale));
    c.push(
        "sample_entry",
        false,
        Arc::new(BinaryArray::from_iter_values(rows.iter().map(|r| &*r.sample_entry))),
    );
    c.push(
        "data",
        false,
        Arc::new(BinaryArray::from_iter_values(rows.iter().map(|r| r.data.as_slice()))),
    );
    c
}

/// Converts video sample rows into a batch of the `video.<stream>` schema.
pub fn video_to_batch(rows: &[VideoSampleRecord]) -> Result<RecordBatch> {
    video_columns(rows).into_batch()
}

/// Parses a batch of the `video.<stream>` schema into rows (one sample entry shared by the
/// rows that repeat it).
pub fn video_from_batch(batch: &RecordBatch) -> Result<Vec<VideoSampleRecord>> {
    let c = Columns { table: "video", batch };
    let episode = c.strings("episode_id")?;
    let sample_index = c.primitive::<UInt32Type>("sample_index", "uint32")?;
    let frame_index = c.primitive::<UInt32Type>("frame_index", "uint32")?;
    let dts = c.primitive::<Int64Type>("dts", "int64")?;
    let pts = c.primitive::<Int64Type>("pts", "int64")?;
    let duration = c.primitive::<UInt32Type>("duration", "uint32")?;
    let keyframe = c.booleans("keyframe")?;
    let timescale = c.primitive::<UInt32Type>("timescale", "uint32")?;
    let sample_entry = c.binary("sample_entry")?;
    let data = c.binary("data")?;
    let mut entry: Option<Arc<[u8]>> = None;
    (0..batch.num_rows())
        .map(|row| {
            let bytes = sample_entry.value(row);
            let shared = match &entry {
                Some(e) if **e == *bytes => e.clone(),
                _ => {
                    let e: Arc<[u8]> = bytes.into();
                    entry = Some(e.clone());
                    e
                }
            };
            Ok(VideoSampleRecord {
                episode: EpisodeId::new(episode.value(row))?,
                sample_index: sample_index.value(row),
                frame_index: frame_index.is_valid(row).then(|| FrameIndex(frame_index.value(row))),
                dts: dts.value(row),
                pts: pts.value(row),
                duration: duration.value(row),
                keyframe: keyframe.value(row),
                timescale: timescale.value(row),
                sample_entry: shared,
                data: data.value(row).to_vec(),
            })
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// scores and embeddings

/// One episode's feasibility scores by one checkpoint (rows of the `scores` table):
/// `scores[frame][k]` is the score of frame `frame`'s recorded action against the observation
/// `offsets[k]` frames away (NaN where that frame is outside the episode).
#[derive(Debug, Clone, Copy)]
pub struct EpisodeScores<'a> {
    /// The episode.
    pub episode: &'a EpisodeId,
    /// Observation offsets in frames, the same for every frame.
    pub offsets: &'a [i32],
    /// Per frame from 0, one score per offset.
    pub scores: &'a [Vec<f32>],
    /// The checkpoint that scored them.
    pub checkpoint: &'a str,
}

fn scores_columns(rows: &[EpisodeScores<'_>]) -> TableColumns {
    let mut c = TableColumns::default();
    // Collected first: `StringArray::from_iter_values` needs an iterator that knows its
    // length, which a flat map does not.
    let repeat = |value: for<'b> fn(&'b EpisodeScores<'b>) -> &'b str| -> ArrayRef {
        let values: Vec<&str> = rows
            .iter()
            .flat_map(|r| std::iter::repeat_n(value(r), r.scores.len()))
            .collect();
        Arc::new(StringArray::from(values))
    };
    c.push("episode_id", false, repeat(|r| r.episode.as_str()));
    c.push(
        "frame_index",
        false,
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().flat_map(|r| (0..r.scores.len()).map(|f| f as u32)),
        )),
    );
    c.push(
        "observation_offsets",
        false,
        Arc::new(ListArray::from_iter_primitive::<Int32Type, _, _>(rows.iter().flat_map(
            |r| {
                std::iter::repeat_n(
                    Some(r.offsets.iter().map(|&o| Some(o)).collect::<Vec<_>>()),
                    r.scores.len(),
                )
            },
        ))),
    );
    c.push(
        "scores",
        false,
        Arc::new(ListArray::from_iter_primitive::<Float32Type, _, _>(
            rows.iter().flat_map(|r| {
                r.scores
                    .iter()
                    .map(|frame| Some(frame.iter().map(|&s| Some(s)).collect::<Vec<_>>()))
            }),
        )),
    );
    c.push("checkpoint", false, repeat(|r| r.checkpoint));
    c
}

/// Converts episodes' scores into a batch of the `scores` schema.
pub fn scores_to_batch(rows: &[EpisodeScores<'_>]) -> Result<RecordBatch> {
    scores_columns(rows).into_batch()
}

/// One episode's frozen-encoder embeddings of one stream (rows of an
/// `embeddings.<stream>.<encoder>` table): `values` holds the same number of values for each
/// of `frames`, in their order.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeEmbeddings<'a> {
    /// The episode.
    pub episode: &'a EpisodeId,
    /// The frames embedded.
    pub frames: &'a [FrameIndex],
    /// Their embeddings, frame-major.
    pub values: &'a [f32],
}

fn embeddings_columns(rows: &[EpisodeEmbeddings<'_>]) -> Result<TableColumns> {
    let mut c = TableColumns::default();
    let mut lists: Vec<Option<Vec<Option<f32>>>> = Vec::new();
    for r in rows {
        let frames = r.frames.len();
        if frames == 0 {
            continue;
        }
        if r.values.len() % frames != 0 {
            return Err(StoreError::invalid(
                "embedding values",
                format!("the same number for each of the {frames} frames of {}", r.episode),
                r.values.len().to_string(),
            ));
        }
        let width = r.values.len() / frames;
        lists.extend(
            r.values
                .chunks_exact(width.max(1))
                .map(|v| Some(v.iter().map(|x| Some(*x)).collect())),
        );
        if width == 0 {
            lists.extend(std::iter::repeat_n(Some(Vec::new()), frames));
        }
    }
    let episodes: Vec<&str> = rows
        .iter()
        .flat_map(|r| std::iter::repeat_n(r.episode.as_str(), r.frames.len()))
        .collect();
    c.push("episode_id", false, Arc::new(StringArray::from(episodes)));
    c.push(
        "frame_index",
        false,
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().flat_map(|r| r.frames.iter().map(|f| f.0)),
        )),
    );
    c.push(
        "embedding",
        false,
        Arc::new(ListArray::from_iter_primitive::<Float32Type, _, _>(lists)),
    );
    Ok(c)
}

/// Converts episodes' embeddings into a batch of the embeddings schema.
pub fn embeddings_to_batch(rows: &[EpisodeEmbeddings<'_>]) -> Result<RecordBatch> {
    embeddings_columns(rows)?.into_batch()
}

/// The `scores` schema: the fields of [`scores_to_batch`]'s columns.
pub(crate) fn scores_schema() -> SchemaRef {
    scores_columns(&[]).schema()
}

/// The embeddings schema: the fields of [`embeddings_to_batch`]'s columns.
pub(crate) fn embeddings_schema() -> crate::error::Result<SchemaRef> {
    embeddings_columns(&[]).map(|c| c.schema())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn episode(name: &str) -> EpisodeId {
        EpisodeId::new(name).unwrap_or_else(|_| unreachable!("valid literal"))
    }

    fn frame(k: u32, arms: usize, with_joints: bool, sensors: usize) -> Result<FrameRecord> {
        let arms = (0..arms)
            .map(|a| {
                let angle = 0.1 * f64::from(k) + a as f64;
                let half = angle / 2.0;
                ArmState::from_parts(
                    [0.1 * f64::from(k), -0.2 * a as f64, 0.3],
                    [0.0, 0.0, half.sin(), half.cos()],
                    0.05,
                    if k.is_multiple_of(3) {
                        TrackingState::Interpolated
                    } else {
                        TrackingState::Ok
                    },
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(FrameRecord {
            episode: episode("ep-1"),
            index: FrameIndex(k),
            timestamp_s: f64::from(k) / 30.0,
            arms,
            joint_positions: with_joints.then(|| vec![0.5; 7]),
            force_fields: (0..sensors)
                .map(|s| ForceField::new(vec![s as f32 + 0.25; FORCE_FIELD_LEN]))
                .collect::<Result<_>>()?,
            wrench: if with_joints {
                vec![[1.0, 2.0, 3.0, 0.1, 0.2, 0.3]; 2]
            } else {
                vec![]
            },
            // f32 values recorded by LeRobot survive the f64 column exactly; 0.1 does too.
            recorded_state: with_joints.then(|| vec![f64::from(0.3f32), 0.1, -1e-300]),
            recorded_action: k.is_multiple_of(2).then(|| vec![f64::from(k); 2]),
        })
    }

    #[test]
    fn frames_round_trip_single_and_dual_arm() -> Result<()> {
        let rows = vec![frame(0, 1, false, 2)?, frame(1, 2, true, 0)?, frame(2, 2, false, 4)?];
        let batch = frames_to_batch(&rows)?;
        assert_eq!(batch.num_rows(), 3);
        assert_eq!(frames_from_batch(&batch)?, rows);
        Ok(())
    }

    #[test]
    fn quaternion_far_from_unit_is_rejected_with_field_name() {
        let err = ArmState::from_parts([0.0; 3], [0.0, 0.0, 0.0, 1.2], 0.0, TrackingState::Ok);
        let message = err.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(message.contains("orientation_xyzw"), "{message}");
        assert!(message.contains("norm 1.2"), "{message}");
    }

    #[test]
    fn nan_position_and_short_force_field_are_rejected() {
        assert!(matches!(
            ArmState::from_parts([f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], 0.0, TrackingState::Ok),
            Err(StoreError::InvalidValue { field: "position", .. })
        ));
        assert!(matches!(
            ForceField::new(vec![0.0; 10]),
            Err(StoreError::InvalidValue {
                field: "force_fields",
                ..
            })
        ));
        assert!(matches!(
            RgbImage::new(2, 2, vec![0; 11]),
            Err(StoreError::InvalidValue { field: "pixels", .. })
        ));
    }

    #[test]
    fn episodes_and_media_round_trip() -> Result<()> {
        let episodes = vec![EpisodeRecord {
            id: episode("ep-1"),
            system: CollectionSystem::SlamUmi,
            task: "vase wiping".into(),
            operator: None,
            source_sha256: "ab".repeat(32),
            source_name: "dataset.zarr.zip".into(),
            fps: 59.94,
            frame_count: 3,
            duration_s: 0.05,
            arms: 2,
            valid: false,
            invalid_reason: Some("gap of 1.2 s".into()),
            success: Some(true),
            joint_names: vec![],
            force_sensors: vec!["left".into()],
            media_streams: vec![StreamName::new("camera0_rgb")?],
            quality: Some(EpisodeQuality {
                jerk_rms: 1.5,
                speed_outliers: 3,
                ..Default::default()
            }),
            joint_quality: Some(JointQuality {
                jerk_rms: 2.5,
                sparc: -1.75,
                idle_fraction: 0.25,
                path_length_rad: 3.0,
            }),
            robot_type: Some("xense_flare".into()),
            recorded_state_names: Some(vec!["tcp.x".into(), "gripper.pos".into()]),
            recorded_action_names: None,
            tags: Vec::new(),
        }];
        assert_eq!(episodes_from_batch(&episodes_to_batch(&episodes)?)?, episodes);

        let media = vec![MediaRecord {
            episode: episode("ep-1"),
            index: FrameIndex(0),
            timestamp_s: 0.0,
            encoding: Some("png".into()),
            original: Some(vec![1, 2, 3]),
            source_height: 480,
            source_width: 640,
            image: RgbImage::new(2, 1, vec![9; 6])?,
        }];
        assert_eq!(media_from_batch(&media_to_batch(&media)?)?, media);
        Ok(())
    }

    proptest! {
        #[test]
        fn arm_pose_round_trips_through_arrow(
            x in -2.0f64..2.0, y in -2.0f64..2.0, z in -2.0f64..2.0,
            qx in -1.0f64..1.0, qy in -1.0f64..1.0, qz in -1.0f64..1.0, qw in -1.0f64..1.0,
            width in 0.0f32..0.12,
        ) {
            let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
            prop_assume!(norm > 1e-3);
            let q = [qx / norm, qy / norm, qz / norm, qw / norm];
            let arm = ArmState::from_parts([x, y, z], q, width, TrackingState::Lost).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let row = FrameRecord {
                episode: episode("p"),
                index: FrameIndex(7),
                timestamp_s: 0.25,
                arms: vec![arm.clone()],
                joint_positions: None,
                force_fields: vec![],
                wrench: vec![],
                recorded_state: None,
                recorded_action: None,
            };
            let back = frames_to_batch(std::slice::from_ref(&row)).and_then(|b| frames_from_batch(&b)).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(back.len(), 1);
            let (got, want) = (back[0].arms[0].base_from_ee.unwrap(), arm.base_from_ee.unwrap());
            prop_assert!(got.rotation.angle_to(&want.rotation).abs() < 1e-9);
            prop_assert_eq!(back[0].arms[0].position(), Some([x, y, z]));
        }
    }

    #[test]
    fn arms_recorded_in_joint_space_round_trip_without_invented_poses() -> Result<()> {
        let rows: Vec<FrameRecord> = (0..3)
            .map(|k| FrameRecord {
                episode: episode("bi"),
                index: FrameIndex(k),
                timestamp_s: f64::from(k) / 30.0,
                arms: vec![
                    ArmState::without_pose(0.01).unwrap(),
                    ArmState::without_pose(0.02 * k as f32).unwrap(),
                ],
                joint_positions: Some((0..12).map(|j| j as f32 * 0.1).collect()),
                force_fields: vec![],
                wrench: vec![],
                recorded_state: None,
                recorded_action: None,
            })
            .collect();
        let batch = frames_to_batch(&rows)?;
        let position = batch.column_by_name("position").unwrap();
        assert_eq!(position.as_any().downcast_ref::<ListArray>().unwrap().value(0).len(), 0);
        assert_eq!(frames_from_batch(&batch)?, rows);
        // A frame with a pose for one arm and not the other is refused.
        let mut mixed = rows[0].clone();
        mixed.arms[0] = ArmState::new(Isometry3::identity(), 0.01, TrackingState::Ok)?;
        let err = frames_to_batch(&[mixed]).unwrap_err().to_string();
        assert!(err.contains("a pose for every arm of a frame or for none"), "{err}");
        Ok(())
    }

    #[test]
    fn scores_and_embeddings_rows_become_their_tables() {
        let (a, b) = (episode("ep-a"), episode("ep-b"));
        let scores = [vec![0.5, f32::NAN], vec![0.25, 0.75]];
        let batch = scores_to_batch(&[
            EpisodeScores {
                episode: &a,
                offsets: &[0, 3],
                scores: &scores,
                checkpoint: "step-1",
            },
            EpisodeScores {
                episode: &b,
                offsets: &[0, 3],
                scores: &scores[..1],
                checkpoint: "step-1",
            },
        ])
        .unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!(batch.schema(), scores_schema());
        assert_eq!(batch.num_rows(), 3);
        let frames = batch.column(1).as_primitive::<UInt32Type>().values().to_vec();
        assert_eq!(frames, vec![0, 1, 0]);
        let row = |k: usize| {
            batch
                .column(3)
                .as_list::<i32>()
                .value(k)
                .as_primitive::<Float32Type>()
                .values()
                .to_vec()
        };
        assert_eq!(row(1), vec![0.25, 0.75]);
        assert!(row(2)[1].is_nan());

        let frames = [FrameIndex(4), FrameIndex(9)];
        let batch = embeddings_to_batch(&[EpisodeEmbeddings {
            episode: &a,
            frames: &frames,
            values: &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        }])
        .unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!(Ok(batch.schema()), embeddings_schema().map_err(|e| e.to_string()));
        let embedding = batch.column(2).as_list::<i32>().value(1);
        assert_eq!(
            embedding.as_primitive::<Float32Type>().values().to_vec(),
            vec![4.0, 5.0, 6.0]
        );
        let error = embeddings_to_batch(&[EpisodeEmbeddings {
            episode: &a,
            frames: &frames,
            values: &[1.0; 5],
        }])
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(error.contains("ep-a") && error.contains('5'), "{error}");
    }
}
