//! Image handling at ingest: decoding encoded frames, converting raw ROS encodings, and the
//! training-resolution copy that lets serving skip decoding.

use std::path::Path;

use touchline_store::RgbImage;
use touchline_video::Resizer;

use crate::error::{IngestError, Result};

/// A decoded RGB8 frame at source resolution.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodedFrame {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// RGB bytes, row-major.
    pub rgb: Vec<u8>,
}

fn image_error(path: &Path, what: impl Into<String>, reason: impl std::fmt::Display) -> IngestError {
    IngestError::Image {
        path: path.to_owned(),
        what: what.into(),
        reason: reason.to_string(),
    }
}

/// Largest side of a PNG or JPEG decoded (8K, as for video frames).
const MAX_IMAGE_SIDE: u32 = 8192;

/// Decodes PNG or JPEG bytes of at most 8192 pixels a side; returns the encoding name and
/// the RGB frame.
pub(crate) fn decode_encoded(path: &Path, what: &str, bytes: &[u8]) -> Result<(&'static str, DecodedFrame)> {
    let format = image::guess_format(bytes).map_err(|e| image_error(path, what, e))?;
    let encoding = match format {
        image::ImageFormat::Png => "png",
        image::ImageFormat::Jpeg => "jpeg",
        other => {
            return Err(image_error(
                path,
                what,
                format!("unsupported image format {other:?} (expected PNG or JPEG)"),
            ));
        }
    };
    // The header's dimensions are checked before the pixels are allocated.
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    reader.limits(limits);
    let decoded = reader.decode().map_err(|e| image_error(path, what, e))?.to_rgb8();
    let (width, height) = decoded.dimensions();
    Ok((
        encoding,
        DecodedFrame {
            width,
            height,
            rgb: decoded.into_raw(),
        },
    ))
}

/// A raw frame kept losslessly: its pixels as PNG (RGB: `rgb8`, `bgr8` and `mono8` pixels
/// exactly; the alpha of `rgba8` / `bgra8` is not kept), so that nothing recorded is lost
/// while the store holds a tenth of the raw bytes. Fast compression: this runs on every frame
/// of an ingest.
pub(crate) fn lossless_png(path: &Path, what: &str, frame: &DecodedFrame) -> Result<Vec<u8>> {
    use image::ImageEncoder as _;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&frame.rgb, frame.width, frame.height, image::ExtendedColorType::Rgb8)
    .map_err(|e| image_error(path, what, format!("keeping the raw frame as PNG: {e}")))?;
    Ok(out)
}

/// Converts a raw `sensor_msgs/Image` payload to RGB8.
pub(crate) fn raw_to_rgb(
    path: &Path,
    what: &str,
    encoding: &str,
    width: u32,
    height: u32,
    step: u32,
    data: &[u8],
) -> Result<DecodedFrame> {
    let channels: usize = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => {
            return Err(image_error(
                path,
                what,
                format!("raw encoding `{other}` (expected rgb8, bgr8, rgba8, bgra8 or mono8)"),
            ));
        }
    };
    let (w, h, step) = (width as usize, height as usize, step as usize);
    if w == 0 || h == 0 || step < w * channels || data.len() < step * (h - 1) + w * channels {
        return Err(image_error(
            path,
            what,
            format!(
                "{width} x {height} {encoding} with step {step} needs {} bytes, message has {}",
                step * h,
                data.len()
            ),
        ));
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    // The size check above makes every line a whole slice of `data`.
    for line in data.chunks(step.max(1)).take(h) {
        for px in line.chunks_exact(channels).take(w) {
            match (encoding, px) {
                ("rgb8" | "rgba8", &[r, g, b, ..]) => rgb.extend_from_slice(&[r, g, b]),
                ("bgr8" | "bgra8", &[b, g, r, ..]) => rgb.extend_from_slice(&[r, g, b]),
                (_, &[v, ..]) => rgb.extend_from_slice(&[v, v, v]),
                (_, []) => {}
            }
        }
    }
    Ok(DecodedFrame { width, height, rgb })
}

/// The training-resolution copy: resized to `side` x `side` (aspect not kept, as the
/// policies' image encoders expect square inputs) with a bilinear convolution (SIMD).
pub(crate) fn training_copy(path: &Path, what: &str, frame: &DecodedFrame, side: u32) -> Result<RgbImage> {
    let bad_size = || {
        image_error(
            path,
            what,
            format!(
                "{} bytes is not {} x {} RGB",
                frame.rgb.len(),
                frame.width,
                frame.height
            ),
        )
    };
    if frame.width == 0 || frame.height == 0 || frame.rgb.len() != frame.width as usize * frame.height as usize * 3 {
        return Err(bad_size());
    }
    let resized = touchline_video::resize_rgb(&mut Resizer::new(), frame.width, frame.height, &frame.rgb, side, side)
        .ok_or_else(bad_size)?;
    Ok(RgbImage::new(side, side, resized)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(width: u32, height: u32) -> DecodedFrame {
        let rgb = (0..width * height * 3).map(|i| (i % 256) as u8).collect();
        DecodedFrame { width, height, rgb }
    }

    fn encode(f: &DecodedFrame, format: image::ImageFormat) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::from_raw(f.width, f.height, f.rgb.clone())
            .unwrap()
            .write_to(&mut out, format)
            .unwrap();
        out.into_inner()
    }

    #[test]
    fn png_round_trips_and_jpeg_decodes() {
        let f = frame(5, 3);
        let (encoding, back) = decode_encoded(Path::new("x"), "wrist", &encode(&f, image::ImageFormat::Png)).unwrap();
        assert_eq!(encoding, "png");
        assert_eq!(back, f);
        let (encoding, jpeg) = decode_encoded(
            Path::new("x"),
            "wrist",
            &encode(&frame(16, 16), image::ImageFormat::Jpeg),
        )
        .unwrap();
        assert_eq!((encoding, jpeg.width, jpeg.height), ("jpeg", 16, 16));
        let err = decode_encoded(Path::new("cam.mcap"), "/wrist", b"garbage")
            .unwrap_err()
            .to_string();
        assert!(err.contains("cam.mcap") && err.contains("/wrist"), "{err}");
    }

    #[test]
    fn an_image_declaring_huge_dimensions_is_refused_from_its_header() {
        let mut png = encode(&frame(1, 1), image::ImageFormat::Png);
        // IHDR: length (4) at 8, type at 12, width and height (big endian) at 16 and 20,
        // CRC of type and data at 29.
        png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32fast::hash(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        let err = decode_encoded(Path::new("cam.mcap"), "/wrist", &png).unwrap_err();
        let message = err.to_string();
        assert!(message.contains("cam.mcap") && message.contains("/wrist"), "{message}");
        assert!(message.to_lowercase().contains("limit"), "{message}");
    }

    #[test]
    fn raw_encodings_convert_and_short_payloads_are_rejected() {
        let bgr = raw_to_rgb(Path::new("x"), "img", "bgr8", 2, 1, 6, &[1, 2, 3, 4, 5, 6]).unwrap();
        assert_eq!(bgr.rgb, vec![3, 2, 1, 6, 5, 4]);
        let mono = raw_to_rgb(Path::new("x"), "img", "mono8", 2, 1, 4, &[7, 8, 0, 0]).unwrap();
        assert_eq!(mono.rgb, vec![7, 7, 7, 8, 8, 8]);
        assert!(raw_to_rgb(Path::new("x"), "img", "rgb8", 4, 4, 12, &[0; 10]).is_err());
        assert!(raw_to_rgb(Path::new("x"), "img", "yuv422", 1, 1, 2, &[0; 2]).is_err());
    }

    #[test]
    fn training_copy_is_square_at_the_requested_side() {
        let copy = training_copy(Path::new("x"), "wrist", &frame(64, 48), 32).unwrap();
        assert_eq!(
            (copy.width(), copy.height(), copy.pixels().len()),
            (32, 32, 32 * 32 * 3)
        );
    }
}
