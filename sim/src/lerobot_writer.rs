//! TacUMI as the TouchGuide LeRobot fork records it: a LeRobotDataset v3.0 folder.

use std::path::Path;
use std::sync::Arc;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde_json::json;
use touchline_store::CollectionSystem;
use touchline_store::arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray, RecordBatch,
    StringArray, StructArray,
};
use touchline_store::arrow::buffer::OffsetBuffer;
use touchline_store::arrow::datatypes::{DataType, Field, Fields};
use touchline_transforms::{Rot6dConvention, rot6d_from_rotation};

use super::render::{encode_png, force_field, tactile_image, wrist_image};
use super::{SimulateOptions, Written, expert_for, gaussian, rng_for};
use touchline_transforms::XENSE_FLARE_FULL_OPENING_M;

use crate::error::{Result, SimError};

const FPS: f64 = 30.0;
const WRIST: (u32, u32) = (96, 128); // H, W
const TACTILE: (u32, u32) = (70, 40); // Xense 350 x 200, scaled by 1/5
const NAMES: [&str; 10] = [
    "tcp.x",
    "tcp.y",
    "tcp.z",
    "tcp.r1",
    "tcp.r2",
    "tcp.r3",
    "tcp.r4",
    "tcp.r5",
    "tcp.r6",
    "gripper.pos",
];

fn arrow_err(path: &Path, e: impl std::error::Error + Send + Sync + 'static) -> SimError {
    SimError::encode(path, "Parquet", e)
}

fn fixed_f32(values: Vec<f32>, size: i32) -> Result<FixedSizeListArray> {
    FixedSizeListArray::try_new(
        Arc::new(Field::new("element", DataType::Float32, true)),
        size,
        Arc::new(Float32Array::from(values)),
        None,
    )
    .map_err(|e| arrow_err(Path::new("<memory>"), e))
}

fn nested_force(values: Vec<f32>) -> Result<ArrayRef> {
    let inner = fixed_f32(values, 3)?;
    let mid = FixedSizeListArray::try_new(
        Arc::new(Field::new("element", inner.data_type().clone(), true)),
        20,
        Arc::new(inner),
        None,
    )
    .map_err(|e| arrow_err(Path::new("<memory>"), e))?;
    let outer = FixedSizeListArray::try_new(
        Arc::new(Field::new("element", mid.data_type().clone(), true)),
        35,
        Arc::new(mid),
        None,
    )
    .map_err(|e| arrow_err(Path::new("<memory>"), e))?;
    Ok(Arc::new(outer))
}

fn image_struct(pngs: Vec<Vec<u8>>) -> ArrayRef {
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(pngs.iter().map(Vec::as_slice)));
    let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; pngs.len()]));
    Arc::new(StructArray::new(fields, vec![bytes, paths], None))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| SimError::io(dir, e))?;
    }
    let file = std::fs::File::create(path).map_err(|e| SimError::io(path, e))?;
    let mut writer =
        parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).map_err(|e| arrow_err(path, e))?;
    writer.write(batch).map_err(|e| arrow_err(path, e))?;
    writer.close().map_err(|e| arrow_err(path, e))?;
    Ok(())
}

/// One row of `observation.state` as the fork writes it: `tcp.*` is the end effector in the
/// robot base (rot6d: the first two columns of R), `gripper.pos` the encoder normalised to
/// [0, 1] (1 = fully open).
fn state_vector(base_from_ee: &Isometry3<f64>, gripper_normalised: f64) -> [f32; 10] {
    let t = base_from_ee.translation.vector;
    let six = rot6d_from_rotation(&base_from_ee.rotation.to_rotation_matrix(), Rot6dConvention::Columns);
    [
        t.x as f32,
        t.y as f32,
        t.z as f32,
        six[0] as f32,
        six[1] as f32,
        six[2] as f32,
        six[3] as f32,
        six[4] as f32,
        six[5] as f32,
        gripper_normalised as f32,
    ]
}

#[expect(
    clippy::too_many_lines,
    reason = "writes the dataset's files top to bottom as LeRobot lays them out"
)]
pub(crate) fn write_dataset(root: &Path, options: &SimulateOptions) -> Result<Written> {
    if root.exists() {
        std::fs::remove_dir_all(root).map_err(|e| SimError::io(root, e))?;
    }
    let mut states: Vec<[f32; 10]> = Vec::new();
    let mut timestamps = Vec::new();
    let mut frame_index = Vec::new();
    let mut episode_index = Vec::new();
    let mut task_index = Vec::new();
    let mut forces = [Vec::new(), Vec::new()];
    let mut tactile = [Vec::new(), Vec::new()];
    let mut video = Vec::new();
    let mut episodes = Vec::new(); // (episode, task, length, from)
    let mut tasks: Vec<&str> = Vec::new();
    let mut e = 0i64;
    for task in &options.tasks {
        let t_index = tasks.len() as i64;
        tasks.push(task.label());
        for demo in 0..options.demos_per_task {
            let expert = expert_for(options, *task, demo);
            let mut rng = rng_for(options.seed, 1, *task, demo);
            let frames = (expert.duration_s * FPS).round() as usize + 1;
            let from = video.len() as f64 / FPS;
            for k in 0..frames {
                let state = expert.at(k as f64 / FPS);
                // Vive: ~1 mm position jitter and ~0.1 degree of rotation noise.
                let jitter = Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * 0.001;
                let wobble = UnitQuaternion::from_scaled_axis(
                    Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * 0.0017,
                );
                let measured = Isometry3::from_parts(
                    Translation3::from(state.base_from_ee.translation.vector + jitter),
                    wobble * state.base_from_ee.rotation,
                );
                // Magnetic encoder: 0.1 mm noise, normalised by the full opening and clamped
                // as `xense_flare.py` does.
                let width = state.gripper_width + 0.0001 * gaussian(&mut rng);
                let gripper = (width / XENSE_FLARE_FULL_OPENING_M).clamp(0.0, 1.0);
                states.push(state_vector(&measured, gripper));
                timestamps.push(k as f64 / FPS);
                frame_index.push(k as i64);
                episode_index.push(e);
                task_index.push(t_index);
                for ((forces, tactile), mirror) in forces.iter_mut().zip(tactile.iter_mut()).zip([1.0, -1.0]) {
                    forces.extend(force_field(&state, mirror));
                    tactile.push(encode_png(root, &tactile_image(&state, TACTILE.1, TACTILE.0, mirror))?);
                }
                video.push(wrist_image(&state, WRIST.1, WRIST.0, [200, 60 + 40 * task.index() as u8, 40]).rgb);
            }
            episodes.push((e, task.label(), frames, from));
            e += 1;
        }
    }
    let total = states.len();
    // action = the next frame's state (the last repeats), as recorded by lerobot-record.
    let actions: Vec<[f32; 10]> = (0..total)
        .filter_map(|i| {
            let same_episode = episode_index
                .get(i + 1)
                .is_some_and(|e| Some(e) == episode_index.get(i));
            states.get(if same_episode { i + 1 } else { i }).copied()
        })
        .collect();
    let flat = |rows: &[[f32; 10]]| rows.iter().flat_map(|r| r.iter().copied()).collect::<Vec<f32>>();
    let [force_left, force_right] = forces;
    let [tactile_left, tactile_right] = tactile;
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("observation.images.left_tactile", image_struct(tactile_left)),
        ("observation.images.right_tactile", image_struct(tactile_right)),
        ("observation.force.left", nested_force(force_left)?),
        ("observation.force.right", nested_force(force_right)?),
        ("observation.state", Arc::new(fixed_f32(flat(&states), 10)?)),
        ("action", Arc::new(fixed_f32(flat(&actions), 10)?)),
        (
            "timestamp",
            Arc::new(Float32Array::from_iter_values(timestamps.iter().map(|t| *t as f32))),
        ),
        ("frame_index", Arc::new(Int64Array::from(frame_index))),
        ("episode_index", Arc::new(Int64Array::from(episode_index.clone()))),
        ("index", Arc::new(Int64Array::from_iter_values(0..total as i64))),
        ("task_index", Arc::new(Int64Array::from(task_index))),
    ];
    let data = RecordBatch::try_from_iter(columns).map_err(|e| arrow_err(root, e))?;
    write_parquet(&root.join("data/chunk-000/file-000.parquet"), &data)?;
    // AV1 as LeRobot writes it by default (libsvtav1, yuv420p, g=2), encoded in process.
    let video_path = root.join("videos/observation.images.wrist_cam/chunk-000/file-000.mp4");
    touchline_video::encode_av1_mp4(
        &video_path,
        WRIST.1,
        WRIST.0,
        video.iter().map(Vec::as_slice),
        &touchline_video::EncodeOptions {
            fps: FPS as u32,
            ..Default::default()
        },
    )
    .map_err(|source| SimError::Video {
        path: video_path.clone(),
        stream: "observation.images.wrist_cam",
        source: Box::new(source),
    })?;

    let mut cumulative = 0i64;
    let mut from_index = Vec::new();
    let mut to_index = Vec::new();
    for (_, _, length, _) in &episodes {
        from_index.push(cumulative);
        cumulative += *length as i64;
        to_index.push(cumulative);
    }
    let n = episodes.len();
    let task_lists = ListArray::try_new(
        Arc::new(Field::new("element", DataType::Utf8, true)),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, n)),
        Arc::new(StringArray::from_iter_values(episodes.iter().map(|e| e.1))),
        None,
    )
    .map_err(|e| arrow_err(root, e))?;
    let zeros = || -> ArrayRef { Arc::new(Int64Array::from(vec![0i64; n])) };
    let key = "videos/observation.images.wrist_cam";
    let meta = RecordBatch::try_from_iter(vec![
        (
            "episode_index",
            Arc::new(Int64Array::from_iter_values(episodes.iter().map(|e| e.0))) as ArrayRef,
        ),
        ("tasks", Arc::new(task_lists)),
        (
            "length",
            Arc::new(Int64Array::from_iter_values(episodes.iter().map(|e| e.2 as i64))),
        ),
        ("data/chunk_index", zeros()),
        ("data/file_index", zeros()),
        ("dataset_from_index", Arc::new(Int64Array::from(from_index))),
        ("dataset_to_index", Arc::new(Int64Array::from(to_index))),
        (&format!("{key}/chunk_index"), zeros()),
        (&format!("{key}/file_index"), zeros()),
        (
            &format!("{key}/from_timestamp"),
            Arc::new(Float64Array::from_iter_values(episodes.iter().map(|e| e.3))),
        ),
        (
            &format!("{key}/to_timestamp"),
            Arc::new(Float64Array::from_iter_values(
                episodes.iter().map(|e| e.3 + e.2 as f64 / FPS),
            )),
        ),
        ("meta/episodes/chunk_index", zeros()),
        ("meta/episodes/file_index", zeros()),
    ])
    .map_err(|e| arrow_err(root, e))?;
    write_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"), &meta)?;
    let task_table = RecordBatch::try_from_iter(vec![
        (
            "task_index",
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)) as ArrayRef,
        ),
        ("task", Arc::new(StringArray::from(tasks.clone()))),
    ])
    .map_err(|e| arrow_err(root, e))?;
    write_parquet(&root.join("meta/tasks.parquet"), &task_table)?;

    let image =
        |h: u32, w: u32| json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]});
    let vector = || json!({"dtype": "float32", "shape": [10], "names": NAMES});
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": "xense_flare",
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": FPS,
        "splits": {"train": format!("0:{n}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "observation.images.wrist_cam": {
                "dtype": "video", "shape": [WRIST.0, WRIST.1, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": WRIST.0, "video.width": WRIST.1, "video.codec": "av1", "video.pix_fmt": "yuv420p",
                         "video.is_depth_map": false, "video.fps": FPS, "video.channels": 3, "has_audio": false}
            },
            "observation.images.left_tactile": image(TACTILE.0, TACTILE.1),
            "observation.images.right_tactile": image(TACTILE.0, TACTILE.1),
            "observation.force.left": {"dtype": "float32", "shape": [35, 20, 3], "names": null},
            "observation.force.right": {"dtype": "float32", "shape": [35, 20, 3], "names": null},
            "observation.state": vector(),
            "action": vector(),
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        }
    });
    let stats = json!({ "observation.state": column_stats(&states), "action": column_stats(&actions) });
    for (name, value) in [("info.json", info), ("stats.json", stats)] {
        let path = root.join("meta").join(name);
        let text = serde_json::to_string_pretty(&value).map_err(|e| SimError::encode(&path, "JSON", e))?;
        std::fs::write(&path, text).map_err(|e| SimError::io(&path, e))?;
    }
    Ok(Written {
        system: CollectionSystem::TacUmi,
        path: root.to_owned(),
        episodes: n,
    })
}

fn column_stats(rows: &[[f32; 10]]) -> serde_json::Value {
    let n = rows.len().max(1) as f64;
    let column = |j: usize| rows.iter().filter_map(move |r| r.get(j).copied().map(f64::from));
    let mean: Vec<f64> = (0..10).map(|j| column(j).sum::<f64>() / n).collect();
    json!({
        "min": (0..10).map(|j| column(j).fold(f64::INFINITY, f64::min)).collect::<Vec<_>>(),
        "max": (0..10).map(|j| column(j).fold(f64::NEG_INFINITY, f64::max)).collect::<Vec<_>>(),
        "mean": mean,
        "std": mean
            .iter()
            .enumerate()
            .map(|(j, m)| (column(j).map(|v| (v - m).powi(2)).sum::<f64>() / n).sqrt())
            .collect::<Vec<_>>(),
        "count": [rows.len()],
    })
}
