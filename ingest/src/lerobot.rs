//! TacUMI recordings: LeRobotDataset v3.0 (and v2.1) folders as the TouchGuide LeRobot fork
//! writes them. Every feature's shape is read from meta/info.json; AV1 videos (LeRobot's
//! default) are decoded in process, other codecs through FFmpeg where it is installed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde_json::Value as Json;
use touchline_store::arrow::array::RecordBatch;
use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FORCE_FIELD_LEN, ForceField, FrameIndex, FrameRecord,
    MediaRecord, RgbImage, StreamName, TrackingState, VideoSampleRecord,
};
use touchline_transforms::{Rig, SerialChain, check_monotonic, rotation_from_rot6d};
use touchline_video::{DecodeOptions, Resizer, VideoFile};

use crate::arrow_util::{
    column, column_names, f64_values, flat_row, i64_values, image_bytes, read_parquet, string_lists, string_values,
};
use crate::config::{IngestConfig, StateFrame};
use crate::error::{IngestError, Result};
use crate::media::{decode_encoded, training_copy};
use crate::report::{IngestReport, Progress};
use crate::sink::{EpisodeSink, SourceInfo, files_under};

/// The LeRobot dataset layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    /// v2.1: one Parquet file and one video per episode.
    V21,
    /// v3.0: chunked files holding many episodes.
    V30,
}

/// LeRobot's key of the recorded action.
const ACTION_KEY: &str = "action";

/// One feature of meta/info.json.
#[derive(Debug, Clone)]
pub struct Feature {
    /// Its key (`observation.state`, ...).
    pub key: String,
    /// Its dtype (`float32`, `video`, `image`, ...).
    pub dtype: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Names of its dimensions, where given.
    pub names: Vec<String>,
    /// The feature's JSON as written.
    pub info: Json,
}

impl Feature {
    fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Its names where there is one per value (LeRobot lets `names` be null or per axis).
    fn names_or_empty(&self) -> Vec<String> {
        if self.names.len() == self.len() {
            self.names.clone()
        } else {
            Vec::new()
        }
    }

    /// (height, width) of an image feature whether stored as (H, W, C) or (C, H, W).
    fn image_size(&self) -> Option<(u32, u32)> {
        if let (Some(h), Some(w)) = (
            self.info.get("video.height").and_then(Json::as_u64),
            self.info.get("video.width").and_then(Json::as_u64),
        ) {
            return Some((h as u32, w as u32));
        }
        let position = |name: &str| self.names.iter().position(|n| n == name);
        match (position("height"), position("width")) {
            (Some(h), Some(w)) => Some((*self.shape.get(h)? as u32, *self.shape.get(w)? as u32)),
            _ => match self.shape.as_slice() {
                [3, h, w] => Some((*h as u32, *w as u32)),
                [h, w, _] => Some((*h as u32, *w as u32)),
                _ => None,
            },
        }
    }
}

/// meta/info.json.
#[derive(Debug, Clone)]
pub struct Info {
    /// The layout.
    pub version: Version,
    /// Frames per second.
    pub fps: f64,
    /// `robot_type` (the fork's `tacumi`, `bi_arx5`, ...).
    pub robot_type: String,
    /// Path template of the data files.
    pub data_path: String,
    /// Path template of the video files.
    pub video_path: Option<String>,
    /// Episodes the dataset says it holds.
    pub total_episodes: u64,
    /// Every feature by key.
    pub features: BTreeMap<String, Feature>,
}

fn names_of(value: Option<&Json>) -> Vec<String> {
    match value {
        Some(Json::Array(items)) => items.iter().filter_map(|v| v.as_str().map(str::to_owned)).collect(),
        // Some datasets write {"motors": [...]}.
        Some(Json::Object(map)) => map.values().next().map(|v| names_of(Some(v))).unwrap_or_default(),
        _ => Vec::new(),
    }
}

/// Parses meta/info.json.
pub fn parse_info(path: &Path, text: &str) -> Result<Info> {
    let json: Json = serde_json::from_str(text).map_err(|e| IngestError::codec(path, "info.json", e))?;
    // Say what is there: `fps: -30` is not "missing".
    let field = |name: &str, expected: &str| {
        let got = json
            .get(name)
            .map_or_else(|| "nothing (missing)".to_owned(), ToString::to_string);
        IngestError::field(path, name, expected, got)
    };
    let version = match json.get("codebase_version").and_then(Json::as_str) {
        Some("v3.0") => Version::V30,
        Some("v2.1") | Some("v2.0") => Version::V21,
        Some(other) => return Err(IngestError::field(path, "codebase_version", "v3.0 or v2.1", other)),
        None => return Err(field("codebase_version", "v3.0 or v2.1")),
    };
    let fps = json
        .get("fps")
        .and_then(Json::as_f64)
        .filter(|f| f.is_finite() && *f > 0.0)
        .ok_or_else(|| field("fps", "a positive frame rate (Hz)"))?;
    let features_json = json
        .get("features")
        .and_then(Json::as_object)
        .ok_or_else(|| field("features", "an object"))?;
    let mut features = BTreeMap::new();
    for (key, f) in features_json {
        let dtype = f
            .get("dtype")
            .and_then(Json::as_str)
            .ok_or_else(|| field(&format!("features.{key}.dtype"), "a string"))?;
        let shape = f
            .get("shape")
            .and_then(Json::as_array)
            .map(|s| {
                s.iter()
                    .filter_map(Json::as_u64)
                    .map(|v| v as usize)
                    .collect::<Vec<_>>()
            })
            .ok_or_else(|| field(&format!("features.{key}.shape"), "a list of sizes"))?;
        features.insert(
            key.clone(),
            Feature {
                key: key.clone(),
                dtype: dtype.to_owned(),
                shape,
                names: names_of(f.get("names")),
                info: f.get("info").cloned().unwrap_or(Json::Null),
            },
        );
    }
    Ok(Info {
        version,
        fps,
        robot_type: json.get("robot_type").and_then(Json::as_str).unwrap_or("").to_owned(),
        data_path: json
            .get("data_path")
            .and_then(Json::as_str)
            .ok_or_else(|| field("data_path", "a path template"))?
            .to_owned(),
        video_path: json.get("video_path").and_then(Json::as_str).map(str::to_owned),
        total_episodes: json.get("total_episodes").and_then(Json::as_u64).unwrap_or(0),
        features,
    })
}

/// One episode of meta/episodes.
#[derive(Debug, Clone, Default)]
pub struct EpisodeMetaRow {
    /// `episode_index`.
    pub index: i64,
    /// Its task labels.
    pub tasks: Vec<String>,
    /// Its frames.
    pub length: usize,
    /// Chunk of its data file (v3.0).
    pub data_chunk: i64,
    /// Index of its data file within the chunk (v3.0).
    pub data_file: i64,
    /// Per video key: (chunk, file, from_timestamp).
    pub videos: BTreeMap<String, (i64, i64, f64)>,
}

fn fill(template: &str, values: &[(&str, String)]) -> String {
    let mut out = template.to_owned();
    for (key, value) in values {
        for pattern in [format!("{{{key}:03d}}"), format!("{{{key}:06d}}"), format!("{{{key}}}")] {
            if out.contains(&pattern) {
                let width = if pattern.contains(":03d") {
                    3
                } else if pattern.contains(":06d") {
                    6
                } else {
                    0
                };
                let replacement = match value.parse::<i64>() {
                    Ok(n) if width > 0 => format!("{n:0width$}"),
                    _ => value.clone(),
                };
                out = out.replace(&pattern, &replacement);
            }
        }
    }
    out
}

fn read_episodes_v30(root: &Path, info: &Info) -> Result<Vec<EpisodeMetaRow>> {
    let dir = root.join("meta/episodes");
    let files: Vec<PathBuf> = files_under(&dir)?
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
        .collect();
    if files.is_empty() {
        return Err(IngestError::Missing {
            path: dir,
            what: "episode metadata",
            expected: "chunk-*/file-*.parquet".into(),
            available: "none".into(),
        });
    }
    let video_keys: Vec<&String> = info
        .features
        .values()
        .filter(|f| f.dtype == "video")
        .map(|f| &f.key)
        .collect();
    let mut out = Vec::new();
    for file in files {
        for batch in read_parquet(&file)? {
            let ints = |name: &str| -> Result<Vec<i64>> { i64_values(&file, name, column(&file, &batch, name)?) };
            let index = ints("episode_index")?;
            let length = ints("length")?;
            let chunk = ints("data/chunk_index")?;
            let file_index = ints("data/file_index")?;
            let tasks = string_lists(&file, "tasks", column(&file, &batch, "tasks")?)?;
            let mut videos: Vec<BTreeMap<String, (i64, i64, f64)>> = vec![BTreeMap::new(); batch.num_rows()];
            for key in &video_keys {
                let c = ints(&format!("videos/{key}/chunk_index"))?;
                let f = ints(&format!("videos/{key}/file_index"))?;
                let from_name = format!("videos/{key}/from_timestamp");
                let from = f64_values(&file, &from_name, column(&file, &batch, &from_name)?)?;
                for (row, videos) in videos.iter_mut().enumerate() {
                    let at = (
                        cell(&file, "chunk_index", &c, row)?,
                        cell(&file, "file_index", &f, row)?,
                    );
                    videos.insert((*key).clone(), (at.0, at.1, cell(&file, &from_name, &from, row)?));
                }
            }
            for (row, videos) in videos.into_iter().enumerate() {
                let length = cell(&file, "length", &length, row)?;
                out.push(EpisodeMetaRow {
                    index: cell(&file, "episode_index", &index, row)?,
                    tasks: tasks.get(row).cloned().unwrap_or_default(),
                    length: usize::try_from(length)
                        .map_err(|_| IngestError::field(&file, "length", "a non-negative count", length.to_string()))?,
                    data_chunk: cell(&file, "data/chunk_index", &chunk, row)?,
                    data_file: cell(&file, "data/file_index", &file_index, row)?,
                    videos,
                });
            }
        }
    }
    out.sort_by_key(|e| e.index);
    Ok(out)
}

fn read_jsonl(path: &Path) -> Result<Vec<Json>> {
    let text = crate::sink::read_regular_text(path, crate::sink::METADATA_BYTES)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| IngestError::codec(path, format!("line {}", i + 1), e)))
        .collect()
}

fn read_episodes_v21(root: &Path, info: &Info, chunks_size: i64) -> Result<Vec<EpisodeMetaRow>> {
    let path = root.join("meta/episodes.jsonl");
    let mut out = Vec::new();
    for (line, json) in read_jsonl(&path)?.into_iter().enumerate() {
        let bad = |field: &str| IngestError::field(&path, format!("line {} {field}", line + 1), "present", "missing");
        let index = json
            .get("episode_index")
            .and_then(Json::as_i64)
            .ok_or_else(|| bad("episode_index"))?;
        let length = json.get("length").and_then(Json::as_u64).ok_or_else(|| bad("length"))? as usize;
        let tasks = json.get("tasks").map(|t| names_of(Some(t))).unwrap_or_default();
        let videos = info
            .features
            .values()
            .filter(|f| f.dtype == "video")
            .map(|f| (f.key.clone(), (index / chunks_size, index, 0.0)))
            .collect();
        out.push(EpisodeMetaRow {
            index,
            tasks,
            length,
            data_chunk: index / chunks_size,
            data_file: index,
            videos,
        });
    }
    out.sort_by_key(|e| e.index);
    Ok(out)
}

/// Task texts by task_index (only used where an episode's `tasks` list is empty).
fn read_tasks(root: &Path, version: Version) -> Result<BTreeMap<i64, String>> {
    let mut out = BTreeMap::new();
    match version {
        Version::V30 => {
            let path = root.join("meta/tasks.parquet");
            if !path.exists() {
                return Ok(out);
            }
            for batch in read_parquet(&path)? {
                let index = i64_values(&path, "task_index", column(&path, &batch, "task_index")?)?;
                // The task text is a column `task`, or pandas' index column.
                let text_column = batch
                    .column_by_name("task")
                    .or_else(|| batch.column_by_name("__index_level_0__"));
                let Some(text_column) = text_column else {
                    return Err(IngestError::Missing {
                        path,
                        what: "task text column",
                        expected: "task or __index_level_0__".into(),
                        available: column_names(&batch),
                    });
                };
                for (i, t) in index.into_iter().zip(string_values(&path, "task", text_column)?) {
                    out.insert(i, t);
                }
            }
        }
        Version::V21 => {
            let path = root.join("meta/tasks.jsonl");
            if path.exists() {
                for json in read_jsonl(&path)? {
                    if let (Some(i), Some(t)) = (
                        json.get("task_index").and_then(Json::as_i64),
                        json.get("task").and_then(Json::as_str),
                    ) {
                        out.insert(i, t.to_owned());
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Stream name of a LeRobot image key: `observation.images.left_tactile` -> `left_tactile`.
pub fn stream_name(key: &str) -> Result<StreamName> {
    let short = key
        .strip_prefix("observation.images.")
        .or_else(|| key.strip_prefix("observation."))
        .unwrap_or(key);
    let cleaned: String = short
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    Ok(StreamName::new(cleaned)?)
}

/// Where the pose of each arm sits in the state vector, from the feature's names.
#[derive(Debug, Clone)]
struct ArmLayout {
    position: [usize; 3],
    rot6d: [usize; 6],
    gripper: Option<usize>,
    /// `gripper.width_m` (metres, as touchline's export writes it) rather than the fork's
    /// `gripper.pos` (normalised by the full opening).
    gripper_in_metres: bool,
}

/// Where one arm's joints sit in a joint-space state vector (the fork's `bi_arx5`:
/// `left_joint_1.pos .. left_joint_6.pos, left_gripper.pos, right_...`).
#[derive(Debug, Clone)]
struct JointArm {
    /// Joint indices in joint order, and their names without `.pos`.
    joints: Vec<(usize, String)>,
    gripper: Option<usize>,
}

/// The kinematic chain of each joint-space arm from `[[ingest.robot_model]]` (one per arm, or
/// one for all), each checked to move as many joints as the arm recorded.
fn robot_chains(info_path: &Path, models: &[crate::config::RobotModel], arms: &[JointArm]) -> Result<Vec<SerialChain>> {
    if models.is_empty() {
        return Ok(Vec::new());
    }
    if models.len() != 1 && models.len() != arms.len() {
        return Err(IngestError::field(
            info_path,
            "ingest.robot_model",
            format!("one robot model, or one per arm ({} arms recorded)", arms.len()),
            format!("{} models", models.len()),
        ));
    }
    arms.iter()
        .enumerate()
        .map(|(a, arm)| {
            let model = models
                .get(a)
                .or(models.first())
                .ok_or_else(|| IngestError::field(info_path, "ingest.robot_model", "a robot model", "none"))?;
            let text = std::fs::read_to_string(&model.urdf).map_err(|e| IngestError::io(&model.urdf, e))?;
            let chain = SerialChain::from_urdf(&text, &model.base_link, &model.ee_link)
                .map_err(|e| IngestError::transform(&model.urdf, e))?;
            let moving = chain.joint_names().len();
            if moving != arm.joints.len() {
                return Err(IngestError::field(
                    &model.urdf,
                    format!("chain {} -> {}", model.base_link, model.ee_link),
                    format!(
                        "{} moving joints, as arm {a} recorded ({})",
                        arm.joints.len(),
                        arm.joints
                            .iter()
                            .map(|(_, n)| n.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                    format!("{moving} ({})", chain.joint_names().join(", ")),
                ));
            }
            Ok(chain)
        })
        .collect()
}

/// The joint-space layout of `state`, if its names are the fork's joint names and it has no
/// `tcp.*` pose.
fn joint_layout(state: &Feature) -> Option<Vec<JointArm>> {
    let names = &state.names;
    let joint_of = |n: &str| -> Option<(String, u32)> {
        let stem = n.strip_suffix(".pos")?;
        let at = stem.rfind("joint_")?;
        let index: u32 = stem[at + "joint_".len()..].parse().ok()?;
        Some((stem[..at].to_owned(), index))
    };
    let mut prefixes: Vec<String> = Vec::new();
    for n in names {
        if let Some((prefix, _)) = joint_of(n)
            && !prefixes.contains(&prefix)
        {
            prefixes.push(prefix);
        }
    }
    if prefixes.is_empty() || names.iter().any(|n| n.ends_with("tcp.x")) {
        return None;
    }
    Some(
        prefixes
            .iter()
            .map(|prefix| {
                let mut joints: Vec<(u32, usize, String)> = names
                    .iter()
                    .enumerate()
                    .filter_map(|(i, n)| {
                        let (p, index) = joint_of(n)?;
                        (p == *prefix).then(|| (index, i, n.trim_end_matches(".pos").to_owned()))
                    })
                    .collect();
                joints.sort();
                JointArm {
                    joints: joints.into_iter().map(|(_, i, n)| (i, n)).collect(),
                    gripper: names.iter().position(|x| x == &format!("{prefix}gripper.pos")),
                }
            })
            .collect(),
    )
}

fn arm_layouts(path: &Path, state: &Feature) -> Result<Vec<ArmLayout>> {
    let names = &state.names;
    if names.is_empty() {
        // Unnamed: the fork's order, one arm per 10 values.
        if !state.len().is_multiple_of(10) || state.len() == 0 {
            return Err(IngestError::field(
                path,
                format!("features.{}.names", state.key),
                "names, or 10 values per arm",
                format!("shape {:?} without names", state.shape),
            ));
        }
        return Ok((0..state.len() / 10)
            .map(|a| {
                let o = a * 10;
                ArmLayout {
                    position: [o, o + 1, o + 2],
                    rot6d: [o + 3, o + 4, o + 5, o + 6, o + 7, o + 8],
                    gripper: Some(o + 9),
                    gripper_in_metres: false,
                }
            })
            .collect());
    }
    // Arms are the distinct prefixes before `tcp.x` (`""`, `left_`, `right_`...).
    let prefixes: Vec<String> = names
        .iter()
        .filter_map(|n| n.strip_suffix("tcp.x").map(str::to_owned))
        .collect();
    if prefixes.is_empty() {
        return Err(IngestError::field(
            path,
            format!("features.{}.names", state.key),
            "[tcp.x, tcp.y, tcp.z, tcp.r1..tcp.r6, gripper.pos] per arm, or joints [joint_1.pos .., gripper.pos] per arm (bi_arx5)",
            names.join(", "),
        ));
    }
    prefixes
        .iter()
        .map(|prefix| {
            let find = |n: &str| {
                names.iter().position(|x| x == &format!("{prefix}{n}")).ok_or_else(|| {
                    IngestError::field(
                        path,
                        format!("features.{}.names", state.key),
                        format!("{prefix}{n}"),
                        names.join(", "),
                    )
                })
            };
            Ok(ArmLayout {
                position: [find("tcp.x")?, find("tcp.y")?, find("tcp.z")?],
                rot6d: [
                    find("tcp.r1")?,
                    find("tcp.r2")?,
                    find("tcp.r3")?,
                    find("tcp.r4")?,
                    find("tcp.r5")?,
                    find("tcp.r6")?,
                ],
                gripper: names
                    .iter()
                    .position(|x| x == &format!("{prefix}gripper.pos"))
                    .or_else(|| names.iter().position(|x| x == &format!("{prefix}gripper.width_m"))),
                gripper_in_metres: !names.contains(&format!("{prefix}gripper.pos"))
                    && names.contains(&format!("{prefix}gripper.width_m")),
            })
        })
        .collect()
}

/// The dataset folder of a path (the folder itself, or the one above meta/info.json).
pub fn dataset_root(path: &Path) -> Option<PathBuf> {
    let candidate = if path.is_file() {
        path.parent()?.parent()?.to_owned()
    } else {
        path.to_owned()
    };
    candidate.join("meta/info.json").exists().then_some(candidate)
}

/// Lists and hashes a dataset folder.
pub fn dataset_source(path: &Path) -> Result<SourceInfo> {
    let root = dataset_root(path).ok_or_else(|| IngestError::WrongSystem {
        path: path.to_owned(),
        expected: "tacumi".into(),
        reason: "no meta/info.json (not a LeRobot dataset)".into(),
    })?;
    SourceInfo::hash(&root, files_under(&root)?)
}

/// `tacumi.anchor` parsed: one unit-quaternion pose per arm.
fn anchor_poses(path: &Path, poses: &[[f64; 7]], arms: usize) -> Result<Vec<Isometry3<f64>>> {
    if poses.len() != arms {
        return Err(IngestError::field(
            path,
            "ingest.tacumi.anchor",
            format!("one [x, y, z, qw, qx, qy, qz] per arm ({arms})"),
            format!("{} poses", poses.len()),
        ));
    }
    poses
        .iter()
        .map(|&[x, y, z, qw, qx, qy, qz]| {
            let q = nalgebra::Quaternion::new(qw, qx, qy, qz);
            if [x, y, z].iter().any(|v| !v.is_finite()) || !q.norm().is_finite() || (q.norm() - 1.0).abs() > 1e-3 {
                return Err(IngestError::field(
                    path,
                    "ingest.tacumi.anchor",
                    "finite positions and unit quaternions (w, x, y, z)",
                    format!("{:?}", [x, y, z, qw, qx, qy, qz]),
                ));
            }
            Ok(Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_quaternion(q),
            ))
        })
        .collect()
}

struct Reader<'a> {
    root: PathBuf,
    info: Info,
    config: &'a IngestConfig,
    rig: Rig,
    /// Set for robots recorded in joint space only (`layouts` is then empty).
    joints: Option<Vec<JointArm>>,
    /// The system its episodes are filed under.
    system: CollectionSystem,
    /// `robot_model`: each joint-space arm's kinematic chain (empty: no poses computed).
    chains: Vec<SerialChain>,
    /// `tacumi.anchor`, one `base_from_ee` per arm.
    anchors: Option<Vec<Isometry3<f64>>>,
    layouts: Vec<ArmLayout>,
    state_key: String,
    /// LeRobot's `action` feature, where recorded as a flat vector: kept as recorded.
    action_key: Option<String>,
    force_keys: Vec<String>,
    image_keys: Vec<String>,
    video_keys: Vec<String>,
    source: &'a SourceInfo,
}

/// Where each episode's rows are in one data file, and every row's timestamp (what the
/// video decoders need before the rest of the rows are read).
struct EpisodeRowMap {
    total: usize,
    spans: BTreeMap<i64, (usize, usize)>,
    timestamps: Vec<f64>,
}

/// Reads only the `episode_index` and `timestamp` columns of a data file to find each
/// episode's rows, which must be contiguous.
fn episode_rows(path: &Path) -> Result<EpisodeRowMap> {
    let file = crate::sink::open_regular(path)?;
    let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| IngestError::codec(path, "parquet", e))?;
    let mask = parquet::arrow::ProjectionMask::columns(builder.parquet_schema(), ["episode_index", "timestamp"]);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(8192)
        .build()
        .map_err(|e| IngestError::codec(path, "parquet", e))?;
    let mut spans: BTreeMap<i64, (usize, usize)> = BTreeMap::new();
    let mut total = 0usize;
    let mut previous: Option<i64> = None;
    let mut timestamps = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| IngestError::codec(path, "parquet", e))?;
        timestamps.extend(f64_values(path, "timestamp", column(path, &batch, "timestamp")?)?);
        for index in i64_values(path, "episode_index", column(path, &batch, "episode_index")?)? {
            if previous != Some(index) {
                if spans.contains_key(&index) {
                    return Err(IngestError::field(
                        path,
                        format!("episode_index at row {total}"),
                        "the rows of each episode contiguous",
                        format!("episode {index} again after others"),
                    ));
                }
                spans.insert(index, (total, 0));
                previous = Some(index);
            }
            if let Some(span) = spans.get_mut(&index) {
                span.1 += 1;
            }
            total += 1;
        }
    }
    Ok(EpisodeRowMap {
        total,
        spans,
        timestamps,
    })
}

/// Batches of rows `first .. first + count` of a data file, reading only their pages.
fn read_rows(
    path: &Path,
    first: usize,
    count: usize,
    total: usize,
) -> Result<impl Iterator<Item = Result<RecordBatch>> + use<>> {
    use parquet::arrow::arrow_reader::{RowSelection, RowSelector};
    let file = crate::sink::open_regular(path)?;
    let mut selectors = vec![RowSelector::skip(first), RowSelector::select(count)];
    if total > first + count {
        selectors.push(RowSelector::skip(total - first - count));
    }
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| {
            b.with_batch_size(256)
                .with_row_selection(RowSelection::from(selectors))
                .build()
        })
        .map_err(|e| IngestError::codec(path, "parquet", e))?;
    let path = path.to_owned();
    Ok(reader.map(move |b| b.map_err(|e| IngestError::codec(&path, "parquet", e))))
}

/// Reads a LeRobot dataset into `sink`.
#[expect(
    clippy::too_many_lines,
    reason = "the dataset walk: info, tasks, episodes, data files in order"
)]
pub fn read_dataset(
    path: &Path,
    source: &SourceInfo,
    config: &IngestConfig,
    sink: &mut dyn EpisodeSink,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    let root = dataset_root(path).ok_or_else(|| IngestError::WrongSystem {
        path: path.to_owned(),
        expected: "tacumi".into(),
        reason: "no meta/info.json (not a LeRobot dataset)".into(),
    })?;
    let info_path = root.join("meta/info.json");
    let text = crate::sink::read_regular_text(&info_path, crate::sink::METADATA_BYTES)?;
    let info = parse_info(&info_path, &text)?;
    if info.fps > config.limits.max_fps {
        return Err(IngestError::field(
            &info_path,
            "fps",
            format!(
                "a frame rate in (0, {}] Hz (ingest.limits.max_fps)",
                config.limits.max_fps
            ),
            info.fps.to_string(),
        ));
    }
    let chunks_size = serde_json::from_str::<Json>(&text)
        .ok()
        .and_then(|j| j.get("chunks_size").and_then(Json::as_i64))
        .unwrap_or(1000)
        .max(1);
    let mut report = IngestReport::new(source, CollectionSystem::TacUmi);
    let tac = &config.tacumi;
    let state = info.features.get(&tac.state_key).ok_or_else(|| IngestError::Missing {
        path: info_path.clone(),
        what: "state feature",
        expected: tac.state_key.clone(),
        available: info.features.keys().cloned().collect::<Vec<_>>().join(", "),
    })?;
    let joints = joint_layout(state);
    let layouts = match joints {
        Some(_) => Vec::new(),
        None => arm_layouts(&info_path, state)?,
    };
    // Filed under the claimed system, else the one the robot type names, else by what was
    // recorded: joints only is a robot-side recording (kinesthetic), poses TacUMI's.
    report.system = match (config.system, config.systems().for_robot_type(&info.robot_type)) {
        (Some(claimed), _) => claimed,
        (None, Some(by_robot)) => by_robot,
        (None, None) => {
            let fallback = if joints.is_some() {
                CollectionSystem::Kinesthetic
            } else {
                CollectionSystem::TacUmi
            };
            if !info.robot_type.is_empty() {
                report.notes.push(format!(
                    "robot_type {} names no system: filed as {fallback} (set --system, or robot_types in [[ingest.systems]])",
                    info.robot_type
                ));
            }
            fallback
        }
    };
    let force_keys: Vec<String> = info
        .features
        .values()
        .filter(|f| f.dtype.starts_with("float") && f.shape.len() == 3 && f.len() == FORCE_FIELD_LEN)
        .map(|f| f.key.clone())
        .collect();
    for f in info.features.values() {
        if f.dtype.starts_with("float") && f.shape.len() == 3 && f.len() != FORCE_FIELD_LEN {
            report.skipped_channels.push(format!(
                "{}: force field of shape {:?} (store holds 35 x 20 x 3)",
                f.key, f.shape
            ));
        }
    }
    let image_keys: Vec<String> = info
        .features
        .values()
        .filter(|f| f.dtype == "image")
        .map(|f| f.key.clone())
        .collect();
    let video_keys: Vec<String> = info
        .features
        .values()
        .filter(|f| f.dtype == "video")
        .map(|f| f.key.clone())
        .collect();
    let action_key = info
        .features
        .get(ACTION_KEY)
        .filter(|f| f.dtype.starts_with("float") && f.shape.len() == 1)
        .map(|f| f.key.clone());
    let anchors = match &tac.anchor {
        None => None,
        Some(poses) => Some(anchor_poses(&info_path, poses, layouts.len())?),
    };
    let chains = match &joints {
        Some(arms) => robot_chains(&info_path, &config.robot_model, arms)?,
        None => Vec::new(),
    };
    let reader = Reader {
        rig: Rig::new(&tac.calibration).map_err(|e| IngestError::transform(&info_path, e))?,
        chains,
        joints,
        system: report.system,
        anchors,
        root: root.clone(),
        info,
        config,
        layouts,
        state_key: tac.state_key.clone(),
        action_key,
        force_keys,
        image_keys,
        video_keys,
        source,
    };
    let episodes = match reader.info.version {
        Version::V30 => read_episodes_v30(&root, &reader.info)?,
        Version::V21 => read_episodes_v21(&root, &reader.info, chunks_size)?,
    };
    if episodes.is_empty() {
        return Err(IngestError::EmptyEpisode {
            path: root,
            episode: "(no episodes in meta)".into(),
        });
    }
    let tasks = read_tasks(&root, reader.info.version)?;
    progress.start("reading episodes", episodes.len() as u64);
    // Group episodes by data file, in order.
    let mut by_file: BTreeMap<(i64, i64), Vec<&EpisodeMetaRow>> = BTreeMap::new();
    for e in &episodes {
        by_file.entry((e.data_chunk, e.data_file)).or_default().push(e);
    }
    let mut ordinal = 0usize;
    for ((chunk, file), metas) in by_file {
        let data_path = root.join(fill(
            &reader.info.data_path,
            &[
                ("chunk_index", chunk.to_string()),
                ("file_index", file.to_string()),
                ("episode_chunk", chunk.to_string()),
                ("episode_index", file.to_string()),
            ],
        ));
        let rows = episode_rows(&data_path)?;
        for meta in metas {
            let id = source.episode_id(CollectionSystem::TacUmi, ordinal)?;
            ordinal += 1;
            let task = meta
                .tasks
                .first()
                .cloned()
                .or_else(|| tasks.get(&meta.index).cloned())
                .or_else(|| config.task.clone())
                .unwrap_or_else(|| "unspecified".into());
            let record = reader.episode(&data_path, &rows, meta, &id, task, sink)?;
            report.add_episode(&record);
            sink.episode(record)?;
            progress.advance(1);
        }
    }
    progress.finish();
    if reader.info.total_episodes != 0 && reader.info.total_episodes != episodes.len() as u64 {
        report.warnings.push(format!(
            "info.json says {} episodes, meta lists {}",
            reader.info.total_episodes,
            episodes.len()
        ));
    }
    Ok(report)
}

impl Reader<'_> {
    /// The recorded pose of one arm (`tcp.*` as it is: `base_from_ee` or `world_from_tracker`
    /// by `state_frame`) and its gripper value (normalised by the fork).
    fn recorded_pose(
        &self,
        data_path: &Path,
        row: usize,
        state: &[f64],
        layout: &ArmLayout,
    ) -> Result<(Isometry3<f64>, f64)> {
        let at = |i: usize| state.get(i).copied().unwrap_or(f64::NAN);
        let position = layout.position.map(at);
        let six = layout.rot6d.map(at);
        let field = |what: &str| format!("{} row {row} {what}", self.state_key);
        if position.iter().chain(six.iter()).any(|v| !v.is_finite()) {
            return Err(IngestError::field(
                data_path,
                field("pose"),
                "finite values",
                format!("{position:?} {six:?}"),
            ));
        }
        let rotation =
            rotation_from_rot6d(six, self.config.tacumi.rot6d).map_err(|e| IngestError::transform(data_path, e))?;
        let pose = Isometry3::from_parts(
            Translation3::new(position[0], position[1], position[2]),
            UnitQuaternion::from_rotation_matrix(&rotation),
        );
        let gripper = layout.gripper.map(at).unwrap_or(0.0);
        if !gripper.is_finite() {
            return Err(IngestError::field(
                data_path,
                field("gripper.pos"),
                "a finite value",
                gripper.to_string(),
            ));
        }
        Ok((pose, gripper))
    }

    /// A joint-space row: each arm's gripper (metres, as the ARX5 SDK reports it) without a
    /// pose, and all arms' joints concatenated.
    fn joint_states(
        &self,
        data_path: &Path,
        row: usize,
        state: &[f64],
        arms: &[JointArm],
    ) -> Result<(Vec<ArmState>, Vec<f32>)> {
        let at = |i: usize| state.get(i).copied().unwrap_or(f64::NAN);
        let mut states = Vec::with_capacity(arms.len());
        let mut joints = Vec::new();
        for (a, arm) in arms.iter().enumerate() {
            for (i, name) in &arm.joints {
                let v = at(*i);
                if !v.is_finite() {
                    return Err(IngestError::field(
                        data_path,
                        format!("{} row {row} {name}.pos", self.state_key),
                        "a finite joint position (rad)",
                        v.to_string(),
                    ));
                }
                joints.push(v as f32);
            }
            let width = arm.gripper.map(at).unwrap_or(0.0);
            let gripper_error = |e: touchline_store::StoreError| {
                IngestError::field(
                    data_path,
                    format!("{} row {row} gripper.pos", self.state_key),
                    "finite metres",
                    e.to_string(),
                )
            };
            let state = match self.chains.get(a) {
                // Forward kinematics of the arm's own joints (f64 from the recording, not
                // the stored f32).
                Some(chain) => {
                    let q: Vec<f64> = arm.joints.iter().map(|(i, _)| at(*i)).collect();
                    let pose = chain.base_from_ee(&q).map_err(|e| {
                        IngestError::field(
                            data_path,
                            format!("{} row {row}", self.state_key),
                            "joint positions of the arm's robot model",
                            e.to_string(),
                        )
                    })?;
                    ArmState::new(pose, width as f32, TrackingState::Ok).map_err(gripper_error)?
                }
                None => ArmState::without_pose(width as f32).map_err(gripper_error)?,
            };
            states.push(state);
        }
        Ok((states, joints))
    }

    /// Every arm's state at one row. With `world_from_tracker` and an anchor, the rigs of the
    /// episode are fixed at its first row (`rigs` empty until then).
    fn arm_states(&self, data_path: &Path, row: usize, state: &[f64], rigs: &mut Vec<Rig>) -> Result<Vec<ArmState>> {
        let mut arms = Vec::with_capacity(self.layouts.len());
        for (a, layout) in self.layouts.iter().enumerate() {
            let (pose, gripper) = self.recorded_pose(data_path, row, state, layout)?;
            let base_from_ee = match self.config.tacumi.state_frame {
                StateFrame::BaseFromEe => pose,
                StateFrame::WorldFromTracker => {
                    if rigs.len() <= a {
                        let rig = match self.anchors.as_ref().and_then(|anchors| anchors.get(a)) {
                            Some(init) => self.rig.anchored(&pose, init),
                            None => self.rig,
                        };
                        rigs.push(rig);
                    }
                    rigs.get(a).unwrap_or(&self.rig).base_from_ee(&pose)
                }
            };
            let width = if layout.gripper_in_metres {
                gripper
            } else {
                gripper * self.config.tacumi.gripper_full_opening_m
            };
            arms.push(ArmState::new(base_from_ee, width as f32, TrackingState::Ok)?);
        }
        Ok(arms)
    }

    /// One episode into the sink: its videos decode while its rows stream in.
    fn episode(
        &self,
        data_path: &Path,
        rows: &EpisodeRowMap,
        meta: &EpisodeMetaRow,
        id: &EpisodeId,
        task: String,
        sink: &mut dyn EpisodeSink,
    ) -> Result<EpisodeRecord> {
        let Some(&(first_row, count)) = rows.spans.get(&meta.index) else {
            return Err(IngestError::EmptyEpisode {
                path: data_path.to_owned(),
                episode: format!("episode_index {}", meta.index),
            });
        };
        if count != meta.length {
            return Err(IngestError::field(
                data_path,
                format!("episode_index {} rows", meta.index),
                format!("{} rows (meta length)", meta.length),
                format!("{count} rows"),
            ));
        }
        let times = rows
            .timestamps
            .get(first_row..first_row + count)
            .ok_or_else(|| IngestError::EmptyEpisode {
                path: data_path.to_owned(),
                episode: format!("episode_index {}", meta.index),
            })?;
        check_monotonic("timestamp", times.iter().copied()).map_err(|e| IngestError::transform(data_path, e))?;
        // Every video is opened (headers only) before any work, so that a missing file or
        // codec is reported first; then the videos decode while the rows are read.
        let jobs = self
            .video_keys
            .iter()
            .map(|key| self.video_job(key, meta, times))
            .collect::<Result<Vec<_>>>()?;
        let frames = self.with_videos(&jobs, id, times, sink, |sink| {
            self.episode_rows(data_path, rows, meta, id, first_row, count, sink)
        })?;
        for job in &jobs {
            let samples = self.recorded_samples(job, id)?;
            sink.video(&job.stream, &samples)?;
        }
        let mut media_streams: Vec<StreamName> = self
            .video_keys
            .iter()
            .chain(&self.image_keys)
            .map(|k| stream_name(k))
            .collect::<Result<_>>()?;
        media_streams.sort();
        Ok(EpisodeRecord {
            id: id.clone(),
            system: self.system,
            task,
            operator: self.config.operator.clone(),
            source_sha256: self.source.sha256.clone(),
            source_name: self.source.name.clone(),
            fps: self.info.fps,
            frame_count: frames as u32,
            duration_s: frames as f64 / self.info.fps,
            arms: self.joints.as_ref().map_or(self.layouts.len(), Vec::len) as u8,
            valid: true,
            invalid_reason: None,
            success: None,
            joint_names: self
                .joints
                .iter()
                .flatten()
                .flat_map(|arm| arm.joints.iter().map(|(_, name)| name.clone()))
                .collect(),
            force_sensors: self
                .force_keys
                .iter()
                .map(|k| k.rsplit('.').next().unwrap_or(k).to_owned())
                .collect(),
            media_streams,
            quality: None,
            joint_quality: None,
            robot_type: (!self.info.robot_type.is_empty()).then(|| self.info.robot_type.clone()),
            recorded_state_names: Some(self.feature(&self.state_key)?.names_or_empty()),
            recorded_action_names: match &self.action_key {
                Some(key) => Some(self.feature(key)?.names_or_empty()),
                None => None,
            },
            tags: Vec::new(),
        })
    }

    /// Streams an episode's rows (batches of 256, only this episode's pages: poses, force
    /// fields, image-dtype streams) into `sink`; returns how many frames it has.
    #[expect(clippy::too_many_arguments, reason = "one episode's place in its data file")]
    #[expect(
        clippy::too_many_lines,
        reason = "one row's poses, joints, force fields and images, each checked against info.json"
    )]
    fn episode_rows(
        &self,
        data_path: &Path,
        rows: &EpisodeRowMap,
        meta: &EpisodeMetaRow,
        id: &EpisodeId,
        first_row: usize,
        count: usize,
        sink: &mut dyn EpisodeSink,
    ) -> Result<usize> {
        let side = self.config.image_side;
        let state_feature = self.feature(&self.state_key)?;
        let mut timestamps: Vec<f64> = Vec::with_capacity(count);
        let mut images_seen = 0usize;
        let mut rigs = Vec::new();
        for batch in read_rows(data_path, first_row, count, rows.total)? {
            let batch = batch?;
            let batch_times = f64_values(data_path, "timestamp", column(data_path, &batch, "timestamp")?)?;
            let frame_index = i64_values(data_path, "frame_index", column(data_path, &batch, "frame_index")?)?;
            let state_column = column(data_path, &batch, &self.state_key)?;
            let action = match &self.action_key {
                Some(key) => Some((key, self.feature(key)?.len(), column(data_path, &batch, key)?)),
                None => None,
            };
            let mut frames = Vec::with_capacity(batch.num_rows());
            for (r, (&index, &time)) in frame_index.iter().zip(&batch_times).enumerate() {
                let k = timestamps.len();
                let row = first_row + k;
                if index != k as i64 {
                    return Err(IngestError::field(
                        data_path,
                        format!("episode_index {} frame_index at row {row}", meta.index),
                        format!("{k} (frames 0, 1, 2, ... in order)"),
                        index.to_string(),
                    ));
                }
                let state = flat_row(data_path, &self.state_key, state_column, r)?;
                if state.len() != state_feature.len() {
                    return Err(IngestError::field(
                        data_path,
                        format!("{} row {row}", self.state_key),
                        format!(
                            "{} values (info.json shape {:?})",
                            state_feature.len(),
                            state_feature.shape
                        ),
                        format!("{} values", state.len()),
                    ));
                }
                let recorded_action = match action {
                    Some((key, len, column)) => {
                        let values = flat_row(data_path, key, column, r)?;
                        if values.len() != len {
                            return Err(IngestError::field(
                                data_path,
                                format!("{key} row {row}"),
                                format!("{len} values (info.json shape)"),
                                format!("{} values", values.len()),
                            ));
                        }
                        Some(values)
                    }
                    None => None,
                };
                let (arms, joint_positions) = match &self.joints {
                    Some(joint_arms) => {
                        let (arms, joints) = self.joint_states(data_path, row, &state, joint_arms)?;
                        (arms, Some(joints))
                    }
                    None => (self.arm_states(data_path, row, &state, &mut rigs)?, None),
                };
                let mut forces = Vec::with_capacity(self.force_keys.len());
                for key in &self.force_keys {
                    let values = flat_row(data_path, key, column(data_path, &batch, key)?, r)?;
                    if values.len() != FORCE_FIELD_LEN {
                        return Err(IngestError::field(
                            data_path,
                            format!("{key} row {row}"),
                            format!("{FORCE_FIELD_LEN} values (35 x 20 x 3)"),
                            format!("{} values", values.len()),
                        ));
                    }
                    forces.push(
                        ForceField::new(values.into_iter().map(|v| v as f32).collect()).map_err(|e| {
                            IngestError::field(data_path, format!("{key} row {row}"), "finite values", e.to_string())
                        })?,
                    );
                }
                timestamps.push(time);
                let start = timestamps.first().copied().unwrap_or(time);
                frames.push(FrameRecord {
                    episode: id.clone(),
                    index: FrameIndex(k as u32),
                    timestamp_s: time - start,
                    arms,
                    joint_positions,
                    force_fields: forces,
                    wrench: Vec::new(),
                    recorded_state: Some(state),
                    recorded_action,
                });
            }
            sink.frames(&frames)?;
            // Image-dtype streams: decoded batch by batch, like everything else.
            for key in &self.image_keys {
                let stream = stream_name(key)?;
                let images = column(data_path, &batch, key)?;
                let mut out = Vec::with_capacity(batch.num_rows());
                for (r, time) in batch_times.iter().enumerate() {
                    let k = images_seen + r;
                    let what = format!("{key} row {}", first_row + k);
                    let bytes = image_bytes(data_path, key, images, r)?;
                    let (encoding, frame) = decode_encoded(data_path, &what, &bytes)?;
                    out.push(MediaRecord {
                        episode: id.clone(),
                        index: FrameIndex(k as u32),
                        timestamp_s: time - timestamps.first().copied().unwrap_or(*time),
                        encoding: Some(encoding.to_owned()),
                        original: Some(bytes),
                        source_height: frame.height,
                        source_width: frame.width,
                        image: training_copy(data_path, &what, &frame, side)?,
                    });
                }
                sink.media(&stream, &out)?;
            }
            images_seen += batch.num_rows();
        }
        if timestamps.is_empty() {
            return Err(IngestError::EmptyEpisode {
                path: data_path.to_owned(),
                episode: format!("episode_index {}", meta.index),
            });
        }
        Ok(timestamps.len())
    }

    /// Runs `foreground` (the episode's rows) while every video stream of the episode decodes,
    /// one thread per stream (threads of this ingest's CPU task, not CPU tasks: the foreground
    /// waits on them, see `touchline_store::spawn_cpu`): each stream's training-resolution copies arrive in order, in
    /// batches of [`VIDEO_BATCH`], and go to the sink between the foreground's own writes and after it.
    fn with_videos<T>(
        &self,
        jobs: &[VideoJob],
        id: &EpisodeId,
        timestamps: &[f64],
        sink: &mut dyn EpisodeSink,
        foreground: impl FnOnce(&mut dyn EpisodeSink) -> Result<T>,
    ) -> Result<T> {
        if jobs.is_empty() {
            return foreground(sink);
        }
        // Every decoder may use every core: the streams differ in size (a 640 x 480 wrist
        // camera beside 200 x 350 tactile images), and once the small ones are done the
        // large one would otherwise decode on one core alone.
        let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        std::thread::scope(|scope| -> Result<T> {
            let (tx, rx) = std::sync::mpsc::sync_channel::<(usize, Result<Vec<MediaRecord>>)>(2 * jobs.len());
            for (k, job) in jobs.iter().enumerate() {
                let tx = tx.clone();
                scope.spawn(move || {
                    let mut emit = |batch: Vec<MediaRecord>| tx.send((k, Ok(batch))).is_ok();
                    if let Err(e) = self.decode_stream(job, id, timestamps, threads, &mut emit) {
                        let _ = tx.send((k, Err(e)));
                    }
                });
            }
            drop(tx);
            // Returning early drops the receiver, which stops the decoders at their next batch.
            let mut pump = VideoPump { sink, jobs, rx };
            let value = foreground(&mut pump)?;
            pump.finish()?;
            Ok(value)
        })
    }

    /// The feature `key` of meta/info.json (every key the reader uses was taken from it).
    fn feature(&self, key: &str) -> Result<&Feature> {
        self.info.features.get(key).ok_or_else(|| IngestError::Missing {
            path: self.root.join("meta/info.json"),
            what: "feature",
            expected: key.to_owned(),
            available: self.info.features.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    fn video_job(&self, key: &str, meta: &EpisodeMetaRow, timestamps: &[f64]) -> Result<VideoJob> {
        let feature = self.feature(key)?;
        let Some(template) = &self.info.video_path else {
            return Err(IngestError::field(
                self.root.join("meta/info.json"),
                "video_path",
                "a path template for video features",
                "missing",
            ));
        };
        let (chunk, file, from) = meta.videos.get(key).copied().unwrap_or((0, 0, 0.0));
        let path = self.root.join(fill(
            template,
            &[
                ("video_key", key.to_owned()),
                ("chunk_index", chunk.to_string()),
                ("file_index", file.to_string()),
                ("episode_chunk", chunk.to_string()),
                ("episode_index", file.to_string()),
            ],
        ));
        if !path.exists() {
            return Err(IngestError::Missing {
                path: path.clone(),
                what: "video file",
                expected: format!("{key} of episode_index {}", meta.index),
                available: "nothing at that path".into(),
            });
        }
        let (height, width) = feature.image_size().ok_or_else(|| {
            IngestError::field(
                self.root.join("meta/info.json"),
                format!("features.{key}.shape"),
                "(H, W, 3) or (3, H, W)",
                format!("{:?}", feature.shape),
            )
        })?;
        let video = VideoFile::open(&path).map_err(|source| IngestError::video(key, source))?;
        let info = video.info();
        if (info.width, info.height) != (width, height) {
            return Err(IngestError::field(
                &path,
                format!("{key} frame size"),
                format!("{width} x {height} (features.{key}.shape in meta/info.json)"),
                format!("{} x {}", info.width, info.height),
            ));
        }
        // LeRobot's frame of row k: the one at from_timestamp + timestamp[k].
        let times = timestamps.iter().map(|t| from + t).collect();
        Ok(VideoJob {
            key: key.to_owned(),
            stream: stream_name(key)?,
            video,
            times,
            width,
            height,
        })
    }

    /// The compressed samples of an episode's frames in its video file, as written: from the
    /// keyframe before its first frame to the last sample its frames need (an episode of a
    /// LeRobot v3.0 file shares the file with others). Empty where the file's sample entry
    /// could not be read (the training copies are then all the store keeps of it).
    fn recorded_samples(&self, job: &VideoJob, id: &EpisodeId) -> Result<Vec<VideoSampleRecord>> {
        let video_error = |source| IngestError::video(job.key.clone(), source);
        let Some(entry) = job.video.sample_entry() else {
            return Ok(Vec::new());
        };
        let selection = job
            .video
            .select(&job.times, self.config.tacumi.video_tolerance_s)
            .map_err(video_error)?;
        let (Some(&first), Some(&last)) = (selection.frames.first(), selection.frames.last()) else {
            return Ok(Vec::new());
        };
        let entry: std::sync::Arc<[u8]> = entry.into();
        let run = job.video.encoded_run(first, last).map_err(video_error)?;
        run.into_iter()
            .enumerate()
            .map(|(k, (shown, sample))| {
                let frame = selection.frames.binary_search(&shown).ok();
                Ok(VideoSampleRecord {
                    episode: id.clone(),
                    sample_index: u32::try_from(k).map_err(|_| {
                        IngestError::field(
                            job.video.path(),
                            &job.key,
                            "at most 2^32 samples an episode",
                            k.to_string(),
                        )
                    })?,
                    frame_index: frame.map(|f| FrameIndex(f as u32)),
                    dts: sample.dts,
                    pts: sample.pts,
                    duration: sample.duration,
                    keyframe: sample.sync,
                    timescale: job.video.timescale(),
                    sample_entry: entry.clone(),
                    data: sample.data,
                })
            })
            .collect()
    }

    fn decode_stream(
        &self,
        job: &VideoJob,
        id: &EpisodeId,
        timestamps: &[f64],
        threads: usize,
        emit: &mut dyn FnMut(Vec<MediaRecord>) -> bool,
    ) -> Result<()> {
        let tac = &self.config.tacumi;
        let options = DecodeOptions {
            threads,
            frame_delay: 0,
            ffmpeg: tac.ffmpeg.clone(),
            tolerance_s: tac.video_tolerance_s,
            force_ffmpeg: false,
        };
        let video_error = |source| IngestError::video(job.key.clone(), source);
        let side = self.config.image_side;
        let mut resizer = Resizer::new();
        let mut batch = Vec::with_capacity(VIDEO_BATCH);
        let frames = job.video.decode(&job.times, &options).map_err(video_error)?;
        for (k, picture) in frames.enumerate() {
            let picture = picture.map_err(video_error)?;
            let what = format!("{} frame {k}", job.key);
            let rgb = picture
                .to_rgb_resized(&mut resizer, side, side)
                .ok_or_else(|| IngestError::Image {
                    path: job.video.path().to_owned(),
                    what: what.clone(),
                    reason: format!(
                        "cannot resize {} x {} to {side} x {side}",
                        picture.width(),
                        picture.height()
                    ),
                })?;
            batch.push(MediaRecord {
                episode: id.clone(),
                index: FrameIndex(k as u32),
                timestamp_s: timestamps.get(k).copied().unwrap_or_default()
                    - timestamps.first().copied().unwrap_or_default(),
                encoding: None,
                original: None,
                source_height: job.height,
                source_width: job.width,
                image: RgbImage::new(side, side, rgb)?,
            });
            if batch.len() == VIDEO_BATCH && !emit(std::mem::take(&mut batch)) {
                return Ok(());
            }
        }
        emit(batch);
        Ok(())
    }
}

/// The sink as the rows of an episode see it while its videos decode: after each write of
/// theirs, the video batches that are ready go to the sink too, so the decoders never wait
/// for the rows to be done.
struct VideoPump<'a> {
    sink: &'a mut dyn EpisodeSink,
    jobs: &'a [VideoJob],
    rx: std::sync::mpsc::Receiver<(usize, Result<Vec<MediaRecord>>)>,
}

impl VideoPump<'_> {
    fn forward(&mut self, k: usize, batch: Result<Vec<MediaRecord>>) -> Result<()> {
        let batch = batch?;
        match self.jobs.get(k) {
            Some(job) => self.sink.media(&job.stream, &batch),
            None => Ok(()),
        }
    }

    fn drain_ready(&mut self) -> Result<()> {
        while let Ok((k, batch)) = self.rx.try_recv() {
            self.forward(k, batch)?;
        }
        Ok(())
    }

    /// Waits for the rest of every stream.
    fn finish(mut self) -> Result<()> {
        while let Ok((k, batch)) = self.rx.recv() {
            self.forward(k, batch)?;
        }
        Ok(())
    }
}

impl EpisodeSink for VideoPump<'_> {
    fn frames(&mut self, rows: &[FrameRecord]) -> Result<()> {
        self.sink.frames(rows)?;
        self.drain_ready()
    }

    fn media(&mut self, stream: &StreamName, rows: &[MediaRecord]) -> Result<()> {
        self.sink.media(stream, rows)?;
        self.drain_ready()
    }

    fn video(&mut self, stream: &StreamName, rows: &[VideoSampleRecord]) -> Result<()> {
        self.sink.video(stream, rows)?;
        self.drain_ready()
    }

    fn episode(&mut self, record: EpisodeRecord) -> Result<()> {
        self.sink.episode(record)
    }
}

/// Training copies per batch of a decoded video stream: a 224 x 224 batch is 4.8 MB, and up to
/// two per stream wait in the channel and two more at its table writer, so this bounds the
/// pipeline's memory.
const VIDEO_BATCH: usize = 32;

/// One video stream of one episode, opened.
struct VideoJob {
    key: String,
    stream: StreamName,
    video: VideoFile,
    /// The times (seconds in the file) of the episode's frames.
    times: Vec<f64>,
    width: u32,
    height: u32,
}

/// Row `row` of a column read from `path` (every column of a batch has its rows).
fn cell<T: Copy>(path: &Path, name: &str, values: &[T], row: usize) -> Result<T> {
    values.get(row).copied().ok_or_else(|| {
        IngestError::field(
            path,
            name,
            format!("a value at row {row}"),
            format!("{} rows", values.len()),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_of_both_versions() {
        assert_eq!(
            fill(
                "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                &[("chunk_index", "0".into()), ("file_index", "12".into())]
            ),
            "data/chunk-000/file-012.parquet"
        );
        assert_eq!(
            fill(
                "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
                &[
                    ("video_key", "observation.images.wrist_cam".into()),
                    ("episode_chunk", "0".into()),
                    ("episode_index", "7".into())
                ]
            ),
            "videos/chunk-000/observation.images.wrist_cam/episode_000007.mp4"
        );
    }

    #[test]
    fn stream_names_are_store_safe() {
        assert_eq!(
            stream_name("observation.images.wrist_cam").unwrap().as_str(),
            "wrist_cam"
        );
        assert_eq!(
            stream_name("observation.images.Left-Tactile").unwrap().as_str(),
            "left_tactile"
        );
    }
}
