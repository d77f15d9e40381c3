//! `export_umi`: a selection as a UMI replay buffer (`dataset.zarr.zip`), laid out as UMI's
//! `ReplayBuffer` saves one (diffusion_policy/common/replay_buffer.py) and zarr v2 reads it:
//! `data/robot{i}_eef_pos`, `robot{i}_eef_rot_axis_angle`, `robot{i}_gripper_width`,
//! `robot{i}_demo_start_pose` / `_demo_end_pose`, `camera{j}_rgb`, and `meta/episode_ends`.

use std::fs::File;
use std::io::Write as _;
use std::path::Path;
use std::time::Instant;

use serde_json::json;
use touchline_store::{EpisodeRecord, Snapshot, StreamName, UseKind};

use crate::error::{ExportError, Result};
use crate::options::{ExportOptions, ExportReport, lineage_of, register, select_episodes};
use crate::output::{OutputKind, check_out, publish, remove, staging_path};

/// How a stream's images go into its `camera{j}_rgb` array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Images {
    /// The recorded JPEG XL chunks, verbatim (imagecodecs' `Jpegxl`, as UMI writes them).
    Jpegxl { height: u32, width: u32 },
    /// The training copies, uncompressed (no codec a reader has to have).
    Training { height: u32, width: u32 },
}

impl Images {
    fn size(self) -> (u32, u32) {
        match self {
            Images::Jpegxl { height, width } | Images::Training { height, width } => (height, width),
        }
    }
}

/// The replay buffer's zip, entries uncompressed as zarr's `ZipStore` writes them.
struct ZipOut {
    path: std::path::PathBuf,
    zip: zip::ZipWriter<File>,
}

impl ZipOut {
    fn entry(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(bytes.len() as u64 >= u64::from(u32::MAX));
        let bad = |e: String| ExportError::Io {
            path: self.path.clone(),
            action: "writing a zip entry",
            source: std::io::Error::other(e),
        };
        self.zip.start_file(name, options).map_err(|e| bad(e.to_string()))?;
        self.zip.write_all(bytes).map_err(|e| bad(e.to_string()))
    }

    fn json(&mut self, name: &str, value: &serde_json::Value) -> Result<()> {
        self.entry(name, value.to_string().as_bytes())
    }

    /// A whole little-endian array as one chunk.
    fn array_f32(&mut self, name: &str, values: &[f32], width: usize) -> Result<()> {
        let rows = values.len() / width.max(1);
        self.json(
            &format!("{name}/.zarray"),
            &json!({"chunks": [rows.max(1), width], "compressor": null, "dtype": "<f4", "fill_value": 0.0,
                    "filters": null, "order": "C", "shape": [rows, width], "zarr_format": 2}),
        )?;
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.entry(&format!("{name}/0.0"), &bytes)
    }
}

/// One arm at one frame: position, rotation vector, gripper width.
type ArmRow = ([f32; 3], [f32; 3], f32);

/// One arm's arrays over the whole buffer.
#[derive(Debug, Default)]
struct RobotArrays {
    pos: Vec<f32>,
    rot: Vec<f32>,
    width: Vec<f32>,
    start: Vec<f32>,
    end: Vec<f32>,
}

/// Writes the selected episodes of `snapshot` as a UMI replay buffer at `options.out` (a
/// `.zarr.zip` file), under a temporary name renamed into place once complete. Poses are the
/// store's (the end effector in the base frame), the axis-angle UMI's rotation vector.
pub async fn export_umi(
    snapshot: &Snapshot,
    options: &ExportOptions,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
) -> Result<ExportReport> {
    let started = Instant::now();
    let all = snapshot.episodes().await?;
    let selected = select_episodes(&all, snapshot.version(), options)?;
    let first = selected.first().ok_or_else(|| ExportError::Inconsistent {
        episode: "(none)".into(),
        field: "selection".into(),
        expected: "at least one episode".into(),
        got: "none".into(),
    })?;
    for e in &selected {
        let differ = |what: &'static str, a: String, b: String| ExportError::MixedLayouts {
            first: first.id.to_string(),
            second: e.id.to_string(),
            what,
            first_has: a,
            second_has: b,
        };
        if e.arms != first.arms {
            return Err(differ("arm counts", first.arms.to_string(), e.arms.to_string()));
        }
        if e.media_streams != first.media_streams {
            return Err(differ(
                "image streams",
                crate::layout::stream_list(first),
                crate::layout::stream_list(e),
            ));
        }
        if (e.fps - first.fps).abs() > 1e-9 {
            return Err(differ("frame rates", first.fps.to_string(), e.fps.to_string()));
        }
    }
    check_out(&options.out, options.overwrite, OutputKind::ZipFile, snapshot.store())?;
    let staging = staging_path(&options.out)?;
    let written = write_buffer(snapshot, &selected, &staging, progress).await;
    let (frames, notes) = match written {
        Ok(done) => done,
        Err(e) => {
            let _ = remove(&staging);
            return Err(e);
        }
    };
    let bytes = std::fs::metadata(&staging).map(|m| m.len()).unwrap_or(0);
    publish(&staging, &options.out)?;
    let lineage = lineage_of(snapshot, &selected);
    let mut notes = notes;
    register(snapshot, UseKind::UmiExport, &options.out, &lineage, &mut notes).await;
    let mut tasks: Vec<String> = Vec::new();
    for e in &selected {
        if !tasks.contains(&e.task) {
            tasks.push(e.task.clone());
        }
    }
    Ok(ExportReport {
        out: options.out.clone(),
        version: snapshot.version(),
        episodes: selected.len(),
        frames,
        bytes,
        seconds: started.elapsed().as_secs_f64(),
        tasks,
        robot_type: None,
        features: Vec::new(),
        notes,
        lineage,
    })
}

/// The replay buffer being written: the robots' arrays grow episode by episode, the camera
/// frames go straight into the zip.
struct BufferWriter<'a> {
    zip: ZipOut,
    selected: &'a [EpisodeRecord],
    streams: Vec<StreamName>,
    robots: Vec<RobotArrays>,
    images: Vec<Option<Images>>,
    ends: Vec<i64>,
    total: usize,
    store: String,
    version: u64,
}

impl BufferWriter<'_> {
    /// One episode's poses and widths, with UMI's demo start and end poses.
    fn robots(&mut self, e: &EpisodeRecord, tracks: &[Vec<touchline_store::ArmState>]) -> Result<()> {
        let arms = self.robots.len();
        let mut poses = Vec::with_capacity(tracks.len());
        for (f, arms_now) in tracks.iter().enumerate() {
            // Every array must have a row for every frame of the buffer.
            if arms_now.len() != arms {
                return Err(ExportError::Inconsistent {
                    episode: e.id.to_string(),
                    field: format!("frames.arms of frame {f}"),
                    expected: arms.to_string(),
                    got: arms_now.len().to_string(),
                });
            }
            let mut frame = Vec::with_capacity(arms);
            for arm in arms_now {
                let pose = arm.base_from_ee.ok_or_else(|| ExportError::Inconsistent {
                    episode: e.id.to_string(),
                    field: format!("frames.position of frame {f}"),
                    expected: "an end-effector pose per arm (a UMI replay buffer holds poses, not joints)".into(),
                    got: "none (recorded in joint space)".into(),
                })?;
                let (t, aa) = (pose.translation.vector, pose.rotation.scaled_axis());
                frame.push((
                    [t.x as f32, t.y as f32, t.z as f32],
                    [aa.x as f32, aa.y as f32, aa.z as f32],
                    arm.gripper_width,
                ));
            }
            poses.push(frame);
        }
        for (r, robot) in self.robots.iter_mut().enumerate() {
            let at = |frame: Option<&Vec<ArmRow>>| -> Vec<f32> {
                frame
                    .and_then(|arms| arms.get(r))
                    .map(|(p, a, _)| p.iter().chain(a).copied().collect())
                    .unwrap_or_default()
            };
            // UMI's demo start/end poses: the episode's first and last pose, on every frame.
            let (start, end) = (at(poses.first()), at(poses.last()));
            for frame in &poses {
                if let Some((p, a, w)) = frame.get(r) {
                    robot.pos.extend(p);
                    robot.rot.extend(a);
                    robot.width.push(*w);
                    robot.start.extend(&start);
                    robot.end.extend(&end);
                }
            }
        }
        Ok(())
    }

    /// One episode's frames of camera `j`: the recorded JPEG XL chunks where every frame has
    /// one, else the training copies; the same for every episode.
    async fn camera(&mut self, snapshot: &Snapshot, e: &EpisodeRecord, j: usize, frames: usize) -> Result<()> {
        let Some(stream) = self.streams.get(j).cloned() else {
            return Ok(());
        };
        let rows = snapshot.media(&stream, &e.id).await?;
        if rows.len() != frames {
            return Err(ExportError::Inconsistent {
                episode: e.id.to_string(),
                field: format!("media.{stream} rows"),
                expected: frames.to_string(),
                got: rows.len().to_string(),
            });
        }
        let jxl = rows
            .iter()
            .all(|r| r.encoding.as_deref() == Some("jxl") && r.original.is_some());
        let here = match rows.first() {
            Some(r) if jxl => Images::Jpegxl {
                height: r.source_height,
                width: r.source_width,
            },
            Some(r) => Images::Training {
                height: r.image.height(),
                width: r.image.width(),
            },
            None => return Ok(()),
        };
        let kind = *self.images[j].get_or_insert(here);
        if kind != here {
            return Err(ExportError::MixedLayouts {
                first: self.selected.first().map(|f| f.id.to_string()).unwrap_or_default(),
                second: e.id.to_string(),
                what: "image encodings or sizes",
                first_has: format!("{stream} {kind:?}"),
                second_has: format!("{stream} {here:?}"),
            });
        }
        for (f, r) in rows.iter().enumerate() {
            let name = format!("data/camera{j}_rgb/{}.0.0.0", self.total + f);
            match (kind, &r.original) {
                (Images::Jpegxl { height, width }, Some(bytes))
                    if (r.source_height, r.source_width) == (height, width) =>
                {
                    self.zip.entry(&name, bytes)?;
                }
                (Images::Training { height, width }, _) if (r.image.height(), r.image.width()) == (height, width) => {
                    self.zip.entry(&name, r.image.pixels())?;
                }
                _ => {
                    return Err(ExportError::Image {
                        episode: e.id.to_string(),
                        stream: stream.to_string(),
                        frame: r.index.0,
                        reason: format!(
                            "{}x{} pixels, the stream's first frame had {:?}",
                            r.source_height,
                            r.source_width,
                            kind.size()
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    /// The groups, attributes, arrays' metadata and the low-dimensional arrays; the zip closed.
    fn finish(mut self, path: &Path) -> Result<Vec<String>> {
        let selected = self.selected;
        for group in [".zgroup", "data/.zgroup", "meta/.zgroup"] {
            self.zip.json(group, &json!({"zarr_format": 2}))?;
        }
        let tasks: Vec<&str> = selected.iter().map(|e| e.task.as_str()).collect();
        let one_task = tasks
            .iter()
            .all(|t| Some(t) == tasks.first())
            .then(|| tasks.first().copied())
            .flatten();
        self.zip.json(
            ".zattrs",
            &json!({
                "task": one_task,
                "touchline": {
                    // The lineage (docs/CURATION.md): the ids below are its episodes.
                    "store": self.store,
                    "version": self.version,
                    "fps": selected.first().map(|e| e.fps),
                    "episode_ids": selected.iter().map(|e| e.id.to_string()).collect::<Vec<_>>(),
                    "tasks": tasks,
                    "cameras": self.streams.iter().map(ToString::to_string).collect::<Vec<_>>(),
                }
            }),
        )?;
        for (r, robot) in self.robots.iter().enumerate() {
            self.zip.array_f32(&format!("data/robot{r}_eef_pos"), &robot.pos, 3)?;
            self.zip
                .array_f32(&format!("data/robot{r}_eef_rot_axis_angle"), &robot.rot, 3)?;
            self.zip
                .array_f32(&format!("data/robot{r}_gripper_width"), &robot.width, 1)?;
            self.zip
                .array_f32(&format!("data/robot{r}_demo_start_pose"), &robot.start, 6)?;
            self.zip
                .array_f32(&format!("data/robot{r}_demo_end_pose"), &robot.end, 6)?;
        }
        let mut notes = Vec::new();
        for (j, (stream, kind)) in self.streams.iter().zip(&self.images).enumerate() {
            let Some(kind) = kind else { continue };
            let (height, width) = kind.size();
            let compressor = match kind {
                Images::Jpegxl { .. } => json!({"id": "imagecodecs_jpegxl"}),
                Images::Training { .. } => {
                    notes.push(format!(
                        "camera{j}_rgb ({stream}): no recorded JPEG XL frames; the training copies, uncompressed"
                    ));
                    serde_json::Value::Null
                }
            };
            self.zip.json(
                &format!("data/camera{j}_rgb/.zarray"),
                &json!({"chunks": [1, height, width, 3], "compressor": compressor, "dtype": "|u1", "fill_value": 0,
                        "filters": null, "order": "C", "shape": [self.total, height, width, 3], "zarr_format": 2}),
            )?;
        }
        self.zip.json(
            "meta/episode_ends/.zarray",
            &json!({"chunks": [self.ends.len().max(1)], "compressor": null, "dtype": "<i8", "fill_value": 0,
                    "filters": null, "order": "C", "shape": [self.ends.len()], "zarr_format": 2}),
        )?;
        let bytes: Vec<u8> = self.ends.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.zip.entry("meta/episode_ends/0", &bytes)?;
        let file = self.zip.zip.finish().map_err(|e| ExportError::Io {
            path: path.to_owned(),
            action: "finishing the zip",
            source: std::io::Error::other(e.to_string()),
        })?;
        file.sync_all()
            .map_err(ExportError::io(path, "syncing the replay buffer"))?;
        notes.push(format!(
            "poses: the store's end effector in the base frame; no fps in a replay buffer (the episodes' {} Hz is in .zattrs touchline.fps)",
            selected.first().map_or(0.0, |e| e.fps)
        ));
        Ok(notes)
    }
}

async fn write_buffer(
    snapshot: &Snapshot,
    selected: &[EpisodeRecord],
    path: &Path,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
) -> Result<(u64, Vec<String>)> {
    let file = File::create(path).map_err(ExportError::io(path, "creating the replay buffer"))?;
    let streams: Vec<StreamName> = selected.first().map(|e| e.media_streams.clone()).unwrap_or_default();
    let arms = selected.first().map_or(0, |e| usize::from(e.arms));
    let mut writer = BufferWriter {
        zip: ZipOut {
            path: path.to_owned(),
            zip: zip::ZipWriter::new(file),
        },
        selected,
        images: vec![None; streams.len()],
        streams,
        robots: (0..arms).map(|_| RobotArrays::default()).collect(),
        ends: Vec::with_capacity(selected.len()),
        total: 0,
        store: snapshot.store().location().to_owned(),
        version: snapshot.version(),
    };
    for (k, e) in selected.iter().enumerate() {
        let tracks = snapshot.arm_tracks(&e.id).await?;
        writer.robots(e, &tracks)?;
        for j in 0..writer.streams.len() {
            writer.camera(snapshot, e, j, tracks.len()).await?;
        }
        writer.total += tracks.len();
        writer.ends.push(writer.total as i64);
        progress(k + 1, selected.len());
    }
    let total = writer.total as u64;
    let notes = writer.finish(path)?;
    Ok((total, notes))
}
