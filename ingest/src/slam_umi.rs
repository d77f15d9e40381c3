//! SLAM-UMI recordings: UMI's replay buffer (`dataset.zarr.zip` or a `.zarr` folder) and the
//! raw ORB-SLAM3 output a lab keeps before UMI's filtering (`camera_trajectory.csv`), whose
//! lost frames are kept as `lost`/`interpolated` so that SLAM quality can be measured.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde_json::Value as Json;
use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FrameIndex, FrameRecord, MediaRecord, StreamName,
    TrackingState,
};
use touchline_transforms::{FrameClock, PoseSample, Rig, rotation_from_axis_angle};

use crate::assemble::{ArmTrack, EpisodeMeta, resample_tracks, segments, write_segment_frames};
use crate::config::IngestConfig;
use crate::error::{IngestError, Result};
use crate::media::{DecodedFrame, training_copy};
use crate::report::{IngestReport, Progress};
use crate::sink::{EpisodeSink, SourceInfo, files_under};
use crate::zarr::{ArrayMeta, ZarrStore};

/// Optional labels next to a recording (`touchline.json`, or the zarr root's `.zattrs`).
fn labels(json: Option<Json>) -> (Option<String>, Option<String>, Option<bool>) {
    let Some(json) = json else { return (None, None, None) };
    let text = |k: &str| json.get(k).and_then(Json::as_str).map(str::to_owned);
    (
        text("task"),
        text("operator"),
        json.get("success").and_then(Json::as_bool),
    )
}

/// Lists and hashes a replay buffer (zip file or folder).
pub fn replay_buffer_source(path: &Path) -> Result<SourceInfo> {
    let files = if path.is_dir() {
        files_under(path)?
    } else {
        vec![path.to_owned()]
    };
    SourceInfo::hash(path, files)
}

/// Reads a UMI replay buffer into `sink`: one episode per `meta/episode_ends` entry, one arm per
/// `robot{i}`, one media stream per `camera{j}_rgb`.
pub fn read_replay_buffer(
    path: &Path,
    source: &SourceInfo,
    config: &IngestConfig,
    sink: &mut dyn EpisodeSink,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    let mut store = ZarrStore::open(path, &config.limits)?;
    let mut report = IngestReport::new(source, config.system.unwrap_or(CollectionSystem::SlamUmi));
    let ends = episode_ends(&mut store, path)?;
    let total = *ends.last().unwrap_or(&0);
    let arrays = store.arrays("data")?;
    let robots: Vec<usize> = (0..8)
        .filter(|r| arrays.contains(&format!("robot{r}_eef_pos")))
        .collect();
    if robots.is_empty() {
        return Err(IngestError::WrongSystem {
            path: path.to_owned(),
            expected: "slam-umi".into(),
            reason: format!("no data/robot0_eef_pos (arrays: {})", arrays.join(", ")),
        });
    }
    let cameras: Vec<String> = arrays
        .iter()
        .filter(|a| a.starts_with("camera") && a.ends_with("_rgb"))
        .cloned()
        .collect();
    for ignored in arrays
        .iter()
        .filter(|a| a.contains("demo_start_pose") || a.contains("demo_end_pose"))
    {
        report
            .skipped_channels
            .push(format!("data/{ignored}: demo start/end poses are not stored"));
    }
    let rig = Rig::new(&config.slam_umi.calibration).map_err(|e| IngestError::transform(path, e))?;
    let attrs = store.get(".zattrs")?.and_then(|b| serde_json::from_slice(&b).ok());
    let (task, operator, success) = labels(attrs);

    let per_robot = robot_arrays(&mut store, path, &arrays, &robots, total)?;
    let camera_meta = camera_arrays(&mut store, path, &cameras, total)?;
    let fps = config.slam_umi.replay_buffer_fps;
    progress.start("reading replay buffer", total as u64);
    let mut start = 0;
    for (e, &end) in ends.iter().enumerate() {
        let id = source.episode_id(CollectionSystem::SlamUmi, e)?;
        let episode = ReplayEpisode {
            path,
            id: &id,
            frames: start..end,
            fps,
            image_side: config.image_side,
        };
        for (stream, meta) in &camera_meta {
            episode.write_camera(&mut store, stream, meta, sink)?;
        }
        let frames = episode.robot_frames(&rig, &per_robot)?;
        for chunk in frames.chunks(1024) {
            sink.frames(chunk)?;
        }
        let record = EpisodeRecord {
            id: id.clone(),
            system: config.system.unwrap_or(CollectionSystem::SlamUmi),
            task: task
                .clone()
                .or_else(|| config.task.clone())
                .unwrap_or_else(|| "unspecified".into()),
            operator: operator.clone().or_else(|| config.operator.clone()),
            source_sha256: source.sha256.clone(),
            source_name: source.name.clone(),
            fps,
            frame_count: (end - start) as u32,
            duration_s: (end - start) as f64 / fps,
            arms: robots.len() as u8,
            valid: true,
            invalid_reason: None,
            success,
            joint_names: Vec::new(),
            force_sensors: Vec::new(),
            media_streams: camera_meta.iter().map(|(s, _)| s.clone()).collect(),
            quality: None,
            joint_quality: None,
            robot_type: None,
            recorded_state_names: None,
            recorded_action_names: None,
            tags: Vec::new(),
        };
        report.add_episode(&record);
        sink.episode(record)?;
        progress.advance((end - start) as u64);
        start = end;
    }
    progress.finish();
    Ok(report)
}

/// `meta/episode_ends`: strictly increasing cumulative frame counts.
fn episode_ends(store: &mut ZarrStore, path: &Path) -> Result<Vec<usize>> {
    let ends_meta = ArrayMeta::open(store, "meta/episode_ends")?;
    let raw = ends_meta.read_f64(store)?;
    // Checked as read: a cast would turn -5 into 0 and the error would show what is not there.
    if raw
        .iter()
        .any(|v| !(v.fract() == 0.0 && *v >= 0.0 && *v <= u32::MAX as f64))
    {
        return Err(IngestError::field(
            path,
            "meta/episode_ends",
            "strictly increasing cumulative frame counts (non-negative integers)",
            format!("{raw:?}"),
        ));
    }
    let ends: Vec<usize> = raw.iter().map(|&v| v as usize).collect();
    if ends.is_empty() {
        return Err(IngestError::EmptyEpisode {
            path: path.to_owned(),
            episode: "meta/episode_ends is empty".into(),
        });
    }
    if ends.windows(2).any(|w| w.last() <= w.first()) || ends.first() == Some(&0) {
        return Err(IngestError::field(
            path,
            "meta/episode_ends",
            "strictly increasing cumulative frame counts",
            format!("{ends:?}"),
        ));
    }
    Ok(ends)
}

/// One robot's arrays: end-effector positions and axis-angle rotations (flattened (n, 3)),
/// and gripper widths.
type RobotArrays = (Vec<f64>, Vec<f64>, Vec<f64>);

/// Every robot's low-dimensional arrays, read whole (they are small), checked to cover
/// `total` frames with finite values.
fn robot_arrays(
    store: &mut ZarrStore,
    path: &Path,
    arrays: &[String],
    robots: &[usize],
    total: usize,
) -> Result<Vec<RobotArrays>> {
    let mut per_robot = Vec::new();
    for &r in robots {
        let read = |store: &mut ZarrStore, name: String, width: usize| -> Result<Vec<f64>> {
            let meta = ArrayMeta::open(store, &format!("data/{name}"))?;
            if meta.rows() != total || meta.row_len() != width {
                return Err(IngestError::field(
                    path,
                    format!("data/{name}"),
                    format!("shape ({total}, {width}) to match meta/episode_ends"),
                    format!("{:?}", meta.shape),
                ));
            }
            let values = meta.read_f64(store)?;
            if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
                return Err(IngestError::field(
                    path,
                    format!("data/{name} row {}", bad / width),
                    "finite values",
                    "NaN or infinity",
                ));
            }
            Ok(values)
        };
        let pos = read(store, format!("robot{r}_eef_pos"), 3)?;
        let rot = read(store, format!("robot{r}_eef_rot_axis_angle"), 3)?;
        let width = if arrays.contains(&format!("robot{r}_gripper_width")) {
            read(store, format!("robot{r}_gripper_width"), 1)?
        } else {
            vec![0.0; total]
        };
        per_robot.push((pos, rot, width));
    }
    Ok(per_robot)
}

/// The camera arrays, each checked to hold whole `(H, W, 3)` images chunked one per frame.
fn camera_arrays(
    store: &mut ZarrStore,
    path: &Path,
    cameras: &[String],
    total: usize,
) -> Result<Vec<(StreamName, ArrayMeta)>> {
    cameras
        .iter()
        .map(|c| {
            let meta = ArrayMeta::open(store, &format!("data/{c}"))?;
            let whole_images = matches!(
                (meta.shape.as_slice(), meta.chunks.as_slice()),
                (&[_, h, w, 3], &[1, ch, cw, 3]) if (h, w) == (ch, cw)
            );
            if !whole_images || meta.rows() != total {
                return Err(IngestError::field(
                    path,
                    format!("data/{c}"),
                    format!("shape ({total}, H, W, 3) chunked (1, H, W, 3)"),
                    format!("shape {:?} chunks {:?}", meta.shape, meta.chunks),
                ));
            }
            Ok((StreamName::new(c.trim_end_matches("_rgb"))?, meta))
        })
        .collect()
}

/// One episode of a replay buffer: its frames of the buffer and where its rows go.
struct ReplayEpisode<'a> {
    path: &'a Path,
    id: &'a EpisodeId,
    frames: std::ops::Range<usize>,
    fps: f64,
    image_side: u32,
}

impl ReplayEpisode<'_> {
    /// The episode's images of one camera, with their training copies.
    fn write_camera(
        &self,
        store: &mut ZarrStore,
        stream: &StreamName,
        meta: &ArrayMeta,
        sink: &mut dyn EpisodeSink,
    ) -> Result<()> {
        let &[_, height, width, _] = meta.shape.as_slice() else {
            return Ok(());
        };
        let (height, width) = (height as u32, width as u32);
        let mut rows = Vec::new();
        for (k, frame) in self.frames.clone().enumerate() {
            let what = format!("data/{}_rgb frame {frame}", stream);
            let original = store.get(&format!("data/{}_rgb/{frame}.0.0.0", stream))?;
            let rgb = meta.chunk(store, &[frame, 0, 0, 0])?;
            let decoded = DecodedFrame { width, height, rgb };
            rows.push(MediaRecord {
                episode: self.id.clone(),
                index: FrameIndex(k as u32),
                timestamp_s: k as f64 / self.fps,
                encoding: original.as_ref().map(|_| "jxl".to_owned()),
                original,
                source_height: height,
                source_width: width,
                image: training_copy(self.path, &what, &decoded, self.image_side)?,
            });
            if rows.len() >= 64 {
                sink.media(stream, &rows)?;
                rows.clear();
            }
        }
        sink.media(stream, &rows)?;
        Ok(())
    }

    /// The episode's frame rows: every robot's pose (into the base frame) and width.
    fn robot_frames(&self, rig: &Rig, per_robot: &[RobotArrays]) -> Result<Vec<FrameRecord>> {
        self.frames
            .clone()
            .enumerate()
            .map(|(k, i)| {
                let arms = per_robot
                    .iter()
                    .map(|(pos, rot, width)| {
                        let short = |name: &str| {
                            IngestError::field(self.path, name.to_owned(), format!("a value for frame {i}"), "too few")
                        };
                        let [rx, ry, rz] = triple(rot, i).ok_or_else(|| short("data/robot*_eef_rot_axis_angle"))?;
                        let [x, y, z] = triple(pos, i).ok_or_else(|| short("data/robot*_eef_pos"))?;
                        let rotation =
                            rotation_from_axis_angle([rx, ry, rz]).map_err(|e| IngestError::transform(self.path, e))?;
                        let world_from_ee = Isometry3::from_parts(Translation3::new(x, y, z), rotation);
                        let width = width
                            .get(i)
                            .copied()
                            .ok_or_else(|| short("data/robot*_gripper_width"))?;
                        Ok(ArmState::new(
                            rig.base_from_ee(&world_from_ee),
                            width as f32,
                            TrackingState::Ok,
                        )?)
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(FrameRecord {
                    episode: self.id.clone(),
                    index: FrameIndex(k as u32),
                    timestamp_s: k as f64 / self.fps,
                    arms,
                    joint_positions: None,
                    force_fields: Vec::new(),
                    wrench: Vec::new(),
                    recorded_state: None,
                    recorded_action: None,
                })
            })
            .collect()
    }
}

/// The folder of a raw SLAM demo and its files (camera_trajectory.csv, gripper_width.csv,
/// touchline.json).
pub fn trajectory_source(path: &Path) -> Result<(PathBuf, SourceInfo)> {
    let dir = if path.is_file() {
        path.parent().map(Path::to_owned).unwrap_or_default()
    } else {
        path.to_owned()
    };
    let csv = dir.join("camera_trajectory.csv");
    if !csv.exists() {
        return Err(IngestError::WrongSystem {
            path: path.to_owned(),
            expected: "slam-umi".into(),
            reason: "no camera_trajectory.csv".into(),
        });
    }
    let files: Vec<PathBuf> = ["camera_trajectory.csv", "gripper_width.csv", "touchline.json"]
        .iter()
        .map(|f| dir.join(f))
        .filter(|p| p.exists())
        .collect();
    Ok((dir.clone(), SourceInfo::hash(&dir, files)?))
}

fn truthy(text: &str) -> bool {
    matches!(text.trim().to_ascii_lowercase().as_str(), "true" | "1" | "yes")
}

/// A CSV reader over `text` (fields trimmed) and its header row.
fn csv_reader<'a>(path: &Path, text: &'a str) -> Result<(csv::Reader<&'a [u8]>, csv::StringRecord)> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let headers = reader
        .headers()
        .map_err(|e| IngestError::codec(path, "csv header", e))?
        .clone();
    Ok((reader, headers))
}

/// Parses camera_trajectory.csv (sans-IO: text in, samples out). Lost rows are kept, unmeasured.
pub fn parse_trajectory(path: &Path, text: &str, rig: &Rig) -> Result<Vec<PoseSample>> {
    let (mut reader, headers) = csv_reader(path, text)?;
    let column = |name: &str| {
        headers
            .iter()
            .position(|h| h == name)
            .ok_or_else(|| IngestError::Missing {
                path: path.to_owned(),
                what: "column",
                expected: name.to_owned(),
                available: headers.iter().collect::<Vec<_>>().join(", "),
            })
    };
    let names = ["timestamp", "is_lost", "x", "y", "z", "q_x", "q_y", "q_z", "q_w"];
    let idx: Vec<usize> = names.iter().map(|n| column(n)).collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (row, record) in reader.records().enumerate() {
        let line = row + 2;
        let record = record.map_err(|e| IngestError::codec(path, format!("line {line}"), e))?;
        let raw = |k: usize| idx.get(k).and_then(|&i| record.get(i)).unwrap_or("");
        let number = |k: usize| -> Result<f64> {
            let name = names.get(k).copied().unwrap_or_default();
            raw(k)
                .parse::<f64>()
                .map_err(|_| IngestError::field(path, format!("line {line} {name}"), "a number", raw(k)))
        };
        let time_s = number(0)?;
        let lost = truthy(raw(1));
        let pose = if lost {
            Isometry3::identity()
        } else {
            let (x, y, z) = (number(2)?, number(3)?, number(4)?);
            let q = Quaternion::new(number(8)?, number(5)?, number(6)?, number(7)?);
            let norm = q.norm();
            if ![x, y, z].iter().all(|v| v.is_finite()) {
                return Err(IngestError::field(
                    path,
                    format!("line {line} x,y,z"),
                    "finite metres",
                    format!("{x}, {y}, {z}"),
                ));
            }
            if !norm.is_finite() || (norm - 1.0).abs() > touchline_store::QUATERNION_NORM_TOLERANCE {
                return Err(IngestError::field(
                    path,
                    format!("line {line} q_x..q_w"),
                    "a unit quaternion",
                    format!("norm {norm}"),
                ));
            }
            rig.base_from_ee(&Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::new_normalize(q),
            ))
        };
        out.push(PoseSample {
            time_s,
            pose,
            measured: !lost,
        });
    }
    touchline_transforms::check_monotonic("timestamp", out.iter().map(|p| p.time_s))
        .map_err(|e| IngestError::transform(path, e))?;
    Ok(out)
}

fn parse_widths(path: &Path, text: &str) -> Result<(Vec<f64>, Vec<f64>)> {
    let (mut reader, headers) = csv_reader(path, text)?;
    let find = |n: &str| headers.iter().position(|h| h == n);
    let (Some(t), Some(w)) = (find("timestamp"), find("width")) else {
        return Err(IngestError::Missing {
            path: path.to_owned(),
            what: "columns",
            expected: "timestamp, width".into(),
            available: headers.iter().collect::<Vec<_>>().join(", "),
        });
    };
    let (mut times, mut widths) = (Vec::new(), Vec::new());
    for (row, record) in reader.records().enumerate() {
        let record = record.map_err(|e| IngestError::codec(path, format!("line {}", row + 2), e))?;
        let get = |i: usize| {
            record
                .get(i)
                .unwrap_or("")
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
        };
        // ArUco misses leave empty cells: skipped, then interpolated.
        if let (Some(time), Some(width)) = (get(t), get(w)) {
            times.push(time);
            widths.push(width);
        }
    }
    Ok((times, widths))
}

/// Reads one raw SLAM demo into `sink`, resampled onto the configured frame clock.
pub fn read_trajectory(
    dir: &Path,
    source: &SourceInfo,
    config: &IngestConfig,
    sink: &mut dyn EpisodeSink,
) -> Result<IngestReport> {
    let mut report = IngestReport::new(source, config.system.unwrap_or(CollectionSystem::SlamUmi));
    let csv_path = dir.join("camera_trajectory.csv");
    let text = crate::sink::read_regular_text(&csv_path, crate::sink::METADATA_BYTES)?;
    let rig = Rig::new(&config.slam_umi.calibration).map_err(|e| IngestError::transform(&csv_path, e))?;
    let poses = parse_trajectory(&csv_path, &text, &rig)?;
    let lost = poses.iter().filter(|p| !p.measured).count();
    report.notes.push(format!(
        "{lost} of {} SLAM frames lost (kept as lost/interpolated)",
        poses.len()
    ));
    let widths_path = dir.join("gripper_width.csv");
    let (gripper_times, gripper) = if widths_path.exists() {
        let text = crate::sink::read_regular_text(&widths_path, crate::sink::METADATA_BYTES)?;
        parse_widths(&widths_path, &text)?
    } else {
        report
            .warnings
            .push("no gripper_width.csv: gripper widths stored as 0".into());
        (Vec::new(), Vec::new())
    };
    let (Some(first), Some(last)) = (poses.first(), poses.last()) else {
        return Err(IngestError::EmptyEpisode {
            path: csv_path,
            episode: "camera_trajectory.csv has no rows".into(),
        });
    };
    let clock = FrameClock::covering(first.time_s, last.time_s, config.fps)
        .map_err(|e| IngestError::transform(&csv_path, e))?;
    let arms = vec![ArmTrack {
        poses,
        gripper_times,
        gripper,
        ..Default::default()
    }];
    let table = resample_tracks(&csv_path, &arms, None, clock, config.max_gap_s)?;
    let labels_path = dir.join("touchline.json");
    let json = crate::sink::read_regular(&labels_path, crate::sink::METADATA_BYTES)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let (task, operator, success) = labels(json);
    let meta = EpisodeMeta {
        system: config.system.unwrap_or(CollectionSystem::SlamUmi),
        task: task
            .or_else(|| config.task.clone())
            .unwrap_or_else(|| "unspecified".into()),
        operator: operator.or_else(|| config.operator.clone()),
        success,
        joint_names: Vec::new(),
        force_sensors: Vec::new(),
        media_streams: Vec::new(),
    };
    let mut ids = BTreeMap::new();
    for (k, piece) in segments(&table, config).iter().enumerate() {
        let id = source.episode_id(CollectionSystem::SlamUmi, k)?;
        let record = write_segment_frames(sink, source, &id, &table, piece, &meta)?;
        report.add_episode(&record);
        sink.episode(record)?;
        ids.insert(k, id);
    }
    Ok(report)
}

/// Values `3 i .. 3 i + 3` of a flattened (n, 3) array.
fn triple(values: &[f64], i: usize) -> Option<[f64; 3]> {
    values.get(3 * i..3 * i + 3).and_then(|v| <[f64; 3]>::try_from(v).ok())
}
