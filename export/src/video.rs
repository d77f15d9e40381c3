//! Video features of a LeRobot export: each stream's recorded samples as the store kept them
//! (`video.<stream>`), re-muxed without re-encoding into `videos/<key>/chunk-*/file-*.mp4`,
//! many episodes a file one after the other (lerobot's `from_timestamp` / `to_timestamp`),
//! and lerobot's image statistics of the frames as they decode from those files.

use std::path::{Path, PathBuf};

use touchline_store::{EpisodeId, MediaRecord, StreamName, VideoSampleRecord, cpu_threads, par_map};
use touchline_video::{
    Av1Encoder, DecodeOptions, EncodeOptions, EncodedSample, Mp4Writer, TrackFormat, VideoError, VideoFile,
};

use crate::error::{ExportError, Result};
use crate::layout::{AV1_MIN_PSNR_DB, AV1_QUANTIZER, CHUNKS_SIZE, frame_rgb, frame_size, keeps_recorded};
use crate::stats::{FeatureStats, count_pixels, sample_indices};

/// lerobot's `DEFAULT_VIDEO_FILE_SIZE_IN_MB`: a video file is closed once it is this large.
pub(crate) const VIDEO_FILE_MB: u64 = 200;

/// Where an episode's frames are: the file, and the time of its first frame and its end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Placed {
    pub(crate) chunk: u64,
    pub(crate) file: u64,
    pub(crate) from_s: f64,
    pub(crate) to_s: f64,
}

/// One stream's video files as they are written.
#[derive(Debug)]
pub(crate) struct StreamVideos {
    pub(crate) stream: StreamName,
    dir: PathBuf,
    open: Option<OpenFile>,
    next_file: u64,
}

/// What writes an open file: a re-muxer of recorded samples, or an encoder of frames.
#[derive(Debug)]
enum Sink {
    Remux(Mp4Writer),
    Encode(Box<Av1Encoder>),
}

#[derive(Debug)]
struct OpenFile {
    sink: Sink,
    path: PathBuf,
    chunk: u64,
    file: u64,
    episodes: Vec<EpisodeTimes>,
}

/// An episode of a closed file: its id and the file times of the frames lerobot's statistics
/// sample.
#[derive(Debug, Clone)]
pub(crate) struct EpisodeTimes {
    pub(crate) episode: EpisodeId,
    sampled: Vec<f64>,
}

/// A finished video file, waiting for its episodes' statistics (CPU work: decoding).
#[derive(Debug)]
pub(crate) struct ClosedFile {
    pub(crate) stream: StreamName,
    path: PathBuf,
    pub(crate) episodes: Vec<EpisodeTimes>,
    /// An encoded file's frames and what its per-frame PSNR check saw (`None`: re-muxed).
    pub(crate) quality: Option<(usize, touchline_video::EncodeQuality)>,
}

impl StreamVideos {
    pub(crate) fn new(root: &Path, key: &str, stream: &StreamName) -> Self {
        StreamVideos {
            stream: stream.clone(),
            dir: root.join("videos").join(key),
            open: None,
            next_file: 0,
        }
    }

    fn inconsistent(&self, episode: &EpisodeId, expected: impl ToString, got: impl ToString) -> ExportError {
        ExportError::Inconsistent {
            episode: episode.to_string(),
            field: format!("video.{} rows", self.stream),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }

    /// Appends an episode's kept samples (`frames` frames at `fps`) to the open file, or to a
    /// new one where the open file is full or its track differs (sample entry, timescale).
    /// Returns where the episode went and the file closed to make room, if one was.
    pub(crate) fn append(
        &mut self,
        episode: &EpisodeId,
        samples: Vec<VideoSampleRecord>,
        frames: usize,
        fps: u32,
    ) -> Result<(Placed, Option<ClosedFile>)> {
        // Every frame of the episode is shown by exactly one sample, in order.
        let mut shown = vec![None; frames];
        for (k, s) in samples.iter().enumerate() {
            if let Some(f) = s.frame_index {
                match shown.get_mut(f.0 as usize) {
                    Some(slot @ None) => *slot = Some(k),
                    _ => {
                        return Err(self.inconsistent(
                            episode,
                            format!("frames 0..{frames} once each"),
                            format!("frame {}", f.0),
                        ));
                    }
                }
            }
        }
        let shown: Vec<usize> = shown
            .iter()
            .enumerate()
            .map(|(f, k)| k.ok_or_else(|| self.inconsistent(episode, format!("a sample for frame {f}"), "none")))
            .collect::<Result<_>>()?;
        let Some(first) = samples.first() else {
            return Err(self.inconsistent(episode, "recorded samples", "none"));
        };
        let format = TrackFormat {
            sample_entry: first.sample_entry.to_vec(),
            timescale: first.timescale,
            width: 0,
            height: 0,
        };
        if samples
            .iter()
            .any(|s| s.timescale != format.timescale || *s.sample_entry != *format.sample_entry)
        {
            return Err(self.inconsistent(episode, "one sample entry and timescale", "several"));
        }
        let full = |open: &OpenFile| match &open.sink {
            Sink::Remux(writer) => {
                writer.bytes() / (1024 * 1024) >= VIDEO_FILE_MB
                    || writer.format().sample_entry != format.sample_entry
                    || writer.format().timescale != format.timescale
            }
            Sink::Encode(_) => true,
        };
        let keep = self.open.as_ref().is_some_and(|open| !full(open));
        let closed = self.make_room(keep, |me| me.create(format))?;
        let stream = self.stream.to_string();
        let Some(OpenFile {
            sink: Sink::Remux(writer),
            path,
            chunk,
            file,
            episodes,
        }) = self.open.as_mut()
        else {
            return Err(self.inconsistent(episode, "an open video file", "none"));
        };
        let timescale = f64::from(writer.format().timescale);
        let pts: Vec<i64> = samples.iter().map(|s| s.pts).collect();
        let run: Vec<EncodedSample> = samples
            .into_iter()
            .map(|s| EncodedSample {
                data: s.data,
                dts: s.dts,
                pts: s.pts,
                duration: s.duration,
                sync: s.keyframe,
            })
            .collect();
        let shift = writer.append(&run).map_err(|source| ExportError::Video {
            path: path.clone(),
            stream,
            source: Box::new(source),
        })?;
        let time = |frame: usize| {
            shown
                .get(frame)
                .and_then(|&k| pts.get(k))
                .map_or(0.0, |&p| (p + shift) as f64 / timescale)
        };
        let from_s = time(0);
        episodes.push(EpisodeTimes {
            episode: episode.clone(),
            sampled: sample_indices(frames).into_iter().map(time).collect(),
        });
        let placed = Placed {
            chunk: *chunk,
            file: *file,
            from_s,
            to_s: from_s + frames as f64 / f64::from(fps.max(1)),
        };
        Ok((placed, closed))
    }

    /// Encodes an episode's frames (AV1, rav1e; CPU work, for a task off the runtime) onto
    /// the open file, or a new one where that holds `VIDEO_FILE_MB`. Frame `k` is shown at
    /// the episode's start in the file plus its recorded `timestamp`, as lerobot looks it up
    /// (`from_timestamp + timestamp`). Returns where the episode went and the file closed to
    /// make room, if one was.
    pub(crate) fn encode(
        &mut self,
        episode: &EpisodeId,
        timestamps: &[f64],
        rows: &[MediaRecord],
        size: crate::ImageSize,
        fps: u32,
    ) -> Result<(Placed, Option<ClosedFile>)> {
        if rows.len() != timestamps.len() {
            return Err(ExportError::Inconsistent {
                episode: episode.to_string(),
                field: format!("media.{} rows", self.stream),
                expected: timestamps.len().to_string(),
                got: rows.len().to_string(),
            });
        }
        let recorded = keeps_recorded(rows, size);
        let Some(first) = rows.first() else {
            return Err(self.inconsistent(episode, "frames", "none"));
        };
        let (height, width) = frame_size(first, recorded);
        let full = |open: &OpenFile| match &open.sink {
            Sink::Encode(e) => e.bytes() / (1024 * 1024) >= VIDEO_FILE_MB,
            Sink::Remux(_) => true,
        };
        let keep = self.open.as_ref().is_some_and(|open| !full(open));
        let closed = self.make_room(keep, |me| me.create_encoder(height, width, fps))?;
        let stream = self.stream.to_string();
        let Some(OpenFile {
            sink: Sink::Encode(encoder),
            path,
            chunk,
            file,
            episodes,
        }) = self.open.as_mut()
        else {
            return Err(self.inconsistent(episode, "an open video file", "none"));
        };
        let video_error = |source| ExportError::Video {
            path: path.clone(),
            stream: stream.clone(),
            source: Box::new(source),
        };
        let timescale = f64::from(encoder.timescale());
        let start = encoder.end_pts();
        // lerobot's timestamps are the data column's float32 values.
        let recorded_s = |t: &f64| f64::from(*t as f32);
        let t0 = timestamps.first().map_or(0.0, recorded_s);
        let mut times = Vec::with_capacity(timestamps.len());
        for (f, r) in timestamps.iter().zip(rows) {
            let (rgb, got) = frame_rgb(r, recorded).map_err(|reason| ExportError::Image {
                episode: episode.to_string(),
                stream: stream.clone(),
                frame: r.index.0,
                reason,
            })?;
            if got != (height, width) {
                return Err(ExportError::Image {
                    episode: episode.to_string(),
                    stream: stream.clone(),
                    frame: r.index.0,
                    reason: format!("{} x {} pixels, the video is {height} x {width}", got.0, got.1),
                });
            }
            let pts = start + ((recorded_s(f) - t0) * timescale).round() as i64;
            encoder.push_rgb_at(&rgb, pts).map_err(video_error)?;
            times.push(pts as f64 / timescale);
        }
        let from_s = start as f64 / timescale - t0;
        episodes.push(EpisodeTimes {
            episode: episode.clone(),
            sampled: sample_indices(times.len())
                .into_iter()
                .filter_map(|k| times.get(k).copied())
                .collect(),
        });
        let placed = Placed {
            chunk: *chunk,
            file: *file,
            from_s,
            to_s: from_s + timestamps.len() as f64 / f64::from(fps.max(1)),
        };
        Ok((placed, closed))
    }

    /// Closes the open file, if any.
    pub(crate) fn finish(&mut self) -> Result<Option<ClosedFile>> {
        self.open.take().map(|open| self.close(open)).transpose()
    }

    /// Keeps the open file where `keep`, else closes it (if any) and opens `create`'s: the
    /// one place a stream's files roll over, for re-muxed and encoded episodes alike. Returns
    /// the file closed, if one was.
    fn make_room(
        &mut self,
        keep: bool,
        create: impl FnOnce(&mut Self) -> Result<OpenFile>,
    ) -> Result<Option<ClosedFile>> {
        if keep && self.open.is_some() {
            return Ok(None);
        }
        let closed = self.open.take().map(|open| self.close(open)).transpose()?;
        self.open = Some(create(self)?);
        Ok(closed)
    }

    /// The next file's place and path.
    fn next_path(&mut self) -> (u64, u64, PathBuf) {
        let ordinal = self.next_file;
        self.next_file += 1;
        let (chunk, file) = (ordinal / CHUNKS_SIZE, ordinal % CHUNKS_SIZE);
        (
            chunk,
            file,
            self.dir.join(format!("chunk-{chunk:03}/file-{file:03}.mp4")),
        )
    }

    fn create_encoder(&mut self, height: u32, width: u32, fps: u32) -> Result<OpenFile> {
        let (chunk, file, path) = self.next_path();
        let options = EncodeOptions {
            fps,
            quantizer: AV1_QUANTIZER,
            // 4:2:0 cannot hold the colour edges of small frames (a VR-teleop wrist camera's
            // 128 x 96 frames came out at 38.7 dB at any quantizer).
            full_chroma: true,
            min_psnr_db: Some(AV1_MIN_PSNR_DB),
            ..Default::default()
        };
        let encoder = Av1Encoder::create(&path, width, height, &options).map_err(|source| ExportError::Video {
            path: path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        })?;
        Ok(OpenFile {
            sink: Sink::Encode(Box::new(encoder)),
            path,
            chunk,
            file,
            episodes: Vec::new(),
        })
    }

    fn create(&mut self, mut format: TrackFormat) -> Result<OpenFile> {
        let (chunk, file, path) = self.next_path();
        if let Some(info) = TrackFormat::describe(&format.sample_entry) {
            (format.width, format.height) = (info.width, info.height);
        }
        let writer = Mp4Writer::create(&path, format).map_err(|source| ExportError::Video {
            path: path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        })?;
        Ok(OpenFile {
            sink: Sink::Remux(writer),
            path,
            chunk,
            file,
            episodes: Vec::new(),
        })
    }

    fn close(&self, open: OpenFile) -> Result<ClosedFile> {
        let finished = match open.sink {
            Sink::Remux(writer) => writer.finish().map(|_| None),
            Sink::Encode(encoder) => encoder
                .finish()
                .map(|report| report.quality.map(|q| (report.frames, q))),
        };
        let quality = finished.map_err(|source| ExportError::Video {
            path: open.path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        })?;
        Ok(ClosedFile {
            stream: self.stream.clone(),
            path: open.path,
            episodes: open.episodes,
            quality,
        })
    }
}

impl ClosedFile {
    /// lerobot's statistics of each episode of the file, from its sampled frames as they
    /// decode from the file itself; `None` where this build cannot decode the codec (no
    /// FFmpeg for H.264 / HEVC): the caller then takes the training copies.
    pub(crate) fn stats(&self) -> Result<Option<Vec<FeatureStats>>> {
        let video_error = |source| ExportError::Video {
            path: self.path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        };
        let video = VideoFile::open(&self.path).map_err(video_error)?;
        let times: Vec<f64> = self.episodes.iter().flat_map(|e| e.sampled.iter().copied()).collect();
        // Each sampled frame decodes from its own keyframe, so the request splits into
        // contiguous pieces that decode side by side (a file of one long episode would
        // otherwise be one core's work).
        let piece = times.len().div_ceil(cpu_threads().max(1)).max(1);
        let pieces: Vec<&[f64]> = times.chunks(piece).collect();
        let decoded = par_map(
            &pieces,
            |times| -> std::result::Result<Vec<[[u64; 256]; 3]>, VideoError> {
                let mut counts = Vec::with_capacity(times.len());
                for picture in video.decode(
                    times,
                    &DecodeOptions {
                        threads: 1,
                        ..Default::default()
                    },
                )? {
                    let picture = picture?;
                    let mut c = [[0u64; 256]; 3];
                    count_pixels(
                        &mut c,
                        &picture.to_rgb(),
                        picture.height() as usize,
                        picture.width() as usize,
                    );
                    counts.push(c);
                }
                Ok(counts)
            },
        );
        let mut frames = Vec::with_capacity(times.len());
        for piece in decoded {
            match piece {
                Ok(counts) => frames.extend(counts),
                Err(_) if !video.info().codec.in_process() => return Ok(None),
                Err(e) => return Err(video_error(e)),
            }
        }
        let mut frames = frames.into_iter();
        let mut out = Vec::with_capacity(self.episodes.len());
        for e in &self.episodes {
            let mut counts = [[0u64; 256]; 3];
            for _ in &e.sampled {
                let Some(c) = frames.next() else {
                    return Err(ExportError::Inconsistent {
                        episode: e.episode.to_string(),
                        field: format!("{} frames", self.path.display()),
                        expected: format!("{} sampled frames", e.sampled.len()),
                        got: "fewer".into(),
                    });
                };
                for (total, channel) in counts.iter_mut().zip(c) {
                    for (t, n) in total.iter_mut().zip(channel) {
                        *t += n;
                    }
                }
            }
            if let Some(s) = FeatureStats::of_u8_counts(&counts, e.sampled.len() as u64) {
                out.push(s);
            }
        }
        Ok(Some(out))
    }
}
