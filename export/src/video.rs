//! Video features of a LeRobot export: each stream's recorded samples as the store kept them
//! (`video.<stream>`), re-muxed without re-encoding into `videos/<key>/chunk-*/file-*.mp4`,
//! many episodes a file one after the other (lerobot's `from_timestamp` / `to_timestamp`),
//! and lerobot's image statistics of the frames as they decode from those files.

use std::path::{Path, PathBuf};

use touchline_store::{EpisodeId, StreamName, VideoSampleRecord, cpu_threads, par_map};
use touchline_video::{DecodeOptions, EncodedSample, Mp4Writer, TrackFormat, VideoError, VideoFile};

use crate::error::{ExportError, Result};
use crate::layout::CHUNKS_SIZE;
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

#[derive(Debug)]
struct OpenFile {
    writer: Mp4Writer,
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
        let full = |open: &OpenFile| {
            open.writer.bytes() / (1024 * 1024) >= VIDEO_FILE_MB
                || open.writer.format().sample_entry != format.sample_entry
                || open.writer.format().timescale != format.timescale
        };
        let closed = match self.open.take() {
            Some(open) if !full(&open) => {
                self.open = Some(open);
                None
            }
            other => {
                let closed = other.map(|open| self.close(open)).transpose()?;
                self.open = Some(self.create(format)?);
                closed
            }
        };
        let Some(open) = self.open.as_mut() else {
            return Err(self.inconsistent(episode, "an open video file", "none"));
        };
        let timescale = f64::from(open.writer.format().timescale);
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
        let shift = open.writer.append(&run).map_err(|source| ExportError::Video {
            path: open.path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        })?;
        let time = |frame: usize| {
            shown
                .get(frame)
                .and_then(|&k| pts.get(k))
                .map_or(0.0, |&p| (p + shift) as f64 / timescale)
        };
        let from_s = time(0);
        open.episodes.push(EpisodeTimes {
            episode: episode.clone(),
            sampled: sample_indices(frames).into_iter().map(time).collect(),
        });
        let placed = Placed {
            chunk: open.chunk,
            file: open.file,
            from_s,
            to_s: from_s + frames as f64 / f64::from(fps.max(1)),
        };
        Ok((placed, closed))
    }

    /// Closes the open file, if any.
    pub(crate) fn finish(&mut self) -> Result<Option<ClosedFile>> {
        self.open.take().map(|open| self.close(open)).transpose()
    }

    fn create(&mut self, mut format: TrackFormat) -> Result<OpenFile> {
        let ordinal = self.next_file;
        self.next_file += 1;
        let (chunk, file) = (ordinal / CHUNKS_SIZE, ordinal % CHUNKS_SIZE);
        let path = self.dir.join(format!("chunk-{chunk:03}/file-{file:03}.mp4"));
        if let Some(info) = TrackFormat::describe(&format.sample_entry) {
            (format.width, format.height) = (info.width, info.height);
        }
        let writer = Mp4Writer::create(&path, format).map_err(|source| ExportError::Video {
            path: path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        })?;
        Ok(OpenFile {
            writer,
            path,
            chunk,
            file,
            episodes: Vec::new(),
        })
    }

    fn close(&self, open: OpenFile) -> Result<ClosedFile> {
        open.writer.finish().map_err(|source| ExportError::Video {
            path: open.path.clone(),
            stream: self.stream.to_string(),
            source: Box::new(source),
        })?;
        Ok(ClosedFile {
            stream: self.stream.clone(),
            path: open.path,
            episodes: open.episodes,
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
