//! A safe wrapper over the subset of rav1d's dav1d-compatible C API that decoding needs.
//!
//! rav1d (the Rust port of dav1d) exposes only `unsafe extern "C"` functions; this is the one
//! module of touchline that calls them. Each owner type frees what it holds exactly once in
//! `Drop`, and nothing borrowed from a picture outlives it.
#![allow(unsafe_code)]

use std::ffi::c_int;
use std::mem::MaybeUninit;
use std::ptr::NonNull;

use rav1d::include::dav1d::data::Dav1dData;
use rav1d::include::dav1d::dav1d::{Dav1dContext, Dav1dSettings};
use rav1d::include::dav1d::headers::{
    DAV1D_MC_BT709, DAV1D_MC_IDENTITY, DAV1D_PIXEL_LAYOUT_I400, DAV1D_PIXEL_LAYOUT_I420, DAV1D_PIXEL_LAYOUT_I422,
    DAV1D_PIXEL_LAYOUT_I444,
};
use rav1d::include::dav1d::picture::Dav1dPicture;
use rav1d::src::lib::{
    dav1d_close, dav1d_data_create, dav1d_data_unref, dav1d_default_settings, dav1d_get_picture, dav1d_open,
    dav1d_picture_unref, dav1d_send_data,
};

/// dav1d's `DAV1D_ERR(EAGAIN)`.
const EAGAIN: c_int = -11;

/// Chroma layout of a decoded picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Layout {
    I400,
    I420,
    I422,
    I444,
}

/// The colour matrix the sequence header signals (what YUV -> RGB must use).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Matrix {
    /// BT.601 (also what FFmpeg assumes when the stream leaves it unspecified).
    Bt601,
    Bt709,
    /// GBR stored as-is (matrix_coefficients = 0).
    Identity,
}

/// The outcome of offering data to the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Sent {
    /// All of it was consumed.
    All,
    /// The decoder's queue is full: take pictures, then offer the rest again.
    Again,
}

/// An open decoder context.
pub(crate) struct Decoder {
    context: Option<Dav1dContext>,
}

impl std::fmt::Debug for Decoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Decoder").finish_non_exhaustive()
    }
}

// SAFETY: a dav1d context is used from one thread at a time (the methods take `&mut self`);
// rav1d's context is an `Arc` of thread-safe state, and dav1d documents moving a context
// between threads as allowed.
unsafe impl Send for Decoder {}

/// Largest frame decoded, in pixels (8192 x 8192).
const FRAME_SIZE_LIMIT: std::ffi::c_uint = 8192 * 8192;

impl Decoder {
    /// `threads`: 0 lets rav1d use every logical core; `max_frame_delay` 1 decodes frame by
    /// frame (lowest latency, tile threads only), 0 picks dav1d's default frame threading.
    pub(crate) fn new(threads: usize, max_frame_delay: usize) -> Result<Self, String> {
        let mut settings = MaybeUninit::<Dav1dSettings>::uninit();
        // SAFETY: `dav1d_default_settings` writes a complete `Dav1dSettings` to the pointer,
        // which is valid for writes; afterwards the value is initialised.
        let mut settings = unsafe {
            dav1d_default_settings(NonNull::new_unchecked(settings.as_mut_ptr()));
            settings.assume_init()
        };
        settings.n_threads = threads.min(256) as c_int;
        settings.max_frame_delay = max_frame_delay.min(256) as c_int;
        // A sequence header may declare any size up to 65536 x 65536: refuse, rather than
        // allocate, frames past 8K (dav1d then fails the frame with an error).
        settings.frame_size_limit = FRAME_SIZE_LIMIT;
        let mut context: Option<Dav1dContext> = None;
        // SAFETY: both pointers come from live locals of the right types; on success dav1d
        // stores an owned context in `context`, which `Drop` closes.
        let result = unsafe { dav1d_open(Some(NonNull::from(&mut context)), Some(NonNull::from(&mut settings))) };
        if result.0 != 0 || context.is_none() {
            return Err(format!("cannot open a decoder (dav1d error {})", result.0));
        }
        Ok(Decoder { context })
    }

    /// Offers `data` to the decoder; what it consumes is removed from `data`.
    pub(crate) fn send(&mut self, data: &mut Data) -> Result<Sent, String> {
        // SAFETY: the context is open (it is only closed in `Drop`), and `data.raw` is a
        // `Dav1dData` made by `dav1d_data_create`, valid for reads and writes.
        let result = unsafe { dav1d_send_data(self.context, Some(NonNull::from(&mut data.raw))) };
        match result.0 {
            0 => Ok(Sent::All),
            EAGAIN => Ok(Sent::Again),
            code => Err(format!("invalid AV1 data (dav1d error {code})")),
        }
    }

    /// The next decoded picture, or `None` when the decoder needs more data (or, after the
    /// last data was sent, has nothing left to give).
    pub(crate) fn picture(&mut self) -> Result<Option<Picture>, String> {
        let mut raw = Dav1dPicture::default();
        // SAFETY: the context is open and `raw` is valid for writes; on success the picture
        // holds references that `Picture::drop` releases.
        let result = unsafe { dav1d_get_picture(self.context, Some(NonNull::from(&mut raw))) };
        match result.0 {
            0 => Ok(Some(Picture { raw })),
            EAGAIN => Ok(None),
            code => Err(format!("decoding failed (dav1d error {code})")),
        }
    }
}

impl Drop for Decoder {
    fn drop(&mut self) {
        // SAFETY: `context` came from `dav1d_open` and is closed only here; dav1d_close sets
        // it to `None`.
        unsafe { dav1d_close(Some(NonNull::from(&mut self.context))) };
    }
}

/// One compressed sample, owned by dav1d's allocator.
pub(crate) struct Data {
    raw: Dav1dData,
}

impl std::fmt::Debug for Data {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Data").field("remaining", &self.raw.sz).finish()
    }
}

// SAFETY: the buffer is reference counted by rav1d (an `Arc`), not tied to a thread.
unsafe impl Send for Data {}

impl Data {
    /// Copies `bytes` into a new dav1d buffer tagged with `timestamp` (returned on the picture).
    pub(crate) fn new(bytes: &[u8], timestamp: i64) -> Result<Self, String> {
        if bytes.is_empty() {
            return Err("empty sample".into());
        }
        let mut raw = Dav1dData::default();
        // SAFETY: `raw` is valid for writes; on success the returned pointer addresses a
        // writable buffer of `bytes.len()` bytes owned by `raw`.
        let ptr = unsafe { dav1d_data_create(Some(NonNull::from(&mut raw)), bytes.len()) };
        if ptr.is_null() {
            return Err(format!("cannot allocate {} bytes for a sample", bytes.len()));
        }
        // SAFETY: `ptr` is valid for `bytes.len()` writes and does not overlap `bytes`.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), ptr, bytes.len()) };
        raw.m.timestamp = timestamp;
        Ok(Data { raw })
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.raw.sz == 0
    }
}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: `raw` was made by `dav1d_data_create` (or emptied by dav1d); unref is the
        // matching release and tolerates an already-consumed buffer.
        unsafe { dav1d_data_unref(Some(NonNull::from(&mut self.raw))) };
    }
}

/// A decoded picture; its planes borrow from it.
pub(crate) struct Picture {
    raw: Dav1dPicture,
}

impl std::fmt::Debug for Picture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Picture")
            .field("width", &self.width())
            .field("height", &self.height())
            .finish_non_exhaustive()
    }
}

impl Picture {
    pub(crate) fn width(&self) -> usize {
        self.raw.p.w.max(0) as usize
    }

    pub(crate) fn height(&self) -> usize {
        self.raw.p.h.max(0) as usize
    }

    pub(crate) fn bits_per_component(&self) -> u32 {
        self.raw.p.bpc.max(0) as u32
    }

    pub(crate) fn timestamp(&self) -> i64 {
        self.raw.m.timestamp
    }

    pub(crate) fn layout(&self) -> Option<Layout> {
        match self.raw.p.layout {
            DAV1D_PIXEL_LAYOUT_I400 => Some(Layout::I400),
            DAV1D_PIXEL_LAYOUT_I420 => Some(Layout::I420),
            DAV1D_PIXEL_LAYOUT_I422 => Some(Layout::I422),
            DAV1D_PIXEL_LAYOUT_I444 => Some(Layout::I444),
            _ => None,
        }
    }

    /// The signalled matrix and whether the samples use the full 0..255 range.
    pub(crate) fn color(&self) -> (Matrix, bool) {
        let Some(header) = self.raw.seq_hdr else {
            return (Matrix::Bt601, false);
        };
        // SAFETY: a picture returned by dav1d_get_picture points at its sequence header,
        // which it keeps alive by reference count until `dav1d_picture_unref`.
        let header = unsafe { header.as_ref() };
        let matrix = match header.mtrx {
            DAV1D_MC_BT709 => Matrix::Bt709,
            DAV1D_MC_IDENTITY => Matrix::Identity,
            // Unspecified, BT.470BG, SMPTE 170M (= BT.601) and anything rarer: FFmpeg's
            // swscale falls back to BT.601 for all of them too.
            _ => Matrix::Bt601,
        };
        (matrix, header.color_range != 0)
    }

    /// Plane `index` (0 = Y, 1 = U, 2 = V) of an 8-bit picture as rows of `width` bytes.
    pub(crate) fn plane(&self, index: usize) -> Option<(&[u8], usize, usize, usize)> {
        if self.bits_per_component() != 8 || index > 2 {
            return None;
        }
        let layout = self.layout()?;
        let (w, h) = (self.width(), self.height());
        let (pw, ph) = match (index, layout) {
            (0, _) => (w, h),
            (_, Layout::I400) => return None,
            (_, Layout::I420) => (w.div_ceil(2), h.div_ceil(2)),
            (_, Layout::I422) => (w.div_ceil(2), h),
            (_, Layout::I444) => (w, h),
        };
        let stride = *self.raw.stride.get(usize::from(index > 0))?;
        if stride <= 0 || (stride as usize) < pw || ph == 0 {
            return None;
        }
        let stride = stride as usize;
        let data = (*self.raw.data.get(index)?)?;
        let len = stride * (ph - 1) + pw;
        // SAFETY: dav1d allocates each 8-bit plane as `ph` rows of `stride` bytes (the last
        // row at least `pw`), alive until the picture is unreferenced, which borrows `self`.
        let bytes = unsafe { std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), len) };
        Some((bytes, stride, pw, ph))
    }
}

impl Drop for Picture {
    fn drop(&mut self) {
        // SAFETY: `raw` was filled by a successful dav1d_get_picture and is released once.
        unsafe { dav1d_picture_unref(Some(NonNull::from(&mut self.raw))) };
    }
}
