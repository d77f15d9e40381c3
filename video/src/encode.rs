//! AV1 encoding into MP4 (the simulator's videos, exports without a kept stream): rav1e for
//! the bitstream, [`Mp4Writer`] for the boxes. The file looks like what LeRobot's `encode_video_frames` writes through FFmpeg and
//! libsvtav1: one `av01` track, yuv420p (BT.601, limited range), a keyframe every `gop`
//! frames (LeRobot's `g=2`), constant frame rate.

use std::path::Path;

use mp4_atom::{Av01, Av1c, Colr, Encode, Visual};
use rav1e::color::{ColorDescription, ColorPrimaries, MatrixCoefficients, PixelRange, TransferCharacteristics};
use rav1e::prelude::{
    ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, FrameType, Rational, SpeedSettings,
};

use crate::demux::EncodedSample;
use crate::error::{Result, VideoError};
use crate::mux::{Mp4Writer, TrackFormat};
use crate::yuv::rgb_to_yuv420;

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
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            fps: 30,
            gop: 2,
            speed: 10,
            quantizer: 80,
            threads: 1,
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
#[expect(
    clippy::too_many_lines,
    reason = "the encoder's configuration, the sample entry and the frame loop, in order"
)]
pub fn encode_av1_mp4<'a>(
    path: &Path,
    width: u32,
    height: u32,
    frames: impl IntoIterator<Item = &'a [u8]>,
    options: &EncodeOptions,
) -> Result<EncodeReport> {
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
        chroma_sampling: ChromaSampling::Cs420,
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
    let mut context: Context<u8> = config.new_context().map_err(|e| encode_error(path, e))?;

    // Available from the configuration alone: the sequence header goes into `av1C`.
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
            seq_profile: 0,
            seq_level_idx_0: config_obus.get(1).map(|b| b & 0x1f).unwrap_or(31),
            seq_tier_0: false,
            high_bitdepth: false,
            twelve_bit: false,
            monochrome: false,
            chroma_subsampling_x: true,
            chroma_subsampling_y: true,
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
    let ticks = timescale(options.fps);
    let delta = ticks / options.fps;
    let mut writer = Mp4Writer::create(
        path,
        TrackFormat {
            sample_entry,
            timescale: ticks,
            width,
            height,
        },
    )?;
    let mut keyframes = 0usize;

    let mut write_packets = |context: &mut Context<u8>, writer: &mut Mp4Writer, flushing: bool| -> Result<()> {
        loop {
            match context.receive_packet() {
                Ok(packet) => {
                    let key = packet.frame_type == FrameType::KEY;
                    keyframes += usize::from(key);
                    let at = i64::try_from(writer.samples()).unwrap_or(i64::MAX) * i64::from(delta);
                    writer.push(&EncodedSample {
                        data: strip_temporal_delimiters(&packet.data),
                        dts: at,
                        pts: at,
                        duration: delta,
                        sync: key,
                    })?;
                }
                Err(EncoderStatus::Encoded) => {}
                Err(EncoderStatus::NeedMoreData) if !flushing => return Ok(()),
                Err(EncoderStatus::LimitReached) => return Ok(()),
                Err(EncoderStatus::NeedMoreData) => return Ok(()),
                Err(e) => return Err(encode_error(path, e)),
            }
        }
    };

    let (w, h) = (width as usize, height as usize);
    let mut count = 0usize;
    for rgb in frames {
        if rgb.len() != w * h * 3 {
            return Err(encode_error(
                path,
                format!(
                    "frame {count}: {} bytes, expected {} ({w} x {h} RGB)",
                    rgb.len(),
                    w * h * 3
                ),
            ));
        }
        let (y, u, v) = rgb_to_yuv420(w, h, rgb);
        let mut frame = context.new_frame();
        frame.planes[0].copy_from_raw_u8(&y, w, 1);
        frame.planes[1].copy_from_raw_u8(&u, w.div_ceil(2), 1);
        frame.planes[2].copy_from_raw_u8(&v, w.div_ceil(2), 1);
        context.send_frame(frame).map_err(|e| encode_error(path, e))?;
        count += 1;
        write_packets(&mut context, &mut writer, false)?;
    }
    context.flush();
    write_packets(&mut context, &mut writer, true)?;
    let frames_out = writer.samples();
    if frames_out != count {
        return Err(encode_error(
            path,
            format!("{count} frames in, {frames_out} packets out"),
        ));
    }
    let bytes = writer.finish()?;
    Ok(EncodeReport {
        frames: frames_out,
        keyframes,
        bytes,
    })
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
}
