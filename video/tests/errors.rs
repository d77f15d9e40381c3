//! Bad files and missing tools: one error naming the file, never a panic.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use touchline_store::error_line;
use touchline_video::{Codec, DecodeOptions, VideoError, VideoFile};

fn fixture(relative: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../ingest/tests/fixtures")
        .join(relative)
}

const WRIST_AV1: &str = "lerobot_real/videos/observation.images.wrist_cam/chunk-000/file-000.mp4";
const H264: &str = "lerobot/v21/videos/chunk-000/observation.images.wrist_cam/episode_000000.mp4";

#[test]
fn h264_without_ffmpeg_names_the_file_the_codec_and_the_fix() {
    let video = VideoFile::open(&fixture(H264)).unwrap();
    assert_eq!(video.info().codec, Codec::H264);
    let options = DecodeOptions {
        ffmpeg: "/nonexistent/ffmpeg".into(),
        ..Default::default()
    };
    let err = video.decode(&video.frame_times()[..3], &options).unwrap_err();
    assert!(matches!(err, VideoError::FfmpegMissing { .. }), "{err}");
    let text = error_line(&err);
    for part in [
        "episode_000000.mp4",
        "H.264",
        "/nonexistent/ffmpeg",
        "apt-get install ffmpeg",
    ] {
        assert!(text.contains(part), "{part} missing: {text}");
    }
}

#[test]
fn not_an_mp4_and_truncated_mp4s_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.mp4");
    std::fs::write(&garbage, b"definitely not a video").unwrap();
    let err = VideoFile::open(&garbage).unwrap_err();
    assert!(matches!(err, VideoError::Container { .. }), "{err}");
    assert!(error_line(&err).contains("garbage.mp4"), "{err}");

    // Cut inside the media data: the sample table points past the end.
    let bytes = std::fs::read(fixture(WRIST_AV1)).unwrap();
    let cut = dir.path().join("cut.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() - 200]).unwrap();
    match VideoFile::open(&cut) {
        Err(e) => assert!(e.to_string().contains("cut.mp4"), "{e}"),
        Ok(video) => {
            let frames: Vec<_> = video
                .decode(&video.frame_times(), &DecodeOptions::default())
                .unwrap()
                .collect();
            assert!(frames.iter().any(Result::is_err), "a cut file cannot decode whole");
        }
    }
    // A directory.
    let err = VideoFile::open(dir.path()).unwrap_err();
    assert!(error_line(&err).contains(&dir.path().display().to_string()), "{err}");
}

#[test]
fn corrupt_media_data_is_an_error_not_a_wrong_frame_or_a_panic() {
    let mut bytes = std::fs::read(fixture(WRIST_AV1)).unwrap();
    let video = VideoFile::open(&fixture(WRIST_AV1)).unwrap();
    let clean: Vec<Vec<u8>> = video
        .decode(&video.frame_times(), &DecodeOptions::default())
        .unwrap()
        .map(|p| p.unwrap().to_rgb())
        .collect();
    // Overwrite the middle third of the file (mostly sample data) with noise.
    let n = bytes.len();
    for (i, b) in bytes[n / 3..2 * n / 3].iter_mut().enumerate() {
        *b = (i as u8).wrapping_mul(151).wrapping_add(7);
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("noisy.mp4");
    std::fs::write(&path, &bytes).unwrap();
    if let Ok(video) = VideoFile::open(&path)
        && let Ok(frames) = video.decode(&video.frame_times(), &DecodeOptions::default())
    {
        let decoded: Vec<_> = frames.collect();
        let all_ok = decoded.iter().all(Result::is_ok);
        if all_ok {
            let same = decoded
                .iter()
                .zip(&clean)
                .all(|(p, c)| p.as_ref().map(|p| &p.to_rgb() == c).unwrap_or(false));
            assert!(!same, "noise in the samples cannot decode to the clean frames");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    /// Any byte flipped anywhere: open and decode return, with frames or an error.
    #[test]
    fn flipped_bytes_never_panic(at in 0usize..6313, value in any::<u8>()) {
        let mut bytes = std::fs::read(fixture(WRIST_AV1)).unwrap();
        let at = at % bytes.len();
        bytes[at] = value;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flipped.mp4");
        std::fs::write(&path, &bytes).unwrap();
        if let Ok(video) = VideoFile::open(&path)
            && let Ok(frames) = video.decode(&video.frame_times(), &DecodeOptions::default()) {
                for frame in frames {
                    let _ = frame.map(|p| p.to_rgb());
                }
            }
    }
}
