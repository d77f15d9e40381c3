//! Decoding selected frames: AV1 in process (rav1d), everything else through FFmpeg when it
//! is installed.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::process::{Child, ChildStdout, Command, Stdio};

use fast_image_resize::Resizer;

use crate::av1::{self, Data, Decoder, Layout, Sent};
use crate::demux::{Selection, VideoFile};
use crate::error::{Result, VideoError};
use crate::yuv::{ChromaLayout, ColorMatrix, YuvFrame};

/// How to decode.
#[derive(Debug, Clone)]
pub struct DecodeOptions {
    /// Decoder threads (0: one per logical core).
    pub threads: usize,
    /// Frames decoded in parallel (dav1d's `max_frame_delay`; 0: dav1d's choice from
    /// `threads`, 1: frame by frame).
    pub frame_delay: usize,
    /// The FFmpeg binary for codecs other than AV1.
    pub ffmpeg: String,
    /// How far a requested time may be from a frame's (LeRobot's `tolerance_s`).
    pub tolerance_s: f64,
    /// Decode AV1 through FFmpeg too (comparisons; normally AV1 needs no FFmpeg).
    pub force_ffmpeg: bool,
}

impl Default for DecodeOptions {
    fn default() -> Self {
        DecodeOptions {
            threads: 0,
            frame_delay: 0,
            ffmpeg: "ffmpeg".into(),
            tolerance_s: 1e-4,
            force_ffmpeg: false,
        }
    }
}

/// A decoded frame: YUV planes from the in-process decoder, RGB from FFmpeg.
#[derive(Debug, Clone, PartialEq)]
pub enum Picture {
    /// Planes from the in-process AV1 decoder.
    Yuv(YuvFrame),
    /// RGB24 from FFmpeg.
    Rgb {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// RGB bytes, row-major.
        rgb: Vec<u8>,
        /// Presentation time in the file (s).
        pts_s: f64,
    },
}

impl Picture {
    /// Columns.
    pub fn width(&self) -> u32 {
        match self {
            Picture::Yuv(f) => f.width,
            Picture::Rgb { width, .. } => *width,
        }
    }

    /// Rows.
    pub fn height(&self) -> u32 {
        match self {
            Picture::Yuv(f) => f.height,
            Picture::Rgb { height, .. } => *height,
        }
    }

    /// Presentation time in the file (s).
    pub fn pts_s(&self) -> f64 {
        match self {
            Picture::Yuv(f) => f.pts_s,
            Picture::Rgb { pts_s, .. } => *pts_s,
        }
    }

    /// RGB24 at the frame's size.
    pub fn to_rgb(&self) -> Vec<u8> {
        match self {
            Picture::Yuv(f) => f.to_rgb(),
            Picture::Rgb { rgb, .. } => rgb.clone(),
        }
    }

    /// RGB24 at `width` x `height` (bilinear convolution, SIMD).
    pub fn to_rgb_resized(&self, resizer: &mut Resizer, width: u32, height: u32) -> Option<Vec<u8>> {
        match self {
            Picture::Yuv(f) => f.to_rgb_resized(resizer, width, height),
            Picture::Rgb {
                width: w,
                height: h,
                rgb,
                ..
            } => resize_rgb(resizer, *w, *h, rgb, width, height),
        }
    }
}

/// Resizes RGB24 with a bilinear convolution (what `image`'s Triangle filter computes).
pub fn resize_rgb(resizer: &mut Resizer, w: u32, h: u32, rgb: &[u8], width: u32, height: u32) -> Option<Vec<u8>> {
    if (w, h) == (width, height) {
        return (rgb.len() == w as usize * h as usize * 3).then(|| rgb.to_vec());
    }
    crate::yuv::resize_bilinear::<fast_image_resize::pixels::U8x3>(resizer, rgb, w, h, width, height)
}

impl VideoFile {
    /// Decodes the frames nearest `times` (seconds in the file), in order. Only the samples
    /// they need are read: from the keyframe before each to the frame itself (what lies
    /// between a wanted frame and the next one's keyframe is skipped).
    pub fn decode(&self, times: &[f64], options: &DecodeOptions) -> Result<Frames<'_>> {
        let selection = self.select(times, options.tolerance_s)?;
        self.decode_selection(selection, options)
    }

    /// Decodes the frames of a selection (presentation indices).
    pub fn decode_selection(&self, selection: Selection, options: &DecodeOptions) -> Result<Frames<'_>> {
        let wanted = selection.frames;
        let backend = match (wanted.first(), wanted.last()) {
            (Some(&first), Some(&last)) if self.info.codec.in_process() && !options.force_ffmpeg => {
                let decoder =
                    Decoder::new(options.threads, options.frame_delay).map_err(|reason| VideoError::Decode {
                        path: self.path.clone(),
                        reason,
                    })?;
                let reader = File::open(&self.path).map_err(|e| VideoError::io(&self.path, e))?;
                let positions = self.decode_positions();
                let at = |p: usize| positions.get(p).copied().unwrap_or(0);
                let end = wanted.iter().map(|&p| at(p)).max().unwrap_or(0).max(at(last)) + 1;
                // Where decoding may start for each wanted frame: a request for scattered
                // frames (lerobot's statistics sample) skips the samples between them.
                let starts = wanted.iter().map(|&p| self.sync_at_or_before(at(p))).collect();
                Backend::Av1(Box::new(Av1State {
                    decoder,
                    reader,
                    position: self.decode_start(first),
                    end,
                    starts,
                    read: 0,
                    pending: None,
                    buffer: Vec::new(),
                    idle: 0,
                }))
            }
            (Some(&first), Some(&last)) => Backend::Ffmpeg(FfmpegState::spawn(self, first, last, options)?),
            _ => Backend::Done,
        };
        Ok(Frames {
            file: self,
            backend,
            wanted,
            next: 0,
        })
    }
}

/// The decoded frames of one request, in presentation order.
#[derive(Debug)]
pub struct Frames<'a> {
    file: &'a VideoFile,
    backend: Backend,
    wanted: Vec<usize>,
    next: usize,
}

#[derive(Debug)]
enum Backend {
    Av1(Box<Av1State>),
    Ffmpeg(FfmpegState),
    Done,
}

#[derive(Debug)]
struct Av1State {
    decoder: Decoder,
    reader: File,
    /// Next decode position to send, and one past the last that is needed.
    position: usize,
    end: usize,
    /// Per wanted frame, the decode position of the sync sample before it.
    starts: Vec<usize>,
    /// Samples read so far.
    read: usize,
    pending: Option<Data>,
    buffer: Vec<u8>,
    /// Empty answers since the last data was sent: dav1d enters drain mode on the first
    /// `get_picture` after the input ends and only then hands out frames held by its frame
    /// threads.
    idle: u8,
}

impl Frames<'_> {
    /// How many frames this request yields.
    pub fn len(&self) -> usize {
        self.wanted.len()
    }

    /// Whether the request selected no frame.
    pub fn is_empty(&self) -> bool {
        self.wanted.is_empty()
    }

    /// Compressed samples this request has sent to the in-process decoder so far: the frames
    /// it yields and their references, from the keyframe before each (0 for FFmpeg).
    pub fn samples_read(&self) -> usize {
        match &self.backend {
            Backend::Av1(state) => state.read,
            _ => 0,
        }
    }

    fn next_av1(&mut self) -> Result<Option<Picture>> {
        let file = self.file;
        let decode_error = |reason: String| VideoError::Decode {
            path: file.path.clone(),
            reason,
        };
        loop {
            let Some(&want) = self.wanted.get(self.next) else {
                return Ok(None);
            };
            let Backend::Av1(state) = &mut self.backend else {
                return Ok(None);
            };
            let picture = state.decoder.picture().map_err(decode_error)?;
            if let Some(picture) = picture {
                state.idle = 0;
                let index = usize::try_from(picture.timestamp()).unwrap_or(usize::MAX);
                if index < want {
                    continue; // decoded only as a reference for a wanted frame
                }
                if index > want {
                    return Err(decode_error(format!(
                        "frame {want} ({:.6} s) was not produced; the decoder went on to frame {index}",
                        self.file.samples.get(want).map(|s| s.pts_s).unwrap_or(f64::NAN)
                    )));
                }
                self.next += 1;
                return picture_to_yuv(self.file, &picture, want).map(|f| Some(Picture::Yuv(f)));
            }
            if let Some(mut data) = state.pending.take() {
                let sent = state.decoder.send(&mut data).map_err(|r| VideoError::Sample {
                    path: self.file.path.clone(),
                    sample: state.position.saturating_sub(1),
                    offset: 0,
                    reason: r,
                })?;
                if sent == Sent::Again && !data.is_empty() {
                    state.pending = Some(data);
                }
                continue;
            }
            // Everything wanted before `want` was produced, so when its keyframe lies ahead
            // the samples up to it feed no wanted frame: a sync sample decodes without them.
            if let Some(&start) = state.starts.get(self.next) {
                state.position = state.position.max(start);
            }
            if state.position < state.end {
                let Some((frame, sample)) = self
                    .file
                    .decode_order
                    .get(state.position)
                    .and_then(|&frame| Some((frame, *self.file.samples.get(frame)?)))
                else {
                    state.position = state.end;
                    continue;
                };
                state.position += 1;
                state.read += 1;
                state.buffer.resize(sample.size as usize, 0);
                let read = state
                    .reader
                    .seek(SeekFrom::Start(sample.offset))
                    .and_then(|_| state.reader.read_exact(&mut state.buffer));
                read.map_err(|e| VideoError::io(&self.file.path, e))?;
                let data = Data::new(&state.buffer, frame as i64).map_err(|reason| VideoError::Sample {
                    path: self.file.path.clone(),
                    sample: frame,
                    offset: sample.offset,
                    reason,
                })?;
                state.pending = Some(data);
                continue;
            }
            // Everything needed was sent: ask again (drain), then give up.
            state.idle += 1;
            if state.idle < 3 {
                continue;
            }
            return Err(decode_error(format!(
                "the decoder produced {} of {} requested frames",
                self.next,
                self.wanted.len()
            )));
        }
    }
}

fn picture_to_yuv(file: &VideoFile, picture: &av1::Picture, index: usize) -> Result<YuvFrame> {
    let unsupported = |what: &str, expected: &str, got: String| VideoError::Unsupported {
        path: file.path.clone(),
        what: what.into(),
        expected: expected.into(),
        got,
    };
    if picture.bits_per_component() != 8 {
        return Err(unsupported(
            "bit depth",
            "8-bit video (LeRobot writes yuv420p)",
            format!("{} bits", picture.bits_per_component()),
        ));
    }
    let layout = match picture.layout() {
        Some(Layout::I400) => ChromaLayout::I400,
        Some(Layout::I420) => ChromaLayout::I420,
        Some(Layout::I422) => ChromaLayout::I422,
        Some(Layout::I444) => ChromaLayout::I444,
        None => {
            return Err(unsupported(
                "chroma layout",
                "4:0:0, 4:2:0, 4:2:2 or 4:4:4",
                "unknown".into(),
            ));
        }
    };
    let (matrix, full_range) = picture.color();
    let matrix = match matrix {
        av1::Matrix::Bt601 => ColorMatrix::Bt601,
        av1::Matrix::Bt709 => ColorMatrix::Bt709,
        av1::Matrix::Identity => ColorMatrix::Identity,
    };
    let packed = |i: usize| -> Result<Vec<u8>> {
        let (bytes, stride, w, h) = picture
            .plane(i)
            .ok_or_else(|| unsupported("picture plane", "8-bit planes", format!("plane {i} missing")))?;
        let mut out = Vec::with_capacity(w * h);
        // `plane` gives `h` rows of `stride` bytes, the last at least `w`.
        for line in bytes.chunks(stride.max(1)).take(h) {
            out.extend_from_slice(line.get(..w).unwrap_or(line));
        }
        Ok(out)
    };
    let (u, v) = if layout == ChromaLayout::I400 {
        (Vec::new(), Vec::new())
    } else {
        (packed(1)?, packed(2)?)
    };
    Ok(YuvFrame {
        width: picture.width() as u32,
        height: picture.height() as u32,
        layout,
        matrix,
        full_range,
        y: packed(0)?,
        u,
        v,
        pts_s: file.samples.get(index).map(|s| s.pts_s).unwrap_or(f64::NAN),
    })
}

/// FFmpeg decoding `count` frames from `first` to RGB24 on a pipe.
#[derive(Debug)]
struct FfmpegState {
    child: Child,
    stdout: ChildStdout,
    /// Presentation index of the next frame on the pipe.
    index: usize,
    frame_bytes: usize,
    width: u32,
    height: u32,
}

impl FfmpegState {
    fn spawn(file: &VideoFile, first: usize, last: usize, options: &DecodeOptions) -> Result<Self> {
        let (width, height) = (file.info.width, file.info.height);
        if width == 0 || height == 0 {
            return Err(VideoError::Container {
                path: file.path.clone(),
                reason: "video track of size 0".into(),
            });
        }
        // Seek a quarter frame before the first wanted frame: FFmpeg's accurate seek then
        // drops every frame before it and keeps this one despite rounding.
        let pts_of = |i: usize| file.samples.get(i).map(|s| s.pts_s);
        let pts = pts_of(first).unwrap_or(0.0);
        let before = first
            .checked_sub(1)
            .and_then(pts_of)
            .map_or(0.0, |previous| (pts - previous) / 4.0);
        let seek = (pts - before).max(0.0);
        let count = last - first + 1;
        let spawned = Command::new(&options.ffmpeg)
            .args(["-nostdin", "-v", "error", "-ss", &format!("{seek:.6}"), "-i"])
            .arg(&file.path)
            .args([
                "-frames:v",
                &count.to_string(),
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
                "-",
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn();
        let mut child = spawned.map_err(|e| VideoError::FfmpegMissing {
            path: file.path.clone(),
            codec: file.info.codec.to_string(),
            binary: options.ffmpeg.clone(),
            reason: e.to_string(),
        })?;
        let stdout = child.stdout.take().ok_or_else(|| VideoError::Ffmpeg {
            path: file.path.clone(),
            reason: "no stdout pipe".into(),
        })?;
        Ok(FfmpegState {
            child,
            stdout,
            index: first,
            frame_bytes: width as usize * height as usize * 3,
            width,
            height,
        })
    }

    fn failure(&mut self) -> String {
        let mut stderr = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut stderr);
        }
        let status = self.child.wait().map(|s| s.to_string()).unwrap_or_default();
        stderr
            .lines()
            .last()
            .map(str::to_owned)
            .unwrap_or_else(|| format!("exited ({status})"))
    }
}

impl Drop for FfmpegState {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Frames<'_> {
    fn next_ffmpeg(&mut self) -> Result<Option<Picture>> {
        loop {
            let Some(&want) = self.wanted.get(self.next) else {
                return Ok(None);
            };
            let Backend::Ffmpeg(state) = &mut self.backend else {
                return Ok(None);
            };
            let mut rgb = vec![0u8; state.frame_bytes];
            if let Err(e) = state.stdout.read_exact(&mut rgb) {
                let reason = match e.kind() {
                    std::io::ErrorKind::UnexpectedEof => format!(
                        "{} ({} of {} frames decoded)",
                        state.failure(),
                        self.next,
                        self.wanted.len()
                    ),
                    _ => e.to_string(),
                };
                return Err(VideoError::Ffmpeg {
                    path: self.file.path.clone(),
                    reason,
                });
            }
            let index = state.index;
            state.index += 1;
            if index < want {
                continue;
            }
            self.next += 1;
            return Ok(Some(Picture::Rgb {
                width: state.width,
                height: state.height,
                rgb,
                pts_s: self.file.samples.get(index).map(|s| s.pts_s).unwrap_or(f64::NAN),
            }));
        }
    }
}

impl Iterator for Frames<'_> {
    type Item = Result<Picture>;

    fn next(&mut self) -> Option<Self::Item> {
        let result = match &self.backend {
            Backend::Av1(_) => self.next_av1(),
            Backend::Ffmpeg(_) => self.next_ffmpeg(),
            Backend::Done => Ok(None),
        };
        match result {
            Ok(Some(picture)) => Some(Ok(picture)),
            Ok(None) => {
                self.backend = Backend::Done;
                None
            }
            Err(e) => {
                // One error ends the request.
                self.backend = Backend::Done;
                self.next = self.wanted.len();
                Some(Err(e))
            }
        }
    }
}
