//! AV1 encoding into MP4 (the simulator's videos, exports without a kept stream): rav1e for
//! the bitstream, [`Mp4Writer`] for the boxes. The file looks like what LeRobot's `encode_video_frames` writes through FFmpeg and
//! libsvtav1: one `av01` track, yuv420p (BT.601, limited range), a keyframe every `gop`
//! frames (LeRobot's `g=2`), constant frame rate.

use std::path::{Path, PathBuf};

use mp4_atom::{Av01, Av1c, Colr, Encode, Visual};
use rav1e::color::{ColorDescription, ColorPrimaries, MatrixCoefficients, PixelRange, TransferCharacteristics};
use rav1e::prelude::{
    ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, FrameType, Rational, SpeedSettings,
};

use crate::demux::EncodedSample;
use crate::error::{Result, VideoError};
use crate::mux::{Mp4Writer, TrackFormat};
use crate::yuv::{rgb_to_yuv420, rgb_to_yuv444};

/// How to encode.
#[derive(Debug, Clone)]
pub struct EncodeOptions {
    /// Frame rate written into the file.
    pub fps: u32,
    /// Frames per group of pictures (LeRobot's default `g` is 2).
    pub gop: u64,
    /// rav1e speed preset, 0 (slowest) ..= 10 (fastest).
    pub speed: u8,
    /// Base quantizer, 0 ..= 255.
    pub quantizer: usize,
    /// Encoder threads (0: rayon's default).
    pub threads: usize,
    /// 4:4:4 chroma (AV1's High profile, `yuv444p`) instead of 4:2:0 (`yuv420p`, what
    /// LeRobot's encoder writes): colour edges a pixel wide survive, at about twice the bytes.
    pub full_chroma: bool,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            fps: 30,
            gop: 2,
            speed: 10,
            quantizer: 80,
            threads: 1,
            full_chroma: false,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodeReport {
    /// Frames written.
    pub frames: usize,
    /// Of them keyframes.
    pub keyframes: usize,
    /// Size of the file.
    pub bytes: u64,
}

/// MP4 timescale: FFmpeg's choice for 30 fps (512 ticks a frame).
fn timescale(fps: u32) -> u32 {
    fps.saturating_mul(512)
}

fn encode_error(path: &Path, reason: impl std::fmt::Display) -> VideoError {
    VideoError::Encode {
        path: path.to_owned(),
        reason: reason.to_string(),
    }
}

/// Drops temporal-delimiter OBUs (AV1-ISOBMFF: samples carry none).
fn strip_temporal_delimiters(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len());
    let mut rest = data;
    while let Some(&header) = rest.first() {
        let obu_type = (header >> 3) & 0x0f;
        let has_extension = header & 0x04 != 0;
        let has_size = header & 0x02 != 0;
        let mut at = 1 + usize::from(has_extension);
        if !has_size || rest.len() < at {
            out.extend_from_slice(rest); // no size field: the OBU runs to the end
            break;
        }
        let (mut size, mut shift) = (0usize, 0u32);
        while let Some(&byte) = rest.get(at) {
            size |= usize::from(byte & 0x7f) << shift;
            at += 1;
            shift += 7;
            if byte & 0x80 == 0 || shift > 56 {
                break;
            }
        }
        let (obu, tail) = rest.split_at((at + size).min(rest.len()));
        if obu_type != 2 {
            out.extend_from_slice(obu);
        }
        rest = tail;
    }
    out
}

/// Encodes RGB24 frames of `width` x `height` (even sizes) into an AV1 MP4 at `path`.
pub fn encode_av1_mp4<'a>(
    path: &Path,
    width: u32,
    height: u32,
    frames: impl IntoIterator<Item = &'a [u8]>,
    options: &EncodeOptions,
) -> Result<EncodeReport> {
    let mut encoder = Av1Encoder::create(path, width, height, options)?;
    for rgb in frames {
        encoder.push_rgb(rgb)?;
    }
    encoder.finish()
}

/// An AV1 MP4 file being encoded frame by frame: for a caller whose frames arrive in pieces
/// (an export writes many episodes into one file), and one that moves the encoder between
/// threads between pieces. [`Av1Encoder::push_rgb`] shows frame `k` at `k / fps` seconds;
/// [`Av1Encoder::push_rgb_at`] at a time of the caller's (a recorded clock).
pub struct Av1Encoder {
    path: PathBuf,
    context: Context<u8>,
    writer: Mp4Writer,
    width: usize,
    height: usize,
    full_chroma: bool,
    /// Ticks a frame lasts in the track's timescale.
    delta: u32,
    sent: usize,
    keyframes: usize,
    /// Presentation times of the frames sent and not yet out of the encoder.
    pending: std::collections::VecDeque<i64>,
    /// Presentation time of the last frame sent.
    last_pts: Option<i64>,
}

impl std::fmt::Debug for Av1Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Av1Encoder")
            .field("path", &self.path)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("sent", &self.sent)
            .finish_non_exhaustive()
    }
}

impl Av1Encoder {
    /// Configures rav1e for `width` x `height` (even sizes) and creates `path` with the
    /// sample entry the sequence header gives.
    pub fn create(path: &Path, width: u32, height: u32, options: &EncodeOptions) -> Result<Self> {
        if width == 0
            || height == 0
            || !width.is_multiple_of(2)
            || !height.is_multiple_of(2)
            || width > 8192
            || height > 8192
        {
            return Err(encode_error(
                path,
                format!("{width} x {height}: sizes must be even, 2 ..= 8192"),
            ));
        }
        if options.fps == 0 {
            return Err(encode_error(path, "fps 0"));
        }
        let encoder = EncoderConfig {
            width: width as usize,
            height: height as usize,
            bit_depth: 8,
            chroma_sampling: if options.full_chroma {
                ChromaSampling::Cs444
            } else {
                ChromaSampling::Cs420
            },
            pixel_range: PixelRange::Limited,
            color_description: Some(ColorDescription {
                color_primaries: ColorPrimaries::BT709,
                transfer_characteristics: TransferCharacteristics::BT709,
                matrix_coefficients: MatrixCoefficients::BT601,
            }),
            time_base: Rational::new(1, u64::from(options.fps)),
            min_key_frame_interval: options.gop.max(1),
            max_key_frame_interval: options.gop.max(1),
            low_latency: true,
            quantizer: options.quantizer.min(255),
            speed_settings: SpeedSettings::from_preset(options.speed.min(10)),
            ..Default::default()
        };
        let config = Config::new().with_encoder_config(encoder).with_threads(options.threads);
        let context: Context<u8> = config.new_context().map_err(|e| encode_error(path, e))?;
        let sample_entry = av01_entry(path, &context, width, height, options.full_chroma)?;
        let ticks = timescale(options.fps);
        let writer = Mp4Writer::create(
            path,
            TrackFormat {
                sample_entry,
                timescale: ticks,
                width,
                height,
            },
        )?;
        Ok(Av1Encoder {
            path: path.to_owned(),
            context,
            writer,
            width: width as usize,
            height: height as usize,
            full_chroma: options.full_chroma,
            delta: ticks / options.fps,
            sent: 0,
            keyframes: 0,
            pending: std::collections::VecDeque::new(),
            last_pts: None,
        })
    }

    /// Frames sent so far.
    pub fn frames(&self) -> usize {
        self.sent
    }

    /// Ticks a second of the track (`fps * 512`, as FFmpeg chooses).
    pub fn timescale(&self) -> u32 {
        self.writer.format().timescale
    }

    /// Where the file's timeline ends so far: the last frame's time plus one frame at the
    /// nominal rate (0 before the first frame), in the track's timescale.
    pub fn end_pts(&self) -> i64 {
        self.last_pts.map_or(0, |p| p + i64::from(self.delta))
    }

    /// Bytes written so far (the encoder holds a few frames back until `finish`).
    pub fn bytes(&self) -> u64 {
        self.writer.bytes()
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Encodes the next frame (`width * height * 3` bytes of RGB24), shown one frame at the
    /// nominal rate after the last.
    pub fn push_rgb(&mut self, rgb: &[u8]) -> Result<()> {
        self.push_rgb_at(rgb, self.end_pts())
    }

    /// Encodes the next frame, shown at `pts` (the track's timescale): after the last frame's
    /// time, and at 0 for the file's first frame (an MP4's timeline starts at its first sample).
    pub fn push_rgb_at(&mut self, rgb: &[u8], pts: i64) -> Result<()> {
        match self.last_pts {
            None if pts != 0 => {
                return Err(encode_error(&self.path, format!("the first frame at {pts}, not 0")));
            }
            Some(last) if pts <= last => {
                return Err(encode_error(
                    &self.path,
                    format!("frame {} at {pts}, not after the last frame's {last}", self.sent),
                ));
            }
            _ => {}
        }
        let (w, h) = (self.width, self.height);
        if rgb.len() != w * h * 3 {
            return Err(encode_error(
                &self.path,
                format!(
                    "frame {}: {} bytes, expected {} ({w} x {h} RGB)",
                    self.sent,
                    rgb.len(),
                    w * h * 3
                ),
            ));
        }
        let (y, u, v, chroma_width) = if self.full_chroma {
            let (y, u, v) = rgb_to_yuv444(w, h, rgb);
            (y, u, v, w)
        } else {
            let (y, u, v) = rgb_to_yuv420(w, h, rgb);
            (y, u, v, w.div_ceil(2))
        };
        let mut frame = self.context.new_frame();
        frame.planes[0].copy_from_raw_u8(&y, w, 1);
        frame.planes[1].copy_from_raw_u8(&u, chroma_width, 1);
        frame.planes[2].copy_from_raw_u8(&v, chroma_width, 1);
        self.context
            .send_frame(frame)
            .map_err(|e| encode_error(&self.path, e))?;
        self.pending.push_back(pts);
        self.last_pts = Some(pts);
        self.sent += 1;
        self.write_packets(false)
    }

    /// Flushes the encoder, writes `moov`, and says what the file holds.
    pub fn finish(mut self) -> Result<EncodeReport> {
        self.context.flush();
        self.write_packets(true)?;
        let frames_out = self.writer.samples();
        if frames_out != self.sent {
            return Err(encode_error(
                &self.path,
                format!("{} frames in, {frames_out} packets out", self.sent),
            ));
        }
        let keyframes = self.keyframes;
        let bytes = self.writer.finish()?;
        Ok(EncodeReport {
            frames: frames_out,
            keyframes,
            bytes,
        })
    }

    /// Moves the packets the encoder has ready into the file (no reordering: `low_latency`,
    /// so the n-th packet is the n-th frame).
    fn write_packets(&mut self, flushing: bool) -> Result<()> {
        loop {
            match self.context.receive_packet() {
                Ok(packet) => {
                    let key = packet.frame_type == FrameType::KEY;
                    self.keyframes += usize::from(key);
                    let Some(at) = self.pending.pop_front() else {
                        return Err(encode_error(&self.path, "a packet for no frame sent"));
                    };
                    self.writer.push(&EncodedSample {
                        data: strip_temporal_delimiters(&packet.data),
                        dts: at,
                        pts: at,
                        duration: self.delta,
                        sync: key,
                    })?;
                }
                Err(EncoderStatus::Encoded) => {}
                Err(EncoderStatus::NeedMoreData) if !flushing => return Ok(()),
                Err(EncoderStatus::LimitReached | EncoderStatus::NeedMoreData) => return Ok(()),
                Err(e) => return Err(encode_error(&self.path, e)),
            }
        }
    }
}

/// The `av01` sample entry of what `context` encodes: the sequence header goes into `av1C`
/// (available from the configuration alone, before any frame).
fn av01_entry(path: &Path, context: &Context<u8>, width: u32, height: u32, full_chroma: bool) -> Result<Vec<u8>> {
    let config_obus = context.container_sequence_header();
    let av01 = Av01 {
        visual: Visual {
            data_reference_index: 1,
            width: width as u16,
            height: height as u16,
            horizresolution: 72.into(),
            vertresolution: 72.into(),
            frame_count: 1,
            compressor: "".into(),
            depth: 24,
        },
        av1c: Av1c {
            // High profile for 4:4:4 8-bit, Main for 4:2:0.
            seq_profile: u8::from(full_chroma),
            seq_level_idx_0: config_obus.get(1).map(|b| b & 0x1f).unwrap_or(31),
            seq_tier_0: false,
            high_bitdepth: false,
            twelve_bit: false,
            monochrome: false,
            chroma_subsampling_x: !full_chroma,
            chroma_subsampling_y: !full_chroma,
            chroma_sample_position: 0,
            initial_presentation_delay: None,
            config_obus: config_obus.get(4..).map(<[u8]>::to_vec).unwrap_or_default(),
        },
        colr: Some(Colr::Nclx {
            colour_primaries: 1,
            transfer_characteristics: 1,
            matrix_coefficients: 6,
            full_range_flag: false,
        }),
        ..Default::default()
    };
    let mut sample_entry = Vec::new();
    av01.encode(&mut sample_entry).map_err(|e| encode_error(path, e))?;
    Ok(sample_entry)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporal_delimiters_are_dropped_and_other_obus_kept() {
        // TD (type 2, size 0), then a sequence header (type 1) of 3 bytes.
        let data = [0x12, 0x00, 0x0a, 0x03, 1, 2, 3];
        assert_eq!(strip_temporal_delimiters(&data), vec![0x0a, 0x03, 1, 2, 3]);
        // Truncated size field: kept as is, no panic.
        assert_eq!(strip_temporal_delimiters(&[0x0a, 0x85]), vec![0x0a, 0x85]);
    }

    fn frames(n: usize) -> Vec<Vec<u8>> {
        (0..n)
            .map(|k| (0..32 * 16 * 3).map(|i| ((i * 7 + k * 29) % 251) as u8).collect())
            .collect()
    }

    #[test]
    fn an_encoder_fed_in_pieces_on_other_threads_writes_the_file_of_one_call() {
        let dir = tempfile::tempdir().unwrap();
        let frames = frames(7);
        let options = EncodeOptions::default();
        let whole = dir.path().join("whole.mp4");
        encode_av1_mp4(&whole, 32, 16, frames.iter().map(Vec::as_slice), &options).unwrap();
        let pieces = dir.path().join("pieces.mp4");
        let mut encoder = Av1Encoder::create(&pieces, 32, 16, &options).unwrap();
        for piece in frames.chunks(3) {
            let piece = piece.to_vec();
            // Moved to another thread and back, as an export does between episodes.
            encoder = std::thread::spawn(move || {
                for f in &piece {
                    encoder.push_rgb(f).unwrap();
                }
                encoder
            })
            .join()
            .unwrap();
        }
        assert_eq!(encoder.end_pts(), 7 * 512);
        let report = encoder.finish().unwrap();
        assert_eq!(report.frames, 7);
        assert_eq!(std::fs::read(&whole).unwrap(), std::fs::read(&pieces).unwrap());
    }

    #[test]
    fn full_chroma_keeps_a_one_pixel_colour_stripe_that_4_2_0_smears() {
        // Red and blue columns one pixel wide: 4:2:0 averages them into one chroma sample.
        let (w, h) = (32usize, 16usize);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| if i % 2 == 0 { [200, 30, 30] } else { [30, 30, 200] })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let psnr = |full_chroma: bool| {
            let path = dir.path().join(format!("stripes-{full_chroma}.mp4"));
            let options = EncodeOptions {
                quantizer: 20,
                full_chroma,
                ..Default::default()
            };
            encode_av1_mp4(&path, w as u32, h as u32, [rgb.as_slice(); 2], &options).unwrap();
            let video = crate::VideoFile::open(&path).unwrap();
            let picture = video
                .decode(&[0.0], &crate::DecodeOptions::default())
                .unwrap()
                .next()
                .unwrap()
                .unwrap();
            let back = picture.to_rgb();
            let mse: f64 = back
                .iter()
                .zip(&rgb)
                .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                .sum::<f64>()
                / rgb.len() as f64;
            10.0 * (255.0f64 * 255.0 / mse.max(1e-9)).log10()
        };
        let (full, sub) = (psnr(true), psnr(false));
        assert!(full >= 40.0, "4:4:4 {full:.1} dB");
        assert!(
            sub < 30.0,
            "4:2:0 {sub:.1} dB: the stripes should not survive subsampling"
        );
    }

    #[test]
    fn frames_at_recorded_times_are_shown_then_and_times_that_step_back_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("clock.mp4");
        let frames = frames(4);
        let mut encoder = Av1Encoder::create(&path, 32, 16, &EncodeOptions::default()).unwrap();
        assert!(encoder.push_rgb_at(&frames[0], 5).is_err(), "a file starts at 0");
        // A recorded clock with jitter and a dropped frame.
        let times: [i64; 4] = [0, 530, 1500, 2040];
        for (f, t) in frames.iter().zip(times) {
            encoder.push_rgb_at(f, t).unwrap();
        }
        let refused = encoder.push_rgb_at(&frames[0], 2040).unwrap_err();
        assert!(refused.to_string().contains("not after"), "{refused}");
        encoder.finish().unwrap();
        let video = crate::VideoFile::open(&path).unwrap();
        let want: Vec<f64> = times.iter().map(|t| *t as f64 / f64::from(30 * 512)).collect();
        assert_eq!(video.frame_times(), want);
    }
}
