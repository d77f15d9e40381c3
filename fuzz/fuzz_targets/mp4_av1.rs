#![no_main]
//! Arbitrary bytes as an MP4 file never panic the demuxer or the AV1 decoder.
use std::io::Write;

use libfuzzer_sys::fuzz_target;
use touchline_video::{DecodeOptions, VideoFile};

fuzz_target!(|data: &[u8]| {
    let Ok(mut file) = tempfile::NamedTempFile::new() else {
        return;
    };
    if file.write_all(data).is_err() {
        return;
    }
    let Ok(video) = VideoFile::open(file.path()) else {
        return;
    };
    let options = DecodeOptions {
        threads: 1,
        ffmpeg: "/nonexistent".into(),
        ..Default::default()
    };
    if let Ok(frames) = video.decode(&video.frame_times(), &options) {
        for frame in frames.take(64) {
            let _ = frame.map(|p| p.to_rgb());
        }
    }
});
