//! AV1 encoding into MP4 (the simulator's videos, exports without a kept stream): rav1e for
//! the bitstream, [`Mp4Writer`] for the boxes. The file looks like what LeRobot's `encode_video_frames` writes through FFmpeg and
//! libsvtav1: one `av01` track, yuv420p (BT.601, limited range), a keyframe every `gop`
//! frames (LeRobot's `g=2`), constant frame rate.

use std::path::{Path, PathBuf};

use mp4_atom::{Av01, Av1c, Colr, Encode, Visual};
use rav1e::color::{ColorDescription, ColorPrimaries, MatrixCoefficients, PixelRange, TransferCharacteristics};
use rav1e::prelude::{
    ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, FrameType, Packet, Rational, SpeedSettings,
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
    /// A floor on every frame's PSNR (dB, 8-bit peak, over the RGB bytes) against the frame
    /// given: rav1e's reconstruction of each frame (what a decoder shows) is converted back
    /// to RGB and compared, and a group of pictures with a frame below the floor is encoded
    /// again at [`FALLBACK_QUANTIZERS`] below `quantizer`, ending at 0 (lossless YUV).
    /// `None`: no check.
    pub min_psnr_db: Option<f64>,
}

/// The quantizers a group of pictures below [`EncodeOptions::min_psnr_db`] is encoded again
/// at, in turn, where below the options' own. At 0 the YUV planes are exact and only the
/// RGB -> YUV -> RGB rounding remains (at least 45 dB in 4:4:4, see the tests).
pub const FALLBACK_QUANTIZERS: [usize; 3] = [30, 10, 0];

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            fps: 30,
            gop: 2,
            speed: 10,
            quantizer: 80,
            threads: 1,
            full_chroma: false,
            min_psnr_db: None,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodeReport {
    /// Frames written.
    pub frames: usize,
    /// Of them keyframes.
    pub keyframes: usize,
    /// Size of the file.
    pub bytes: u64,
    /// Where [`EncodeOptions::min_psnr_db`] was set: what the check saw.
    pub quality: Option<EncodeQuality>,
}

/// What the per-frame quality check of an encoder saw, over the frames written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncodeQuality {
    /// The lowest PSNR (dB) of a frame as written; infinite where every frame is exact.
    pub worst_psnr_db: f64,
    /// The mean of the frames' PSNRs, exact frames left out (infinite where all are exact).
    pub mean_psnr_db: f64,
    /// Groups of pictures encoded again at a lower quantizer.
    pub regrouped: usize,
    /// The lowest quantizer a group was written at.
    pub lowest_quantizer: usize,
}

impl EncodeQuality {
    fn new(quantizer: usize) -> Self {
        EncodeQuality {
            worst_psnr_db: f64::INFINITY,
            mean_psnr_db: f64::INFINITY,
            regrouped: 0,
            lowest_quantizer: quantizer,
        }
    }

    /// `self` and `other` over both files' frames; `frames` weigh the means (`self`'s first).
    pub fn merge(self, other: EncodeQuality, frames: (usize, usize)) -> EncodeQuality {
        let mean = match (self.mean_psnr_db.is_finite(), other.mean_psnr_db.is_finite()) {
            (true, true) => {
                let (a, b) = (frames.0 as f64, frames.1 as f64);
                (self.mean_psnr_db * a + other.mean_psnr_db * b) / (a + b).max(1.0)
            }
            (true, false) => self.mean_psnr_db,
            _ => other.mean_psnr_db,
        };
        EncodeQuality {
            worst_psnr_db: self.worst_psnr_db.min(other.worst_psnr_db),
            mean_psnr_db: mean,
            regrouped: self.regrouped + other.regrouped,
            lowest_quantizer: self.lowest_quantizer.min(other.lowest_quantizer),
        }
    }
}

/// PSNR (dB, 8-bit peak) of `got` against `want`, RGB bytes; infinite where they are equal.
fn psnr_db(want: &[u8], got: &[u8]) -> f64 {
    let n = want.len().min(got.len()).max(1) as f64;
    let squared: u64 = want
        .iter()
        .zip(got)
        .map(|(&a, &b)| u64::from(a.abs_diff(b)).pow(2))
        .sum();
    if squared == 0 {
        return f64::INFINITY;
    }
    10.0 * (255.0f64 * 255.0 / (squared as f64 / n)).log10()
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
    /// What `context` was made from: a group re-encoded gets a context of its own from it.
    config: EncoderConfig,
    threads: usize,
    writer: Mp4Writer,
    width: usize,
    height: usize,
    full_chroma: bool,
    /// Ticks a frame lasts in the track's timescale.
    delta: u32,
    sent: usize,
    keyframes: usize,
    /// Presentation times of the frames sent and not yet out of the encoder, and (where the
    /// quality is checked) their RGB frames.
    pending: std::collections::VecDeque<(i64, Option<Vec<u8>>)>,
    /// Presentation time of the last frame sent.
    last_pts: Option<i64>,
    /// The floor of [`EncodeOptions::min_psnr_db`], with the group of pictures out of the
    /// encoder and not yet written (a group is written once it is whole and checked).
    check: Option<QualityCheck>,
}

/// The per-frame check of an encoder with a PSNR floor.
struct QualityCheck {
    min_psnr_db: f64,
    /// The open group: each frame's sample, its RGB frame and PSNR as encoded.
    group: Vec<(EncodedSample, Vec<u8>, f64)>,
    seen: EncodeQuality,
    /// Sum and count of the finite PSNRs written, for the mean.
    sum_db: f64,
    finite: usize,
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
        if let Some(floor) = options.min_psnr_db
            && !(floor.is_finite() && floor > 0.0)
        {
            return Err(encode_error(path, format!("a PSNR floor of {floor} dB")));
        }
        let config = EncoderConfig {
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
        let context = new_context(path, &config, options.threads)?;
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
            check: options.min_psnr_db.map(|min_psnr_db| QualityCheck {
                min_psnr_db,
                group: Vec::new(),
                seen: EncodeQuality::new(config.quantizer),
                sum_db: 0.0,
                finite: 0,
            }),
            config,
            threads: options.threads,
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
        let frame = yuv_frame(&self.context, w, h, self.full_chroma, rgb);
        self.context
            .send_frame(frame)
            .map_err(|e| encode_error(&self.path, e))?;
        self.pending.push_back((pts, self.check.as_ref().map(|_| rgb.to_vec())));
        self.last_pts = Some(pts);
        self.sent += 1;
        self.write_packets(false)
    }

    /// Flushes the encoder, writes `moov`, and says what the file holds.
    pub fn finish(mut self) -> Result<EncodeReport> {
        self.context.flush();
        self.write_packets(true)?;
        self.settle_group()?;
        let frames_out = self.writer.samples();
        if frames_out != self.sent {
            return Err(encode_error(
                &self.path,
                format!("{} frames in, {frames_out} packets out", self.sent),
            ));
        }
        let keyframes = self.keyframes;
        let quality = self.check.as_ref().map(|c| EncodeQuality {
            mean_psnr_db: if c.finite > 0 {
                c.sum_db / c.finite as f64
            } else {
                f64::INFINITY
            },
            ..c.seen
        });
        let bytes = self.writer.finish()?;
        Ok(EncodeReport {
            frames: frames_out,
            keyframes,
            bytes,
            quality,
        })
    }

    /// Moves the packets the encoder has ready into the file (no reordering: `low_latency`,
    /// so the n-th packet is the n-th frame); with a quality floor, into the open group,
    /// which is written when the next keyframe closes it.
    fn write_packets(&mut self, flushing: bool) -> Result<()> {
        loop {
            match self.context.receive_packet() {
                Ok(packet) => {
                    let key = packet.frame_type == FrameType::KEY;
                    let Some((at, rgb)) = self.pending.pop_front() else {
                        return Err(encode_error(&self.path, "a packet for no frame sent"));
                    };
                    let sample = EncodedSample {
                        data: strip_temporal_delimiters(&packet.data),
                        dts: at,
                        pts: at,
                        duration: self.delta,
                        sync: key,
                    };
                    match (rgb, self.check.is_some()) {
                        (Some(rgb), true) => {
                            if key {
                                self.settle_group()?;
                            }
                            let db = self.psnr_of(&packet, &rgb)?;
                            if let Some(check) = self.check.as_mut() {
                                check.group.push((sample, rgb, db));
                            }
                        }
                        _ => self.write_sample(&sample)?,
                    }
                }
                Err(EncoderStatus::Encoded) => {}
                Err(EncoderStatus::NeedMoreData) if !flushing => return Ok(()),
                Err(EncoderStatus::LimitReached | EncoderStatus::NeedMoreData) => return Ok(()),
                Err(e) => return Err(encode_error(&self.path, e)),
            }
        }
    }

    fn write_sample(&mut self, sample: &EncodedSample) -> Result<()> {
        self.keyframes += usize::from(sample.sync);
        self.writer.push(sample)
    }

    /// PSNR of the frame a packet holds, as a decoder shows it, against `rgb`.
    fn psnr_of(&self, packet: &Packet<u8>, rgb: &[u8]) -> Result<f64> {
        let rec = packet
            .rec
            .as_ref()
            .ok_or_else(|| encode_error(&self.path, "rav1e gave a packet without its reconstruction"))?;
        Ok(psnr_db(
            rgb,
            &rec_to_rgb(rec, self.width, self.height, self.full_chroma),
        ))
    }

    /// Writes the open group if its worst frame reaches the floor; else encodes its frames
    /// again at each fallback quantizer in turn (a context of their own: each group starts
    /// at a keyframe, so it decodes alone) and writes the first that reaches it, or the
    /// last (quantizer 0).
    fn settle_group(&mut self) -> Result<()> {
        let Some(check) = self.check.as_mut() else {
            return Ok(());
        };
        let mut group = std::mem::take(&mut check.group);
        let floor = check.min_psnr_db;
        let worst = |g: &[(EncodedSample, Vec<u8>, f64)]| g.iter().map(|f| f.2).fold(f64::INFINITY, f64::min);
        if !group.is_empty() && worst(&group) < floor {
            let base = self.config.quantizer;
            let mut lowest = base;
            for quantizer in FALLBACK_QUANTIZERS.into_iter().filter(|&q| q < base) {
                group = self.encode_group_at(quantizer, group)?;
                lowest = quantizer;
                if worst(&group) >= floor {
                    break;
                }
            }
            if let Some(check) = self.check.as_mut() {
                check.seen.regrouped += 1;
                check.seen.lowest_quantizer = check.seen.lowest_quantizer.min(lowest);
            }
        }
        for (sample, _, db) in &group {
            self.write_sample(sample)?;
            if let Some(check) = self.check.as_mut() {
                check.seen.worst_psnr_db = check.seen.worst_psnr_db.min(*db);
                if db.is_finite() {
                    check.sum_db += db;
                    check.finite += 1;
                }
            }
        }
        Ok(())
    }

    /// `group`'s frames encoded again at `quantizer`, with their times and new PSNRs.
    fn encode_group_at(
        &self,
        quantizer: usize,
        group: Vec<(EncodedSample, Vec<u8>, f64)>,
    ) -> Result<Vec<(EncodedSample, Vec<u8>, f64)>> {
        let config = EncoderConfig {
            quantizer,
            ..self.config.clone()
        };
        let mut context = new_context(&self.path, &config, self.threads)?;
        // The track has one sample entry: the sequence header must be the file's.
        if context.container_sequence_header() != self.context.container_sequence_header() {
            return Err(encode_error(
                &self.path,
                format!("rav1e's sequence header at quantizer {quantizer} differs from the file's"),
            ));
        }
        for (_, rgb, _) in &group {
            let frame = yuv_frame(&context, self.width, self.height, self.full_chroma, rgb);
            context.send_frame(frame).map_err(|e| encode_error(&self.path, e))?;
        }
        context.flush();
        let mut out = Vec::with_capacity(group.len());
        let mut frames = group.into_iter();
        loop {
            match context.receive_packet() {
                Ok(packet) => {
                    let Some((old, rgb, _)) = frames.next() else {
                        return Err(encode_error(&self.path, "a packet for no frame sent"));
                    };
                    let db = self.psnr_of(&packet, &rgb)?;
                    let sample = EncodedSample {
                        data: strip_temporal_delimiters(&packet.data),
                        sync: packet.frame_type == FrameType::KEY,
                        ..old
                    };
                    out.push((sample, rgb, db));
                }
                Err(EncoderStatus::Encoded) => {}
                Err(EncoderStatus::LimitReached | EncoderStatus::NeedMoreData) => break,
                Err(e) => return Err(encode_error(&self.path, e)),
            }
        }
        if frames.next().is_some() || out.first().is_some_and(|(s, _, _)| !s.sync) {
            return Err(encode_error(
                &self.path,
                format!("re-encoding a group at quantizer {quantizer} gave other frames than it was sent"),
            ));
        }
        Ok(out)
    }
}

fn new_context(path: &Path, config: &EncoderConfig, threads: usize) -> Result<Context<u8>> {
    Config::new()
        .with_encoder_config(config.clone())
        .with_threads(threads)
        .new_context()
        .map_err(|e| encode_error(path, e))
}

/// `rgb` (`width` x `height` RGB24) as a frame of `context`, BT.601 limited range.
fn yuv_frame(context: &Context<u8>, w: usize, h: usize, full_chroma: bool, rgb: &[u8]) -> rav1e::Frame<u8> {
    let (y, u, v, chroma_width) = if full_chroma {
        let (y, u, v) = rgb_to_yuv444(w, h, rgb);
        (y, u, v, w)
    } else {
        let (y, u, v) = rgb_to_yuv420(w, h, rgb);
        (y, u, v, w.div_ceil(2))
    };
    let mut frame = context.new_frame();
    frame.planes[0].copy_from_raw_u8(&y, w, 1);
    frame.planes[1].copy_from_raw_u8(&u, chroma_width, 1);
    frame.planes[2].copy_from_raw_u8(&v, chroma_width, 1);
    frame
}

/// rav1e's reconstruction as RGB24, converted as a decoder of the file would (BT.601,
/// limited range: what the track signals).
fn rec_to_rgb(rec: &rav1e::Frame<u8>, width: usize, height: usize, full_chroma: bool) -> Vec<u8> {
    let (cw, ch) = if full_chroma {
        (width, height)
    } else {
        (width.div_ceil(2), height.div_ceil(2))
    };
    let plane = |k: usize, w: usize, h: usize| -> Vec<u8> {
        rec.planes
            .get(k)
            .map(|p| {
                p.rows_iter()
                    .take(h)
                    .flat_map(|row| row.get(..w).unwrap_or_default().iter().copied())
                    .collect()
            })
            .unwrap_or_default()
    };
    crate::yuv::YuvFrame {
        width: width as u32,
        height: height as u32,
        layout: if full_chroma {
            crate::yuv::ChromaLayout::I444
        } else {
            crate::yuv::ChromaLayout::I420
        },
        matrix: crate::yuv::ColorMatrix::Bt601,
        full_range: false,
        y: plane(0, width, height),
        u: plane(1, cw, ch),
        v: plane(2, cw, ch),
        pts_s: 0.0,
    }
    .to_rgb()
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

    /// Every frame of `path` as the decoder shows it, with its PSNR against `frames`.
    fn decoded_psnrs(path: &Path, frames: &[Vec<u8>]) -> Vec<f64> {
        let video = crate::VideoFile::open(path).unwrap();
        let times = video.frame_times();
        assert_eq!(times.len(), frames.len());
        video
            .decode(&times, &crate::DecodeOptions::default())
            .unwrap()
            .zip(frames)
            .map(|(picture, want)| psnr_db(want, &picture.unwrap().to_rgb()))
            .collect()
    }

    #[test]
    fn a_group_below_the_psnr_floor_is_encoded_again_until_every_frame_reaches_it() {
        let dir = tempfile::tempdir().unwrap();
        // Busy synthetic pixels (a sawtooth across the bytes): below 40 dB at quantizer 60.
        let frames = frames(7);
        let encode = |name: &str, floor: Option<f64>| {
            let path = dir.path().join(name);
            let options = EncodeOptions {
                quantizer: 60,
                full_chroma: true,
                min_psnr_db: floor,
                ..Default::default()
            };
            let report = encode_av1_mp4(&path, 32, 16, frames.iter().map(Vec::as_slice), &options).unwrap();
            (path, report)
        };
        let (plain, unchecked) = encode("plain.mp4", None);
        assert_eq!(unchecked.quality, None);
        let plain_worst = decoded_psnrs(&plain, &frames).into_iter().fold(f64::INFINITY, f64::min);
        assert!(
            plain_worst < 40.0,
            "the content must need the check: {plain_worst:.1} dB"
        );

        let (floored, report) = encode("floored.mp4", Some(40.0));
        let quality = report.quality.unwrap();
        let decoded = decoded_psnrs(&floored, &frames);
        let worst = decoded.iter().copied().fold(f64::INFINITY, f64::min);
        // What the decoder shows is what the check measured on rav1e's reconstruction.
        assert!(worst >= 40.0, "worst decoded frame {worst:.2} dB: {decoded:?}");
        assert!((worst - quality.worst_psnr_db).abs() < 1e-9, "{worst} vs {quality:?}");
        assert!(quality.regrouped >= 1 && quality.lowest_quantizer < 60, "{quality:?}");
        // Still one keyframe every 2 frames, every frame there, in one track.
        assert_eq!((report.frames, report.keyframes), (7, 4));
        assert!(
            report.bytes > unchecked.bytes,
            "{} vs {}",
            report.bytes,
            unchecked.bytes
        );
    }

    #[test]
    fn content_that_reaches_the_floor_is_written_as_without_the_check() {
        let dir = tempfile::tempdir().unwrap();
        // A flat colour: far above 40 dB at quantizer 60.
        let flat = vec![vec![90u8; 32 * 16 * 3]; 4];
        let encode = |name: &str, floor: Option<f64>| {
            let path = dir.path().join(name);
            let options = EncodeOptions {
                quantizer: 60,
                full_chroma: true,
                min_psnr_db: floor,
                ..Default::default()
            };
            encode_av1_mp4(&path, 32, 16, flat.iter().map(Vec::as_slice), &options).unwrap();
            std::fs::read(path).unwrap()
        };
        assert_eq!(encode("a.mp4", None), encode("b.mp4", Some(40.0)));
        let refused = Av1Encoder::create(
            &dir.path().join("c.mp4"),
            32,
            16,
            &EncodeOptions {
                min_psnr_db: Some(f64::NAN),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(refused.to_string().contains("PSNR floor"), "{refused}");
    }

    #[test]
    fn quantizer_0_leaves_only_the_colour_conversion_s_rounding() {
        let dir = tempfile::tempdir().unwrap();
        let frames = frames(2);
        let path = dir.path().join("q0.mp4");
        let options = EncodeOptions {
            quantizer: 0,
            full_chroma: true,
            ..Default::default()
        };
        encode_av1_mp4(&path, 32, 16, frames.iter().map(Vec::as_slice), &options).unwrap();
        let worst = decoded_psnrs(&path, &frames).into_iter().fold(f64::INFINITY, f64::min);
        assert!(worst >= 45.0, "{worst:.2} dB");
    }
}
