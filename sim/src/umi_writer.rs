//! SLAM-UMI: raw ORB-SLAM3 output per demo and UMI replay buffers per task.

use std::fmt::Write as _;
use std::io::Write;
use std::path::Path;

use nalgebra::{Isometry3, Translation3, Vector3};
use rand::Rng;
use rand::rngs::StdRng;
use serde_json::json;
use touchline_store::CollectionSystem;
use touchline_transforms::axis_angle_from_rotation;

use super::render::wrist_image;
use super::{Expert, SimulateOptions, Task, Written, expert_for, gaussian, rng_for};

use crate::error::{Result, SimError};

const SLAM_FPS: f64 = 60.0;
const REPLAY_FPS: f64 = 59.94;
const CAMERA: u32 = 64;

/// What ORB-SLAM3 makes of an expert: a drifting estimate, outliers near surfaces, and
/// lost segments in the contact phase (feature-poor close-ups).
struct SlamObservation {
    poses: Vec<Option<Isometry3<f64>>>,
    widths: Vec<Option<f64>>,
}

fn observe(expert: &Expert, rng: &mut StdRng, fps: f64) -> SlamObservation {
    let frames = (expert.duration_s * fps).round() as usize + 1;
    let mut lost = vec![false; frames];
    for _ in 0..rng.random_range(1..=2) {
        let length = (rng.random_range(0.15..0.6) * fps) as usize;
        let start = ((rng.random_range(0.35..0.65) * expert.duration_s) * fps) as usize;
        for flag in lost.iter_mut().skip(start).take(length) {
            *flag = true;
        }
    }
    let mut drift = Vector3::zeros();
    let step = 0.015 / (expert.duration_s * fps).sqrt();
    let mut poses = Vec::with_capacity(frames);
    let mut widths = Vec::with_capacity(frames);
    for (k, lost) in lost.iter().enumerate() {
        let state = expert.at(k as f64 / fps);
        drift += Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * step;
        let mut position = state.base_from_ee.translation.vector
            + drift
            + Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * 0.002;
        if state.contact > 0.2 && rng.random_bool(0.04) {
            let direction = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)).normalize();
            position += direction * rng.random_range(0.02..0.04);
        }
        poses.push((!lost).then(|| Isometry3::from_parts(Translation3::from(position), state.base_from_ee.rotation)));
        // ArUco gripper width: ~2.5 mm noise, tags missed now and then.
        widths.push((!rng.random_bool(0.08)).then(|| state.gripper_width + 0.0025 * gaussian(rng)));
    }
    SlamObservation { poses, widths }
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(|e| SimError::io(path, e))
}

pub(crate) fn write_raw_demo(dir: &Path, options: &SimulateOptions, task: Task, demo: usize) -> Result<Written> {
    std::fs::create_dir_all(dir).map_err(|e| SimError::io(dir, e))?;
    let expert = expert_for(options, task, demo);
    let mut rng = rng_for(options.seed, 2, task, demo);
    let observed = observe(&expert, &mut rng, SLAM_FPS);
    let mut trajectory = String::from("frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n");
    let mut widths = String::from("frame_idx,timestamp,width\n");
    for (k, (pose, width)) in observed.poses.iter().zip(&observed.widths).enumerate() {
        let t = k as f64 / SLAM_FPS;
        let line = match pose {
            Some(p) => {
                let (v, q) = (p.translation.vector, p.rotation.quaternion());
                format!(
                    "{k},{t:.6},OK,false,{},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9}",
                    k % 15 == 0,
                    v.x,
                    v.y,
                    v.z,
                    q.i,
                    q.j,
                    q.k,
                    q.w
                )
            }
            None => format!("{k},{t:.6},LOST,true,false,0,0,0,0,0,0,0"),
        };
        let _ = writeln!(trajectory, "{line}");
        match width {
            Some(w) => {
                let _ = writeln!(widths, "{k},{t:.6},{w:.5}");
            }
            None => {
                let _ = writeln!(widths, "{k},{t:.6},");
            }
        }
    }
    write_text(&dir.join("camera_trajectory.csv"), &trajectory)?;
    write_text(&dir.join("gripper_width.csv"), &widths)?;
    write_text(
        &dir.join("touchline.json"),
        &json!({"task": task.label(), "operator": "simulator", "success": true}).to_string(),
    )?;
    Ok(Written {
        system: CollectionSystem::SlamUmi,
        path: dir.to_owned(),
        episodes: 1,
    })
}

struct ZipOut {
    path: std::path::PathBuf,
    zip: zip::ZipWriter<std::fs::File>,
}

impl ZipOut {
    fn entry(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        // zarr's ZipStore writes uncompressed entries.
        let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
        self.zip
            .start_file(name, options)
            .map_err(|e| SimError::encode(&self.path, "zip", e))?;
        self.zip.write_all(bytes).map_err(|e| SimError::io(&self.path, e))
    }

    fn array(
        &mut self,
        name: &str,
        shape: &[usize],
        chunks: &[usize],
        dtype: &str,
        compressor: serde_json::Value,
    ) -> Result<()> {
        let meta = json!({"chunks": chunks, "compressor": compressor, "dtype": dtype, "fill_value": 0, "filters": null, "order": "C", "shape": shape, "zarr_format": 2});
        self.entry(&format!("{name}/.zarray"), meta.to_string().as_bytes())
    }
}

fn blosc_meta() -> serde_json::Value {
    json!({"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 0, "blocksize": 0})
}

/// One replay buffer per task, as UMI's pipeline leaves it: SLAM gaps cut out (pieces under
/// 24 frames dropped), 59.94 fps, JPEG XL camera frames.
#[expect(
    clippy::too_many_lines,
    reason = "writes one replay buffer top to bottom as UMI lays it out"
)]
pub(crate) fn write_replay_buffer(path: &Path, options: &SimulateOptions, task: Task) -> Result<Written> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| SimError::io(dir, e))?;
    }
    let file = std::fs::File::create(path).map_err(|e| SimError::io(path, e))?;
    let mut out = ZipOut {
        path: path.to_owned(),
        zip: zip::ZipWriter::new(file),
    };
    let mut pos: Vec<f32> = Vec::new();
    let mut rot: Vec<f32> = Vec::new();
    let mut width: Vec<f32> = Vec::new();
    let mut images: Vec<Vec<u8>> = Vec::new();
    let mut ends: Vec<i64> = Vec::new();
    // Demos of the buffer are other takes than the raw ones (demo numbers after them).
    for demo in options.demos_per_task..2 * options.demos_per_task {
        let expert = expert_for(options, task, demo);
        let mut rng = rng_for(options.seed, 3, task, demo);
        let observed = observe(&expert, &mut rng, REPLAY_FPS);
        let mut piece: Vec<usize> = Vec::new();
        let flush = |piece: &mut Vec<usize>,
                     ends: &mut Vec<i64>,
                     pos: &mut Vec<f32>,
                     rot: &mut Vec<f32>,
                     width: &mut Vec<f32>,
                     images: &mut Vec<Vec<u8>>|
         -> Result<()> {
            if piece.len() >= 24 {
                let mut last_width = 0.08;
                for &k in piece.iter() {
                    let Some(p) = observed.poses.get(k).copied().flatten() else {
                        continue;
                    };
                    pos.extend(p.translation.vector.iter().map(|v| *v as f32));
                    rot.extend(axis_angle_from_rotation(&p.rotation).iter().map(|v| *v as f32));
                    last_width = observed.widths.get(k).copied().flatten().unwrap_or(last_width);
                    width.push(last_width as f32);
                    let frame = wrist_image(
                        &expert.at(k as f64 / REPLAY_FPS),
                        CAMERA,
                        CAMERA,
                        [200, 60 + 40 * task as u8, 40],
                    );
                    images.push(encode_jxl(path, CAMERA, CAMERA, &frame.rgb)?);
                }
                ends.push(pos.len() as i64 / 3);
            }
            piece.clear();
            Ok(())
        };
        for (k, pose) in observed.poses.iter().enumerate() {
            if pose.is_some() {
                piece.push(k);
            } else {
                flush(&mut piece, &mut ends, &mut pos, &mut rot, &mut width, &mut images)?;
            }
        }
        flush(&mut piece, &mut ends, &mut pos, &mut rot, &mut width, &mut images)?;
    }
    let n = images.len();
    out.entry(".zgroup", br#"{"zarr_format": 2}"#)?;
    out.entry(
        ".zattrs",
        json!({"task": task.label(), "operator": "simulator"})
            .to_string()
            .as_bytes(),
    )?;
    out.entry("meta/.zgroup", br#"{"zarr_format": 2}"#)?;
    out.entry("data/.zgroup", br#"{"zarr_format": 2}"#)?;
    out.array(
        "meta/episode_ends",
        &[ends.len()],
        &[ends.len().max(1)],
        "<i8",
        serde_json::Value::Null,
    )?;
    out.entry(
        "meta/episode_ends/0",
        &ends.iter().flat_map(|e| e.to_le_bytes()).collect::<Vec<_>>(),
    )?;
    let lowdim: [(&str, &[f32], usize); 3] = [
        ("robot0_eef_pos", &pos, 3),
        ("robot0_eef_rot_axis_angle", &rot, 3),
        ("robot0_gripper_width", &width, 1),
    ];
    for (name, values, cols) in lowdim {
        out.array(
            &format!("data/{name}"),
            &[n, cols],
            &[n.max(1), cols],
            "<f4",
            blosc_meta(),
        )?;
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        out.entry(&format!("data/{name}/0.0"), &blosc_uncompressed(&bytes, 4))?;
    }
    let c = CAMERA as usize;
    out.array(
        "data/camera0_rgb",
        &[n, c, c, 3],
        &[1, c, c, 3],
        "|u1",
        json!({"id": "imagecodecs_jpegxl", "level": 100, "lossless": true}),
    )?;
    for (k, image) in images.iter().enumerate() {
        out.entry(&format!("data/camera0_rgb/{k}.0.0.0"), image)?;
    }
    out.zip.finish().map_err(|e| SimError::encode(path, "zip", e))?;
    Ok(Written {
        system: CollectionSystem::SlamUmi,
        path: path.to_owned(),
        episodes: ends.len(),
    })
}
/// Encodes an RGB image losslessly as JPEG XL, as UMI's replay buffers hold them.
fn encode_jxl(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>> {
    use zune_core::bit_depth::BitDepth;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::EncoderOptions;
    let options = EncoderOptions::new(width as usize, height as usize, ColorSpace::RGB, BitDepth::Eight);
    let mut out = Vec::new();
    zune_jpegxl::JxlSimpleEncoder::new(rgb, options)
        .encode(&mut out)
        .map_err(|e| SimError::encode(path, "JPEG XL image", format!("{e:?}")))?;
    Ok(out)
}

/// A Blosc 1 frame holding `data` uncompressed (the memcpyed flag, which every Blosc reader
/// accepts; zarr's Blosc codec writes such frames where compression does not pay): version
/// 2, format 1, flags, type size, then the uncompressed size, block size and frame size
/// (little-endian u32s) and the bytes. The simulator has no Blosc compressor.
fn blosc_uncompressed(data: &[u8], typesize: u8) -> Vec<u8> {
    const HEADER: u32 = 16;
    const MEMCPYED: u8 = 0x02;
    const DONT_SPLIT: u8 = 0x10;
    let size = data.len() as u32;
    let mut frame = Vec::with_capacity(HEADER as usize + data.len());
    frame.extend_from_slice(&[2, 1, MEMCPYED | DONT_SPLIT, typesize]);
    frame.extend_from_slice(&size.to_le_bytes());
    frame.extend_from_slice(&size.max(1).to_le_bytes());
    frame.extend_from_slice(&(size + HEADER).to_le_bytes());
    frame.extend_from_slice(data);
    frame
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_blosc_frame_is_what_ingests_reader_decodes() {
        let data: Vec<u8> = (0..=255u8).cycle().take(1000).collect();
        let frame = blosc_uncompressed(&data, 4);
        assert_eq!(touchline_ingest::blosc::decompress(&frame).ok(), Some(data));
        assert_eq!(
            touchline_ingest::blosc::decompress(&blosc_uncompressed(&[], 1)).ok(),
            Some(Vec::new())
        );
    }
}
