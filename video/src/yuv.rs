//! Decoded YUV pictures and their conversion to RGB, at full size or resized.
//!
//! The conversion is the textbook one (ITU-R BT.601 / BT.709, limited or full range), in
//! 14-bit fixed point, with each chroma sample covering its 2 x 2 (4:2:0) or 2 x 1 (4:2:2)
//! block, which is what FFmpeg's unscaled swscale path does for `-pix_fmt rgb24`. A resized
//! copy is made like FFmpeg's scale filter makes one: each plane is resized in YUV (SIMD,
//! fast_image_resize) and only the small result is converted.

use fast_image_resize::images::{TypedImage, TypedImageRef};
use fast_image_resize::pixels::{InnerPixel, U8};
use fast_image_resize::{FilterType, PixelTrait, ResizeAlg, ResizeOptions, Resizer};

/// Resizes one image of pixel type `P` with a bilinear convolution (what `image`'s Triangle
/// filter computes). Typed, so that only the kernels of the pixel types we use are compiled
/// (`Resizer::resize` dispatches over every pixel type: a minute of the crate's build).
pub(crate) fn resize_bilinear<P: PixelTrait + InnerPixel>(
    resizer: &mut Resizer,
    pixels: &[u8],
    w: u32,
    h: u32,
    width: u32,
    height: u32,
) -> Option<Vec<u8>> {
    let source = TypedImageRef::<P>::from_buffer(w, h, pixels).ok()?;
    let mut out = vec![0u8; width as usize * height as usize * P::size()];
    let mut target = TypedImage::<P>::from_buffer(width, height, &mut out).ok()?;
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    resizer.resize_typed(&source, &mut target, &options).ok()?;
    Some(out)
}

/// How chroma is subsampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChromaLayout {
    /// Luma only (monochrome).
    I400,
    /// 4:2:0: chroma at half width and height.
    I420,
    /// 4:2:2: chroma at half width.
    I422,
    /// 4:4:4: full-size chroma.
    I444,
}

impl ChromaLayout {
    /// Chroma plane size for a `width` x `height` picture.
    pub fn chroma_size(self, width: u32, height: u32) -> (u32, u32) {
        match self {
            ChromaLayout::I400 => (0, 0),
            ChromaLayout::I420 => (width.div_ceil(2), height.div_ceil(2)),
            ChromaLayout::I422 => (width.div_ceil(2), height),
            ChromaLayout::I444 => (width, height),
        }
    }

    fn shifts(self) -> (usize, usize) {
        match self {
            ChromaLayout::I420 => (1, 1),
            ChromaLayout::I422 => (1, 0),
            ChromaLayout::I400 | ChromaLayout::I444 => (0, 0),
        }
    }
}

/// The YUV -> RGB matrix a stream signals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorMatrix {
    /// BT.601, and what FFmpeg assumes when the stream leaves it unspecified (LeRobot's
    /// libsvtav1 videos do).
    Bt601,
    /// BT.709.
    Bt709,
    /// The planes hold G, B, R as they are.
    Identity,
}

/// One decoded picture with tightly packed 8-bit planes.
#[derive(Debug, Clone, PartialEq)]
pub struct YuvFrame {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Chroma subsampling.
    pub layout: ChromaLayout,
    /// YUV -> RGB coefficients.
    pub matrix: ColorMatrix,
    /// Full (0-255) or limited (16-235) range.
    pub full_range: bool,
    /// Luma plane, `width x height`.
    pub y: Vec<u8>,
    /// Cb plane (chroma size of `layout`).
    pub u: Vec<u8>,
    /// Cr plane.
    pub v: Vec<u8>,
    /// Presentation time in the file, seconds.
    pub pts_s: f64,
}

/// Fixed-point coefficients (Q14) of one matrix and range.
#[derive(Debug, Clone, Copy)]
struct Coefficients {
    y_offset: i32,
    y_scale: i32,
    r_v: i32,
    g_u: i32,
    g_v: i32,
    b_u: i32,
}

const SHIFT: u32 = 14;

impl Coefficients {
    fn new(matrix: ColorMatrix, full_range: bool) -> Option<Self> {
        let (kr, kb) = match matrix {
            ColorMatrix::Bt601 => (0.299, 0.114),
            ColorMatrix::Bt709 => (0.2126, 0.0722),
            ColorMatrix::Identity => return None,
        };
        let kg = 1.0 - kr - kb;
        let (y_scale, c_scale, y_offset) = if full_range {
            (1.0, 1.0, 0)
        } else {
            (255.0 / 219.0, 255.0 / 224.0, 16)
        };
        let q = |x: f64| (x * f64::from(1u32 << SHIFT)).round() as i32;
        Some(Coefficients {
            y_offset,
            y_scale: q(y_scale),
            r_v: q(c_scale * 2.0 * (1.0 - kr)),
            g_u: q(c_scale * 2.0 * (1.0 - kb) * kb / kg),
            g_v: q(c_scale * 2.0 * (1.0 - kr) * kr / kg),
            b_u: q(c_scale * 2.0 * (1.0 - kb)),
        })
    }
}

#[inline]
fn clamp_u8(value: i32) -> u8 {
    (value >> SHIFT).clamp(0, 255) as u8
}

/// Converts one row of co-sited Y, U, V samples to RGB.
fn convert_row(c: &Coefficients, y: &[u8], u: &[u8], v: &[u8], rgb: &mut [u8]) {
    let round = 1 << (SHIFT - 1);
    for (((px, &y), &u), &v) in rgb.chunks_exact_mut(3).zip(y).zip(u).zip(v) {
        let luma = (i32::from(y) - c.y_offset) * c.y_scale + round;
        let (cb, cr) = (i32::from(u) - 128, i32::from(v) - 128);
        px.copy_from_slice(&[
            clamp_u8(luma + c.r_v * cr),
            clamp_u8(luma - c.g_u * cb - c.g_v * cr),
            clamp_u8(luma + c.b_u * cb),
        ]);
    }
}

fn identity_row(y: &[u8], u: &[u8], v: &[u8], rgb: &mut [u8]) {
    // matrix_coefficients 0: Y = G, U = B, V = R.
    for (((px, &g), &b), &r) in rgb.chunks_exact_mut(3).zip(y).zip(u).zip(v) {
        px.copy_from_slice(&[r, g, b]);
    }
}

fn mono_row(c: Option<&Coefficients>, y: &[u8], rgb: &mut [u8]) {
    for (px, &y) in rgb.chunks_exact_mut(3).zip(y) {
        let value = match c {
            Some(c) => clamp_u8((i32::from(y) - c.y_offset) * c.y_scale + (1 << (SHIFT - 1))),
            None => y,
        };
        px.copy_from_slice(&[value, value, value]);
    }
}

impl YuvFrame {
    /// RGB24 at the picture's own size.
    pub fn to_rgb(&self) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        let coefficients = Coefficients::new(self.matrix, self.full_range);
        let (sx, sy) = self.layout.shifts();
        let (cw, _) = self.layout.chroma_size(self.width, self.height);
        let cw = cw as usize;
        let mut u_row = vec![128u8; w];
        let mut v_row = vec![128u8; w];
        if w == 0 {
            return rgb;
        }
        // Planes shorter than the picture (never from the decoder) leave black rows.
        for (row, (out, y)) in rgb.chunks_exact_mut(w * 3).zip(self.y.chunks_exact(w)).enumerate() {
            if self.layout == ChromaLayout::I400 {
                mono_row(coefficients.as_ref(), y, out);
                continue;
            }
            let c_row = row >> sy;
            let u = self.u.get(c_row * cw..(c_row + 1) * cw).unwrap_or_default();
            let v = self.v.get(c_row * cw..(c_row + 1) * cw).unwrap_or_default();
            for (x, (u_px, v_px)) in u_row.iter_mut().zip(v_row.iter_mut()).enumerate() {
                *u_px = u.get(x >> sx).copied().unwrap_or(128);
                *v_px = v.get(x >> sx).copied().unwrap_or(128);
            }
            match &coefficients {
                Some(c) => convert_row(c, y, &u_row, &v_row, out),
                None => identity_row(y, &u_row, &v_row, out),
            }
        }
        rgb
    }

    /// RGB24 at `width` x `height`: each plane resized (bilinear convolution) in YUV, then
    /// converted. `None` only if the planes do not match the frame's size.
    pub fn to_rgb_resized(&self, resizer: &mut Resizer, width: u32, height: u32) -> Option<Vec<u8>> {
        if width == self.width && height == self.height {
            return Some(self.to_rgb());
        }
        let mut resize = |plane: &[u8], w: u32, h: u32| resize_bilinear::<U8>(resizer, plane, w, h, width, height);
        let y = resize(&self.y, self.width, self.height)?;
        let n = width as usize * height as usize;
        let mut rgb = vec![0u8; n * 3];
        let coefficients = Coefficients::new(self.matrix, self.full_range);
        if self.layout == ChromaLayout::I400 {
            mono_row(coefficients.as_ref(), &y, &mut rgb);
            return Some(rgb);
        }
        let (cw, ch) = self.layout.chroma_size(self.width, self.height);
        let u = resize(&self.u, cw, ch)?;
        let v = resize(&self.v, cw, ch)?;
        match &coefficients {
            Some(c) => convert_row(c, &y, &u, &v, &mut rgb),
            None => identity_row(&y, &u, &v, &mut rgb),
        }
        Some(rgb)
    }
}

/// RGB24 -> YUV (limited range, BT.601, 4:2:0 by averaging each 2 x 2 block): the inverse
/// used by the encoder, as FFmpeg's swscale does for `-pix_fmt yuv420p` from rgb24.
#[cfg(feature = "encode")]
pub(crate) fn rgb_to_yuv420(width: usize, height: usize, rgb: &[u8]) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let (kr, kb) = (0.299, 0.114);
    let kg = 1.0 - kr - kb;
    let luma = |r: f64, g: f64, b: f64| kr * r + kg * g + kb * b;
    let mut y = vec![0u8; width * height];
    for (y, px) in y.iter_mut().zip(rgb.chunks_exact(3)) {
        let &[r, g, b] = px else { continue };
        let l = luma(f64::from(r), f64::from(g), f64::from(b));
        *y = (16.0 + l * 219.0 / 255.0).round().clamp(0.0, 255.0) as u8;
    }
    let (cw, ch) = (width.div_ceil(2), height.div_ceil(2));
    let mut u = vec![128u8; cw * ch];
    let mut v = vec![128u8; cw * ch];
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut r, mut g, mut b, mut n) = (0.0, 0.0, 0.0, 0.0);
            for dy in 0..2 {
                for dx in 0..2 {
                    let (x, yy) = (2 * cx + dx, 2 * cy + dy);
                    let at = (yy * width + x) * 3;
                    if let (true, Some(&[pr, pg, pb])) = (x < width && yy < height, rgb.get(at..at + 3)) {
                        r += f64::from(pr);
                        g += f64::from(pg);
                        b += f64::from(pb);
                        n += 1.0;
                    }
                }
            }
            let (r, g, b) = (r / n, g / n, b / n);
            let l = luma(r, g, b);
            let cb = (b - l) / (2.0 * (1.0 - kb));
            let cr = (r - l) / (2.0 * (1.0 - kr));
            if let (Some(u), Some(v)) = (u.get_mut(cy * cw + cx), v.get_mut(cy * cw + cx)) {
                *u = (128.0 + cb * 224.0 / 255.0).round().clamp(0.0, 255.0) as u8;
                *v = (128.0 + cr * 224.0 / 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    (y, u, v)
}

/// RGB24 to BT.601 limited-range YUV 4:4:4 planes (the encoder's input for `full_chroma`).
#[cfg(feature = "encode")]
pub(crate) fn rgb_to_yuv444(width: usize, height: usize, rgb: &[u8]) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let (kr, kb) = (0.299, 0.114);
    let kg = 1.0 - kr - kb;
    let n = width * height;
    let (mut y, mut u, mut v) = (vec![16u8; n], vec![128u8; n], vec![128u8; n]);
    for (((px, y), u), v) in rgb.chunks_exact(3).zip(&mut y).zip(&mut u).zip(&mut v) {
        let &[r, g, b] = px else { continue };
        let (r, g, b) = (f64::from(r), f64::from(g), f64::from(b));
        let l = kr * r + kg * g + kb * b;
        *y = (16.0 + l * 219.0 / 255.0).round().clamp(0.0, 255.0) as u8;
        *u = (128.0 + (b - l) / (2.0 * (1.0 - kb)) * 224.0 / 255.0)
            .round()
            .clamp(0.0, 255.0) as u8;
        *v = (128.0 + (r - l) / (2.0 * (1.0 - kr)) * 224.0 / 255.0)
            .round()
            .clamp(0.0, 255.0) as u8;
    }
    (y, u, v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solid(y: u8, u: u8, v: u8, layout: ChromaLayout, matrix: ColorMatrix, full_range: bool) -> YuvFrame {
        let (w, h) = (4u32, 2u32);
        let (cw, ch) = layout.chroma_size(w, h);
        YuvFrame {
            width: w,
            height: h,
            layout,
            matrix,
            full_range,
            y: vec![y; (w * h) as usize],
            u: vec![u; (cw * ch) as usize],
            v: vec![v; (cw * ch) as usize],
            pts_s: 0.0,
        }
    }

    /// Reference values: the BT.601 / BT.709 equations evaluated in floating point.
    #[test]
    fn limited_and_full_range_match_the_equations() {
        let cases = [
            // (y, u, v, matrix, full, expected rgb)
            (16, 128, 128, ColorMatrix::Bt601, false, [0, 0, 0]),
            (235, 128, 128, ColorMatrix::Bt601, false, [255, 255, 255]),
            // BT.601 limited red: Y=81, Cb=90, Cr=240.
            (81, 90, 240, ColorMatrix::Bt601, false, [255, 0, 0]),
            // BT.709 limited green: Y=173, Cb=42, Cr=26.
            (173, 42, 26, ColorMatrix::Bt709, false, [0, 255, 1]),
            (128, 128, 128, ColorMatrix::Bt601, true, [128, 128, 128]),
        ];
        for (y, u, v, matrix, full, expected) in cases {
            let rgb = solid(y, u, v, ChromaLayout::I420, matrix, full).to_rgb();
            for (got, want) in rgb[..3].iter().zip(expected) {
                assert!(
                    (i32::from(*got) - want).abs() <= 1,
                    "{y} {u} {v} {matrix:?} {full}: {:?} vs {expected:?}",
                    &rgb[..3]
                );
            }
        }
    }

    #[test]
    fn chroma_of_a_420_block_covers_two_by_two_pixels() {
        let mut frame = solid(128, 128, 128, ChromaLayout::I420, ColorMatrix::Bt601, false);
        frame.v = vec![128, 240]; // the right 2 x 2 block is reddish
        let rgb = frame.to_rgb();
        let red = |x: usize, y: usize| rgb[(y * 4 + x) * 3];
        assert_eq!(red(0, 0), red(1, 1));
        assert_eq!(red(2, 0), red(3, 1));
        assert!(red(2, 0) > red(1, 0) + 100);
    }

    #[test]
    fn identity_and_monochrome() {
        let gbr = solid(10, 20, 30, ChromaLayout::I444, ColorMatrix::Identity, true).to_rgb();
        assert_eq!(&gbr[..3], &[30, 10, 20]);
        let mut mono = solid(235, 0, 0, ChromaLayout::I400, ColorMatrix::Bt601, false);
        mono.u.clear();
        mono.v.clear();
        assert_eq!(&mono.to_rgb()[..3], &[255, 255, 255]);
    }

    #[test]
    fn resizing_in_yuv_agrees_with_resizing_after_conversion() {
        let (w, h) = (64u32, 48u32);
        let frame = YuvFrame {
            width: w,
            height: h,
            layout: ChromaLayout::I420,
            matrix: ColorMatrix::Bt601,
            full_range: false,
            y: (0..w * h).map(|i| (16 + (i % w) * 3) as u8).collect(),
            u: vec![100; (w * h / 4) as usize],
            v: vec![150; (w * h / 4) as usize],
            pts_s: 0.0,
        };
        let small = frame.to_rgb_resized(&mut Resizer::new(), 16, 12).unwrap_or_default();
        assert_eq!(small.len(), 16 * 12 * 3);
        let full = frame.to_rgb();
        // A horizontal ramp: the small copy's pixel k samples around full column 4k + 1.5.
        for k in 1..15usize {
            let x = 4 * k + 1;
            let expected = (f64::from(full[x * 3]) + f64::from(full[(x + 1) * 3])) / 2.0;
            assert!(
                (f64::from(small[k * 3]) - expected).abs() <= 2.0,
                "column {k}: {} vs {expected}",
                small[k * 3]
            );
        }
    }
}
