//! The in-process AV1 decoder against FFmpeg (libdav1d) on videos written by the real
//! `lerobot` library (ingest/tests/fixtures/lerobot_real; references made by
//! tests/fixtures/ffmpeg/generate.py), and, where FFmpeg is installed, on the encoder's own
//! output.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use touchline_video::{Codec, DecodeOptions, Picture, VideoFile, YuvFrame};

/// Largest per-channel difference from FFmpeg's rgb24 allowed, and the largest mean. FFmpeg's
/// unscaled yuv420p -> rgb24 path rounds its coefficients to fewer bits than ours.
const RGB_MAX_DIFF: i32 = 3;
const RGB_MEAN_DIFF: f64 = 1.5;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn reference(stream: &str) -> (serde_json::Value, image::RgbImage) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ffmpeg");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{stream}.json"))).unwrap()).unwrap();
    let png = image::open(dir.join(format!("{stream}.rgb.png"))).unwrap().to_rgb8();
    (json, png)
}

fn yuv_sha(frame: &YuvFrame) -> String {
    let mut hasher = Sha256::new();
    hasher.update(&frame.y);
    hasher.update(&frame.u);
    hasher.update(&frame.v);
    hex::encode(hasher.finalize())
}

fn yuv(picture: &Picture) -> &YuvFrame {
    match picture {
        Picture::Yuv(f) => f,
        Picture::Rgb { .. } => panic!("AV1 should decode in process"),
    }
}

#[test]
fn av1_frames_equal_ffmpeg_libdav1d_byte_for_byte() {
    for stream in ["wrist_cam", "left_tactile", "right_tactile"] {
        let (json, png) = reference(stream);
        let path = root().join(json["video"].as_str().unwrap());
        let video = VideoFile::open(&path).unwrap();
        let info = video.info();
        assert_eq!(info.codec, Codec::Av1);
        let (w, h, n) = (
            json["width"].as_u64().unwrap() as u32,
            json["height"].as_u64().unwrap() as u32,
            json["frames"].as_u64().unwrap() as usize,
        );
        assert_eq!((info.width, info.height, info.frames), (w, h, n), "{stream}");
        let options = DecodeOptions {
            threads: 2,
            ..Default::default()
        };
        let frames: Vec<Picture> = video
            .decode(&video.frame_times(), &options)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(frames.len(), n);
        let expected = json["yuv420p_sha256"].as_array().unwrap();
        let (mut worst, mut total, mut count) = (0i32, 0f64, 0f64);
        for (k, picture) in frames.iter().enumerate() {
            assert_eq!(
                yuv_sha(yuv(picture)),
                expected[k].as_str().unwrap(),
                "{stream} frame {k}"
            );
            let rgb = picture.to_rgb();
            let reference = &png.as_raw()[k * (w * h * 3) as usize..(k + 1) * (w * h * 3) as usize];
            for (a, b) in rgb.iter().zip(reference) {
                let d = (i32::from(*a) - i32::from(*b)).abs();
                worst = worst.max(d);
                total += f64::from(d);
                count += 1.0;
            }
        }
        let mean = total / count;
        let _ = writeln!(
            std::io::stderr(),
            "{stream}: YUV identical to FFmpeg's libdav1d on {n} frames; RGB max diff {worst}, mean {mean:.3}"
        );
        assert!(
            worst <= RGB_MAX_DIFF && mean <= RGB_MEAN_DIFF,
            "{stream}: max {worst}, mean {mean}"
        );
    }
}

#[test]
fn seeking_to_an_episode_decodes_only_its_frames_and_the_same_pixels() {
    // The second episode starts at from_timestamp 0.4 s (frame 12): decoding starts at the
    // keyframe before it and yields exactly frames 12..24.
    let (json, _) = reference("wrist_cam");
    let video = VideoFile::open(&root().join(json["video"].as_str().unwrap())).unwrap();
    let times: Vec<f64> = (0..12).map(|k| 0.4 + k as f64 / 30.0).collect();
    let frames: Vec<Picture> = video
        .decode(&times, &DecodeOptions::default())
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let expected = json["yuv420p_sha256"].as_array().unwrap();
    for (k, picture) in frames.iter().enumerate() {
        assert_eq!(
            yuv_sha(yuv(picture)),
            expected[12 + k].as_str().unwrap(),
            "frame {}",
            12 + k
        );
        assert!((picture.pts_s() - times[k]).abs() < 1e-4);
    }
    // An odd frame alone (its keyframe is the one before it).
    let one: Vec<Picture> = video
        .decode(&[7.0 / 30.0], &DecodeOptions::default())
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(yuv_sha(yuv(&one[0])), expected[7].as_str().unwrap());
}

#[test]
fn scattered_frames_skip_the_samples_between_them_and_decode_the_same_pixels() {
    // lerobot's statistics sample frames spread over an episode: each decodes from its own
    // keyframe (these files have one every second frame), not through every sample between.
    let (json, _) = reference("wrist_cam");
    let video = VideoFile::open(&root().join(json["video"].as_str().unwrap())).unwrap();
    let expected = json["yuv420p_sha256"].as_array().unwrap();
    let wanted = [1usize, 5, 6, 11, 17, 22];
    let times: Vec<f64> = wanted.iter().map(|&k| k as f64 / 30.0).collect();
    for threads in [1, 2] {
        let options = DecodeOptions {
            threads,
            ..Default::default()
        };
        let mut frames = video.decode(&times, &options).unwrap();
        let mut got = Vec::new();
        for picture in frames.by_ref() {
            got.push(yuv_sha(yuv(&picture.unwrap())));
        }
        let want: Vec<&str> = wanted.iter().map(|&k| expected[k].as_str().unwrap()).collect();
        assert_eq!(got, want, "threads {threads}");
        // Frames 0..=22 are 23 samples; the keyframes before 1, 5, 11, 17, 22 and the frames
        // themselves are at most 11 (more only where the decoder asked ahead for its threads).
        assert!(
            frames.samples_read() < 23,
            "threads {threads}: read {}",
            frames.samples_read()
        );
    }
}

#[cfg(feature = "encode")]
#[test]
fn the_encoders_files_decode_the_same_in_ffmpeg() {
    if !touchline_testkit::ffmpeg_or_notice("the_encoders_files_decode_the_same_in_ffmpeg") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mp4");
    let (w, h) = (48u32, 32u32);
    let frames: Vec<Vec<u8>> = (0..9u32)
        .map(|k| {
            (0..w * h)
                .flat_map(|i| [((i % w) * 5 + k * 9) as u8, ((i / w) * 7) as u8, 90])
                .collect()
        })
        .collect();
    let report = touchline_video::encode_av1_mp4(
        &path,
        w,
        h,
        frames.iter().map(Vec::as_slice),
        &touchline_video::EncodeOptions::default(),
    )
    .unwrap();
    assert_eq!((report.frames, report.keyframes), (9, 5), "a keyframe every 2 frames");
    let video = VideoFile::open(&path).unwrap();
    let ours: Vec<Vec<u8>> = video
        .decode(&video.frame_times(), &DecodeOptions::default())
        .unwrap()
        .map(|p| p.unwrap().to_rgb())
        .collect();
    let theirs: Vec<Vec<u8>> = video
        .decode(
            &video.frame_times(),
            &DecodeOptions {
                force_ffmpeg: true,
                ..Default::default()
            },
        )
        .unwrap()
        .map(|p| p.unwrap().to_rgb())
        .collect();
    assert_eq!(ours.len(), 9);
    assert_eq!(theirs.len(), 9);
    for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (i32::from(*x) - i32::from(*y)).abs())
            .max()
            .unwrap();
        assert!(worst <= RGB_MAX_DIFF, "frame {k}: max diff {worst}");
        // And the codec kept the picture: within the quantiser's error of the input.
        let err = a
            .iter()
            .zip(&frames[k])
            .map(|(x, y)| f64::from((i32::from(*x) - i32::from(*y)).abs()))
            .sum::<f64>()
            / a.len() as f64;
        assert!(err < 6.0, "frame {k}: mean error {err} against the input");
    }
}
