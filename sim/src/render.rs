//! Synthetic pixels that respond to the motion: a wrist camera looking at the contact point,
//! Xense-like tactile images and 35 x 20 x 3 force fields that respond to pressing and slipping.

use touchline_store::{FORCE_FIELD_COLS, FORCE_FIELD_LEN, FORCE_FIELD_ROWS};

use super::ExpertState;
use std::path::Path;

use crate::error::{Result, SimError};

/// A rendered RGB8 image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct DecodedFrame {
    /// Columns.
    pub(crate) width: u32,
    /// Rows.
    pub(crate) height: u32,
    /// RGB bytes, row-major.
    pub(crate) rgb: Vec<u8>,
}

/// The wrist camera: a table gradient, the target as a disk whose place and size follow the
/// end effector, and the two fingers at the bottom whose gap follows the gripper.
pub(crate) fn wrist_image(state: &ExpertState, width: u32, height: u32, hue: [u8; 3]) -> DecodedFrame {
    let p = state.base_from_ee.translation.vector;
    let relative = state.target - p;
    let distance = (-relative.z).max(0.03);
    let scale = f64::from(width) * 0.12 / distance;
    let cx = f64::from(width) / 2.0 + relative.x * scale;
    let cy = f64::from(height) / 2.0 - relative.y * scale;
    let radius = (0.02 * scale).clamp(2.0, f64::from(width) / 2.0);
    let gap = (state.gripper_width / 0.08 * f64::from(width) * 0.5).max(2.0);
    let mut rgb = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            let (fx, fy) = (f64::from(x), f64::from(y));
            let shade = (120.0 + 60.0 * fy / f64::from(height)) as u8;
            let mut px = [shade, shade.saturating_sub(10), shade.saturating_sub(30)];
            if (fx - cx).powi(2) + (fy - cy).powi(2) < radius * radius {
                px = hue;
            }
            let finger = fy > f64::from(height) * 0.8
                && ((fx - f64::from(width) / 2.0).abs() - gap / 2.0).abs() < f64::from(width) * 0.04;
            if finger {
                px = [40, 40, 45];
            }
            rgb.extend_from_slice(&px);
        }
    }
    DecodedFrame { width, height, rgb }
}

fn blob(state: &ExpertState, mirror: f64, u: f64, v: f64) -> f64 {
    // The contact patch moves with slip; u, v in [-1, 1].
    let (sx, sy) = (state.slip[0] * 0.35 * mirror, state.slip[1] * 0.35);
    let r2 = ((u - sx) / 0.45).powi(2) + ((v - sy) / 0.35).powi(2);
    state.contact * (-r2).exp()
}

/// A tactile image (height x width): grey gel, a brighter imprint where it is pressed.
pub(crate) fn tactile_image(state: &ExpertState, width: u32, height: u32, mirror: f64) -> DecodedFrame {
    let mut rgb = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            let u = 2.0 * f64::from(x) / f64::from(width.max(2) - 1) - 1.0;
            let v = 2.0 * f64::from(y) / f64::from(height.max(2) - 1) - 1.0;
            let b = blob(state, mirror, u, v);
            let dx = (b * 60.0 * state.slip[0] * mirror) as i32;
            rgb.extend_from_slice(&[
                (150.0 + 90.0 * b) as u8,
                (150.0 + 70.0 * b) as i32 as u8,
                (170 + dx).clamp(0, 255) as u8,
            ]);
        }
    }
    DecodedFrame { width, height, rgb }
}

/// The force field: normal force where pressed, shear along the slip, in newtons.
pub(crate) fn force_field(state: &ExpertState, mirror: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(FORCE_FIELD_LEN);
    for row in 0..FORCE_FIELD_ROWS {
        for col in 0..FORCE_FIELD_COLS {
            let u = 2.0 * col as f64 / (FORCE_FIELD_COLS - 1) as f64 - 1.0;
            let v = 2.0 * row as f64 / (FORCE_FIELD_ROWS - 1) as f64 - 1.0;
            let b = blob(state, mirror, u, v);
            out.push((b * 0.6 * state.slip[0] * mirror) as f32);
            out.push((b * 0.6 * state.slip[1]) as f32);
            out.push((b * 2.0) as f32);
        }
    }
    out
}

/// Encodes `frame` with `encoder` (PNG, JPEG), as the recorders write their images.
fn encode(path: &Path, what: &'static str, frame: &DecodedFrame, encoder: impl image::ImageEncoder) -> Result<()> {
    encoder
        .write_image(&frame.rgb, frame.width, frame.height, image::ExtendedColorType::Rgb8)
        .map_err(|e| SimError::encode(path, what, e))
}

/// `frame` as PNG (the TacUMI tactile images).
pub(crate) fn encode_png(path: &Path, frame: &DecodedFrame) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    encode(path, "PNG image", frame, image::codecs::png::PngEncoder::new(&mut out))?;
    Ok(out)
}

/// `frame` as JPEG of `quality` (the VR teleop wrist camera's CompressedImage).
pub(crate) fn encode_jpeg(path: &Path, frame: &DecodedFrame, quality: u8) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    encode(
        path,
        "JPEG image",
        frame,
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality),
    )?;
    Ok(out)
}
