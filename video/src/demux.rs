//! MP4 demuxing (re_mp4, Rerun's demuxer): the video track's samples, their byte ranges and
//! presentation times, and which of them a list of requested timestamps selects.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use crate::error::{Result, VideoError};

/// Largest compressed sample accepted (a 4K AV1 keyframe is a few MB).
const MAX_SAMPLE_BYTES: u64 = 64 << 20;

/// The codec of a video track.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Codec {
    /// AV1 (decoded in process).
    Av1,
    /// H.264 (FFmpeg).
    H264,
    /// HEVC (FFmpeg).
    Hevc,
    /// VP8 (FFmpeg).
    Vp8,
    /// VP9 (FFmpeg).
    Vp9,
    /// Another codec, by its sample-entry name.
    Other(String),
}

impl Codec {
    /// Decoded in process (no FFmpeg needed).
    pub fn in_process(&self) -> bool {
        matches!(self, Codec::Av1)
    }
}

impl std::fmt::Display for Codec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Codec::Av1 => f.write_str("AV1"),
            Codec::H264 => f.write_str("H.264"),
            Codec::Hevc => f.write_str("HEVC"),
            Codec::Vp8 => f.write_str("VP8"),
            Codec::Vp9 => f.write_str("VP9"),
            Codec::Other(name) => write!(f, "`{name}`"),
        }
    }
}

/// One compressed sample of the video track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SampleRef {
    pub offset: u64,
    pub size: u64,
    pub pts_s: f64,
    pub sync: bool,
    /// Decode and presentation times in the track's timescale, as the file has them
    /// (re_mp4 shifts both so that the first presentation is at 0).
    pub dts: i64,
    pub pts: i64,
    pub duration: u32,
}

/// What a video file holds.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// The track's codec.
    pub codec: Codec,
    /// The codec string (e.g. `av01.0.04M.08`), where the demuxer knows it.
    pub codec_string: Option<String>,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Samples (frames) in the track.
    pub frames: usize,
    /// Presentation time of the last frame's end (s).
    pub duration_s: f64,
}

/// An MP4 file's video track, demuxed (headers only: the samples stay on disk).
#[derive(Debug, Clone)]
pub struct VideoFile {
    pub(crate) path: PathBuf,
    pub(crate) info: VideoInfo,
    /// In presentation order.
    pub(crate) samples: Vec<SampleRef>,
    /// Decode order: `decode_order[i]` is the presentation index of the i-th sample to decode.
    pub(crate) decode_order: Vec<usize>,
    /// Ticks a second of the video track.
    pub(crate) timescale: u32,
    /// The track's sample entry (`av01` with its `av1C`, `avc1` with its `avcC`, ...) as
    /// written; `None` where the boxes could not be walked (the samples still decode).
    pub(crate) sample_entry: Option<std::sync::Arc<[u8]>>,
}

/// One compressed sample as a file holds it: its bytes and its times in the track's timescale.
#[derive(Clone, PartialEq, Eq)]
pub struct EncodedSample {
    /// The sample's bytes (an AV1 temporal unit, an H.264 / HEVC access unit, ...).
    pub data: Vec<u8>,
    /// Decode time (ticks).
    pub dts: i64,
    /// Presentation time (ticks).
    pub pts: i64,
    /// Duration (ticks).
    pub duration: u32,
    /// A sync sample (decodable on its own).
    pub sync: bool,
}

impl std::fmt::Debug for EncodedSample {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EncodedSample")
            .field("bytes", &self.data.len())
            .field("dts", &self.dts)
            .field("pts", &self.pts)
            .field("duration", &self.duration)
            .field("sync", &self.sync)
            .finish()
    }
}

/// Largest `moov` read for its sample entry (a long recording's sample tables are a few MB).
const MAX_MOOV_BYTES: u64 = 256 << 20;

/// The video track's sample entry, from the file's top-level `moov` (found by walking the
/// top-level box headers). `None` where there is no such box or entry.
fn read_sample_entry(path: &Path, size: u64) -> Result<Option<Vec<u8>>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = File::open(path).map_err(|e| VideoError::io(path, e))?;
    let mut at = 0u64;
    let mut head = [0u8; 16];
    while at < size {
        let len = usize::try_from((size - at).min(16)).unwrap_or(16);
        file.seek(SeekFrom::Start(at)).map_err(|e| VideoError::io(path, e))?;
        let head = head.get_mut(..len).unwrap_or_default();
        file.read_exact(head).map_err(|e| VideoError::io(path, e))?;
        let Some((kind, header, box_size)) = crate::boxes::top_level_header(head, size, at) else {
            return Ok(None);
        };
        if &kind == b"moov" {
            if box_size > MAX_MOOV_BYTES {
                return Err(container(
                    path,
                    format!("moov of {box_size} bytes (at most {MAX_MOOV_BYTES})"),
                ));
            }
            let mut body = vec![0u8; usize::try_from(box_size - header).unwrap_or(0)];
            file.seek(SeekFrom::Start(at + header))
                .map_err(|e| VideoError::io(path, e))?;
            file.read_exact(&mut body).map_err(|e| VideoError::io(path, e))?;
            return Ok(crate::boxes::video_sample_entry(&body));
        }
        at += box_size;
    }
    Ok(None)
}

/// The samples that requested timestamps select: presentation indices, strictly increasing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Selection {
    /// Presentation indices of the selected frames.
    pub frames: Vec<usize>,
}

fn container(path: &Path, reason: impl std::fmt::Display) -> VideoError {
    VideoError::Container {
        path: path.to_owned(),
        reason: reason.to_string(),
    }
}

impl VideoFile {
    /// Reads the file's boxes (not its media data) and its first video track.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| VideoError::io(path, e))?;
        let metadata = file.metadata().map_err(|e| VideoError::io(path, e))?;
        if !metadata.is_file() {
            return Err(container(path, "not a regular file"));
        }
        let size = metadata.len();
        let reader = BufReader::new(file);
        // re_mp4 reports malformed boxes as errors; a panic inside it is turned into one too,
        // so that hostile bytes cannot take the process down.
        let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| re_mp4::Mp4::read(reader, size)))
            .map_err(|_| container(path, "the MP4 parser failed on this file"))?
            .map_err(|e| container(path, e))?;
        let mut video = Self::from_mp4(path, &parsed, size)?;
        video.sample_entry = read_sample_entry(path, size)?.map(Into::into);
        Ok(video)
    }

    fn from_mp4(path: &Path, mp4: &re_mp4::Mp4, file_size: u64) -> Result<Self> {
        let tracks = mp4.tracks();
        let Some(track) = tracks.values().find(|t| t.kind == Some(re_mp4::TrackKind::Video)) else {
            let kinds: Vec<String> = tracks
                .values()
                .map(|t| t.kind.map(|k| k.to_string()).unwrap_or_else(|| "unknown".into()))
                .collect();
            return Err(VideoError::NoVideoTrack {
                path: path.to_owned(),
                tracks: if kinds.is_empty() {
                    "none".into()
                } else {
                    kinds.join(", ")
                },
            });
        };
        let codec = match &track.trak(mp4).mdia.minf.stbl.stsd.contents {
            re_mp4::StsdBoxContent::Av01(_) => Codec::Av1,
            re_mp4::StsdBoxContent::Avc1(_) => Codec::H264,
            re_mp4::StsdBoxContent::Hev1(_) | re_mp4::StsdBoxContent::Hvc1(_) => Codec::Hevc,
            re_mp4::StsdBoxContent::Vp08(_) => Codec::Vp8,
            re_mp4::StsdBoxContent::Vp09(_) => Codec::Vp9,
            other => Codec::Other(format!("{other:?}").chars().take(24).collect()),
        };
        let Some(timescale_ticks) = u32::try_from(track.timescale).ok().filter(|&t| t > 0) else {
            return Err(container(path, format!("video track timescale {}", track.timescale)));
        };
        let timescale = track.timescale as f64;
        let mut samples = Vec::with_capacity(track.samples.len());
        for (i, s) in track.samples.iter().enumerate() {
            if s.size == 0 || s.size > MAX_SAMPLE_BYTES || s.offset.saturating_add(s.size) > file_size {
                return Err(VideoError::Sample {
                    path: path.to_owned(),
                    sample: i,
                    offset: s.offset,
                    reason: format!(
                        "{} bytes at byte {} do not fit the file ({file_size} bytes, at most {MAX_SAMPLE_BYTES} per sample)",
                        s.size, s.offset
                    ),
                });
            }
            samples.push((
                s.composition_timestamp,
                SampleRef {
                    offset: s.offset,
                    size: s.size,
                    pts_s: s.composition_timestamp as f64 / timescale,
                    sync: s.is_sync,
                    dts: s.decode_timestamp,
                    pts: s.composition_timestamp,
                    duration: u32::try_from(s.duration).unwrap_or(u32::MAX),
                },
            ));
        }
        // Presentation order; ties keep decode order.
        let mut order: Vec<(usize, &(i64, SampleRef))> = samples.iter().enumerate().collect();
        order.sort_by_key(|&(i, (pts, _))| (*pts, i));
        let mut presentation_of_decode = vec![0usize; samples.len()];
        for (p, &(d, _)) in order.iter().enumerate() {
            if let Some(slot) = presentation_of_decode.get_mut(d) {
                *slot = p;
            }
        }
        let by_presentation: Vec<SampleRef> = order.iter().map(|&(_, &(_, sample))| sample).collect();
        let duration_s = by_presentation
            .last()
            .map(|s| {
                s.pts_s
                    + track
                        .samples
                        .last()
                        .map(|l| l.duration as f64 / timescale)
                        .unwrap_or(0.0)
            })
            .unwrap_or(0.0);
        Ok(VideoFile {
            path: path.to_owned(),
            info: VideoInfo {
                codec,
                codec_string: track.codec_string(mp4),
                width: u32::from(track.width),
                height: u32::from(track.height),
                frames: by_presentation.len(),
                duration_s,
            },
            samples: by_presentation,
            decode_order: presentation_of_decode,
            timescale: timescale_ticks,
            sample_entry: None,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its video track.
    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    /// Ticks a second of the video track (its `mdhd` timescale).
    pub fn timescale(&self) -> u32 {
        self.timescale
    }

    /// The video track's sample entry as written (its codec configuration: `av1C`, `avcC`,
    /// `hvcC`, ... and the rest of the entry), what a re-mux copies.
    pub fn sample_entry(&self) -> Option<&[u8]> {
        self.sample_entry.as_deref()
    }

    /// The compressed samples that show frames `first..=last` (presentation indices), in
    /// decode order, read from the file: from the sync sample before `first` to the last
    /// sample any of those frames needs. Each comes with its presentation index.
    pub fn encoded_run(&self, first: usize, last: usize) -> Result<Vec<(usize, EncodedSample)>> {
        if first > last || last >= self.samples.len() {
            return Err(container(
                &self.path,
                format!("frames {first}..={last} of a track of {}", self.samples.len()),
            ));
        }
        let position = self.decode_positions();
        let end = position
            .get(first..=last)
            .and_then(|p| p.iter().max().copied())
            .unwrap_or(0);
        let start = self.decode_start(first);
        let mut file = File::open(&self.path).map_err(|e| VideoError::io(&self.path, e))?;
        let mut out = Vec::with_capacity(end.saturating_sub(start) + 1);
        for d in start..=end {
            let Some((p, s)) = self.decode_order.get(d).and_then(|&p| Some((p, self.samples.get(p)?))) else {
                continue;
            };
            let mut data = vec![0u8; usize::try_from(s.size).unwrap_or(0)];
            std::io::Seek::seek(&mut file, std::io::SeekFrom::Start(s.offset))
                .map_err(|e| VideoError::io(&self.path, e))?;
            std::io::Read::read_exact(&mut file, &mut data).map_err(|e| VideoError::io(&self.path, e))?;
            out.push((
                p,
                EncodedSample {
                    data,
                    dts: s.dts,
                    pts: s.pts,
                    duration: s.duration,
                    sync: s.sync,
                },
            ));
        }
        Ok(out)
    }

    /// Presentation time of every frame, seconds.
    pub fn frame_times(&self) -> Vec<f64> {
        self.samples.iter().map(|s| s.pts_s).collect()
    }

    /// The frame nearest each requested time (seconds in the file), each within
    /// `tolerance_s`, as LeRobot selects frames (`tolerance_s`, 1e-4 s by default there).
    pub fn select(&self, times: &[f64], tolerance_s: f64) -> Result<Selection> {
        let mut frames = Vec::with_capacity(times.len());
        let mut cursor = 0usize;
        for &t in times {
            let nearest = nearest_at_or_after(&self.samples, cursor, t);
            let pts = |i: usize| self.samples.get(i).map_or(f64::NAN, |s| s.pts_s);
            let ok = nearest.is_some_and(|i| (pts(i) - t).abs() <= tolerance_s);
            let Some(i) = nearest.filter(|_| ok && t.is_finite()) else {
                return Err(VideoError::Timestamp {
                    path: self.path.clone(),
                    requested: t,
                    nearest: nearest
                        .map(|i| format!("{:.6} s", pts(i)))
                        .unwrap_or_else(|| "none after the previous frame".into()),
                    tolerance_s,
                    frames: self.samples.len(),
                    duration_s: self.info.duration_s,
                });
            };
            frames.push(i);
            cursor = i + 1;
        }
        Ok(Selection { frames })
    }

    /// The decode position decoding must start from to output frame `first` (a presentation
    /// index): the last sync sample at or before it in decode order.
    pub(crate) fn decode_start(&self, first: usize) -> usize {
        self.sync_at_or_before(self.decode_position(first))
    }

    /// The decode position of the sync sample at or before decode position `target` (0 where
    /// none is marked).
    pub(crate) fn sync_at_or_before(&self, target: usize) -> usize {
        let sync = |d: usize| {
            self.decode_order
                .get(d)
                .and_then(|&p| self.samples.get(p))
                .is_some_and(|s| s.sync)
        };
        let mut start = target;
        while start > 0 && !sync(start) {
            start -= 1;
        }
        start
    }

    /// Each presentation index's decode position (the inverse of `decode_order`), for requests
    /// that look up many frames.
    pub(crate) fn decode_positions(&self) -> Vec<usize> {
        let mut position = vec![0usize; self.samples.len()];
        for (d, &p) in self.decode_order.iter().enumerate() {
            if let Some(slot) = position.get_mut(p) {
                *slot = d;
            }
        }
        position
    }
}

impl VideoFile {
    /// Where presentation index `frame` sits in decode order.
    pub(crate) fn decode_position(&self, frame: usize) -> usize {
        self.decode_order.iter().position(|&p| p == frame).unwrap_or(0)
    }
}

/// The index (>= `from`) whose time is nearest `t`.
fn nearest_at_or_after(samples: &[SampleRef], from: usize, t: f64) -> Option<usize> {
    let tail = samples.get(from..)?;
    if tail.is_empty() {
        return None;
    }
    let k = tail.partition_point(|s| s.pts_s < t);
    let candidates = [k.checked_sub(1), Some(k).filter(|&k| k < tail.len())];
    candidates
        .into_iter()
        .flatten()
        .min_by(|&a, &b| {
            let distance = |i: usize| tail.get(i).map_or(f64::INFINITY, |s| (s.pts_s - t).abs());
            distance(a).total_cmp(&distance(b))
        })
        .map(|k| k + from)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(times: &[f64], sync_every: usize) -> VideoFile {
        VideoFile {
            path: PathBuf::from("v.mp4"),
            info: VideoInfo {
                codec: Codec::Av1,
                codec_string: None,
                width: 2,
                height: 2,
                frames: times.len(),
                duration_s: times.last().copied().unwrap_or(0.0),
            },
            samples: times
                .iter()
                .enumerate()
                .map(|(i, &t)| SampleRef {
                    offset: 0,
                    size: 1,
                    pts_s: t,
                    sync: i % sync_every == 0,
                    dts: i as i64,
                    pts: i as i64,
                    duration: 1,
                })
                .collect(),
            decode_order: (0..times.len()).collect(),
            timescale: 30,
            sample_entry: None,
        }
    }

    #[test]
    fn selects_the_nearest_frame_within_tolerance() {
        let times: Vec<f64> = (0..10).map(|k| k as f64 / 30.0).collect();
        let v = file(&times, 4);
        let picked = v
            .select(&[2.0 / 30.0 + 1e-6, 3.0 / 30.0, 5.0 / 30.0 - 1e-6], 1e-4)
            .unwrap();
        assert_eq!(picked.frames, vec![2, 3, 5]);
        assert_eq!(v.decode_start(5), 4);
        assert_eq!(v.decode_start(3), 0);
        let err = v.select(&[0.5 / 30.0], 1e-4).unwrap_err().to_string();
        assert!(err.contains("v.mp4") && err.contains("no frame at 0.016667"), "{err}");
        // Past the end, and a repeated time (each frame is used once, in order).
        assert!(v.select(&[1.0], 1e-4).is_err());
        assert!(v.select(&[0.1, 0.1], 1e-4).is_err());
    }
}
