//! MP4 muxing of compressed samples as they are, without re-encoding: one video track whose
//! sample entry is copied byte for byte (the recorder's `av01` + `av1C`, `avc1` + `avcC`, ...),
//! runs of samples appended one after the other on one timeline, `moov` at the end.
//! mp4-atom writes the sample tables; the sample entry goes into `stsd` as written.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use mp4_atom::{
    Co64, Ctts, CttsEntry, Dinf, Dref, Edts, Elst, ElstEntry, Encode, Ftyp, Hdlr, Mdhd, Mvhd, Stco, Stsc, StscEntry,
    Stss, Stsz, StszSamples, Stts, SttsEntry, Tkhd, Url, Vmhd,
};

use crate::boxes::boxed;
use crate::demux::EncodedSample;
use crate::error::{Result, VideoError};

/// What every sample of one output track shares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrackFormat {
    /// The sample entry box, whole, as the source wrote it.
    pub sample_entry: Vec<u8>,
    /// Ticks a second.
    pub timescale: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

/// A sample as written: where, how large, and its times on the output timeline.
#[derive(Debug, Clone, Copy)]
struct Written {
    offset: u64,
    size: u32,
    dts: i64,
    pts: i64,
    duration: u32,
    sync: bool,
}

/// An MP4 file being written, sample run by sample run.
#[derive(Debug)]
pub struct Mp4Writer {
    path: PathBuf,
    out: BufWriter<File>,
    format: TrackFormat,
    samples: Vec<Written>,
    mdat_start: u64,
    offset: u64,
    /// End of the timeline so far: the largest `pts + duration`, and `dts + duration` of the last sample.
    end_pts: i64,
    end_dts: i64,
}

fn mux_error(path: &Path, reason: impl std::fmt::Display) -> VideoError {
    VideoError::Encode {
        path: path.to_owned(),
        reason: reason.to_string(),
    }
}

impl TrackFormat {
    /// What the sample entry says of the stream (codec, size, pixel format).
    pub fn describe(sample_entry: &[u8]) -> Option<crate::EntryInfo> {
        crate::boxes::describe_entry(sample_entry)
    }
}

impl Mp4Writer {
    /// Creates `path` (its folder too) and writes `ftyp` and the start of `mdat`.
    pub fn create(path: &Path, format: TrackFormat) -> Result<Self> {
        if format.timescale == 0 {
            return Err(mux_error(path, "timescale 0"));
        }
        if format.sample_entry.len() < 8 {
            return Err(mux_error(path, "no sample entry"));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| VideoError::io(dir, e))?;
        }
        let file = File::create(path).map_err(|e| VideoError::io(path, e))?;
        let mut out = BufWriter::new(file);
        let codec = format.sample_entry.get(4..8).unwrap_or_default();
        let mut head = Vec::new();
        let mut brands = vec![b"isom".into(), b"iso2".into(), b"mp41".into()];
        if codec == b"av01" {
            brands.push(b"av01".into());
        }
        Ftyp {
            major_brand: b"isom".into(),
            minor_version: 512,
            compatible_brands: brands,
        }
        .encode(&mut head)
        .map_err(|e| mux_error(path, e))?;
        let mdat_start = head.len() as u64;
        // A 64-bit mdat header, its size patched at the end.
        head.extend_from_slice(&1u32.to_be_bytes());
        head.extend_from_slice(b"mdat");
        head.extend_from_slice(&0u64.to_be_bytes());
        out.write_all(&head).map_err(|e| VideoError::io(path, e))?;
        Ok(Mp4Writer {
            path: path.to_owned(),
            out,
            format,
            samples: Vec::new(),
            mdat_start,
            offset: head.len() as u64,
            end_pts: 0,
            end_dts: 0,
        })
    }

    /// The track's format.
    pub fn format(&self) -> &TrackFormat {
        &self.format
    }

    /// Bytes written so far (the `moov` still to come is small beside them).
    pub fn bytes(&self) -> u64 {
        self.offset
    }

    /// Samples written so far.
    pub fn samples(&self) -> usize {
        self.samples.len()
    }

    /// Appends a run of samples (decode order, times in this track's timescale, starting with
    /// a sync sample) after everything written so far, shifted as one so that the run's first
    /// frame is shown where the timeline ends. Returns the shift: a sample of the run is
    /// shown at `(pts + shift) / timescale` seconds of the file.
    pub fn append(&mut self, run: &[EncodedSample]) -> Result<i64> {
        let Some(first) = run.first() else {
            return Ok(0);
        };
        if !first.sync {
            return Err(mux_error(&self.path, "a run must start with a sync sample"));
        }
        let min_pts = run.iter().map(|s| s.pts).min().unwrap_or(first.pts);
        // Decode times may not step back either (a reordered run decodes ahead of its first
        // shown frame); the file's first run only sets where showing starts.
        let shown_at = self.end_pts - min_pts;
        let shift = if self.samples.is_empty() {
            shown_at
        } else {
            shown_at.max(self.end_dts - first.dts)
        };
        let mut last_dts = None;
        for s in run {
            if last_dts.is_some_and(|d| s.dts <= d) {
                return Err(mux_error(
                    &self.path,
                    format!("decode times not increasing ({} after {last_dts:?})", s.dts),
                ));
            }
            last_dts = Some(s.dts);
            self.write(s, shift)?;
        }
        Ok(shift)
    }

    /// Appends one sample that continues what was written, its times already in the file's
    /// timeline: an encoder's packets as they come, non-sync ones included.
    pub fn push(&mut self, sample: &EncodedSample) -> Result<()> {
        match self.samples.last() {
            None if !sample.sync => Err(mux_error(&self.path, "a file must start with a sync sample")),
            Some(last) if sample.dts <= last.dts => Err(mux_error(
                &self.path,
                format!("decode times not increasing ({} after {})", sample.dts, last.dts),
            )),
            _ => self.write(sample, 0),
        }
    }

    fn write(&mut self, s: &EncodedSample, shift: i64) -> Result<()> {
        let size = u32::try_from(s.data.len())
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| mux_error(&self.path, format!("a sample of {} bytes", s.data.len())))?;
        self.out.write_all(&s.data).map_err(|e| VideoError::io(&self.path, e))?;
        let written = Written {
            offset: self.offset,
            size,
            dts: s.dts + shift,
            pts: s.pts + shift,
            duration: s.duration.max(1),
            sync: s.sync,
        };
        self.offset += u64::from(size);
        self.end_pts = self.end_pts.max(written.pts + i64::from(written.duration));
        self.end_dts = written.dts + i64::from(written.duration);
        self.samples.push(written);
        Ok(())
    }

    /// Writes `moov` and the `mdat` size; returns the file's size.
    pub fn finish(mut self) -> Result<u64> {
        let moov = self.moov()?;
        let io = |e| VideoError::io(&self.path, e);
        self.out.write_all(&moov).map_err(io)?;
        let mdat_size = self.offset - self.mdat_start;
        self.out.seek(SeekFrom::Start(self.mdat_start + 8)).map_err(io)?;
        self.out.write_all(&mdat_size.to_be_bytes()).map_err(io)?;
        self.out.flush().map_err(io)?;
        Ok(self.offset + moov.len() as u64)
    }

    fn moov(&self) -> Result<Vec<u8>> {
        let encode = |atom: &dyn Fn(&mut Vec<u8>) -> mp4_atom::Result<()>| -> Result<Vec<u8>> {
            let mut buf = Vec::new();
            atom(&mut buf).map_err(|e| mux_error(&self.path, e))?;
            Ok(buf)
        };
        let samples = &self.samples;
        // The file's decode times start at 0; where the first frame is shown later than that
        // (reordered frames), an edit list puts it at 0 again.
        let base = samples.first().map_or(0, |s| s.dts);
        let first_shown = samples.iter().map(|s| s.pts).min().unwrap_or(base) - base;
        let ticks = self.format.timescale;
        let duration = u64::try_from(self.end_pts - base - first_shown).unwrap_or(0);
        let movie_duration = duration * 1000 / u64::from(ticks);
        let mut stts: Vec<SttsEntry> = Vec::new();
        for (k, s) in samples.iter().enumerate() {
            let delta = samples
                .get(k + 1)
                .map_or(i64::from(s.duration), |next| next.dts - s.dts);
            let delta = u32::try_from(delta).unwrap_or(1);
            match stts.last_mut() {
                Some(e) if e.sample_delta == delta => e.sample_count += 1,
                _ => stts.push(SttsEntry {
                    sample_count: 1,
                    sample_delta: delta,
                }),
            }
        }
        let mut ctts: Vec<CttsEntry> = Vec::new();
        for s in samples {
            let offset = s.pts - s.dts;
            match ctts.last_mut() {
                Some(e) if e.sample_offset == offset => e.sample_count += 1,
                _ => ctts.push(CttsEntry {
                    sample_count: 1,
                    sample_offset: offset,
                }),
            }
        }
        let reordered = ctts.iter().any(|e| e.sample_offset != 0);
        let needs_co64 = samples.last().is_some_and(|s| s.offset > u64::from(u32::MAX));
        let count = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
        let stsd = boxed(
            b"stsd",
            &[&[0, 0, 0, 0], &1u32.to_be_bytes(), &self.format.sample_entry],
        );
        let stbl = boxed(
            b"stbl",
            &[
                &stsd,
                &encode(&|b| Stts { entries: stts.clone() }.encode(b))?,
                &if reordered {
                    encode(&|b| Ctts { entries: ctts.clone() }.encode(b))?
                } else {
                    Vec::new()
                },
                &encode(&|b| {
                    Stss {
                        entries: samples
                            .iter()
                            .enumerate()
                            .filter(|(_, s)| s.sync)
                            .map(|(i, _)| count(i + 1))
                            .collect(),
                    }
                    .encode(b)
                })?,
                &encode(&|b| {
                    Stsc {
                        entries: vec![StscEntry {
                            first_chunk: 1,
                            samples_per_chunk: 1,
                            sample_description_index: 1,
                        }],
                    }
                    .encode(b)
                })?,
                &encode(&|b| {
                    Stsz {
                        samples: StszSamples::Different {
                            sizes: samples.iter().map(|s| s.size).collect(),
                        },
                    }
                    .encode(b)
                })?,
                &if needs_co64 {
                    encode(&|b| {
                        Co64 {
                            entries: samples.iter().map(|s| s.offset).collect(),
                        }
                        .encode(b)
                    })?
                } else {
                    encode(&|b| {
                        Stco {
                            entries: samples.iter().map(|s| s.offset as u32).collect(),
                        }
                        .encode(b)
                    })?
                },
            ],
        );
        let dinf = encode(&|b| {
            Dinf {
                dref: Dref {
                    entries: vec![Url { location: "".into() }.into()],
                },
            }
            .encode(b)
        })?;
        let minf = boxed(b"minf", &[&encode(&|b| Vmhd::default().encode(b))?, &dinf, &stbl]);
        let mdia = boxed(
            b"mdia",
            &[
                &encode(&|b| {
                    Mdhd {
                        creation_time: 0,
                        modification_time: 0,
                        timescale: ticks,
                        duration,
                        language: "und".into(),
                    }
                    .encode(b)
                })?,
                &encode(&|b| {
                    Hdlr {
                        handler: b"vide".into(),
                        name: "VideoHandler".into(),
                    }
                    .encode(b)
                })?,
                &minf,
            ],
        );
        let edts = if first_shown > 0 {
            encode(&|b| {
                Edts {
                    elst: Some(Elst {
                        entries: vec![ElstEntry {
                            segment_duration: movie_duration,
                            media_time: u64::try_from(first_shown).ok(),
                            media_rate: 1.into(),
                        }],
                    }),
                }
                .encode(b)
            })?
        } else {
            Vec::new()
        };
        let tkhd = encode(&|b| {
            Tkhd {
                track_id: 1,
                duration: movie_duration,
                enabled: true,
                in_movie: true,
                width: u16::try_from(self.format.width).unwrap_or(u16::MAX).into(),
                height: u16::try_from(self.format.height).unwrap_or(u16::MAX).into(),
                ..Default::default()
            }
            .encode(b)
        })?;
        let trak = boxed(b"trak", &[&tkhd, &edts, &mdia]);
        let mvhd = encode(&|b| {
            Mvhd {
                creation_time: 0,
                modification_time: 0,
                timescale: 1000,
                duration: movie_duration,
                rate: 1.into(),
                volume: 1.into(),
                matrix: Default::default(),
                next_track_id: 2,
            }
            .encode(b)
        })?;
        Ok(boxed(b"moov", &[&mvhd, &trak]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demux::VideoFile;

    fn sample(dts: i64, pts: i64, sync: bool, byte: u8) -> EncodedSample {
        EncodedSample {
            data: vec![byte; 3 + byte as usize],
            dts,
            pts,
            duration: 512,
            sync,
        }
    }

    fn format() -> TrackFormat {
        // An avc1 entry whose avcC the demuxer accepts: 78 bytes of visual fields (size 16 x 8),
        // then avcC (version 1, profile 66, level 30, one empty SPS and PPS list).
        let mut visual = vec![0u8; 78];
        visual[7] = 1; // data_reference_index
        visual[24..26].copy_from_slice(&16u16.to_be_bytes());
        visual[26..28].copy_from_slice(&8u16.to_be_bytes());
        visual[28..32].copy_from_slice(&0x0048_0000u32.to_be_bytes());
        visual[32..36].copy_from_slice(&0x0048_0000u32.to_be_bytes());
        visual[40..42].copy_from_slice(&1u16.to_be_bytes());
        visual[74..76].copy_from_slice(&24u16.to_be_bytes());
        visual[76..78].copy_from_slice(&0xffffu16.to_be_bytes());
        let avcc = boxed(b"avcC", &[&[1, 66, 0, 30, 0xff, 0xe0, 0]]);
        TrackFormat {
            sample_entry: boxed(b"avc1", &[&visual, &avcc]),
            timescale: 15360,
            width: 16,
            height: 8,
        }
    }

    #[test]
    fn runs_go_one_after_the_other_and_come_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.mp4");
        let mut writer = Mp4Writer::create(&path, format()).unwrap();
        // A run with reordered frames (I P B: decode 0 1 2, shown 0 2 1), then a second run
        // taken from later in its source (times 5120.. as there).
        let first = [
            sample(-512, 0, true, 1),
            sample(0, 1024, false, 2),
            sample(512, 512, false, 3),
        ];
        let second = [sample(5120, 5120, true, 4), sample(5632, 5632, false, 5)];
        assert_eq!(writer.append(&first).unwrap(), 0);
        let shift = writer.append(&second).unwrap();
        assert_eq!(shift, 1536 - 5120, "the second run is shown where the first ends");
        assert!(
            writer.append(&[sample(0, 0, false, 6)]).is_err(),
            "a run starts with a sync sample"
        );
        let bytes = writer.finish().unwrap();
        assert_eq!(bytes, std::fs::metadata(&path).unwrap().len());

        let video = VideoFile::open(&path).unwrap();
        assert_eq!(video.timescale(), 15360);
        assert_eq!(video.sample_entry(), Some(format().sample_entry.as_slice()));
        let seconds: Vec<f64> = (0..5).map(|k| f64::from(k * 512) / 15360.0).collect();
        assert_eq!(video.frame_times(), seconds);
        let run = video.encoded_run(0, 4).unwrap();
        let order: Vec<usize> = run.iter().map(|(p, _)| *p).collect();
        assert_eq!(order, vec![0, 2, 1, 3, 4], "decode order kept");
        let data: Vec<u8> = run.iter().map(|(_, s)| s.data[0]).collect();
        assert_eq!(data, vec![1, 2, 3, 4, 5], "sample bytes kept");
        assert_eq!(run.iter().filter(|(_, s)| s.sync).count(), 2);
        // From the keyframe before frame 4 only.
        let tail = video.encoded_run(4, 4).unwrap();
        assert_eq!(tail.iter().map(|(p, _)| *p).collect::<Vec<_>>(), vec![3, 4]);
        assert!(video.encoded_run(3, 9).is_err());
    }

    #[test]
    fn pushed_packets_continue_the_timeline_and_need_a_sync_sample_first() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pushed.mp4");
        let mut writer = Mp4Writer::create(&path, format()).unwrap();
        assert!(
            writer.push(&sample(0, 0, false, 1)).is_err(),
            "a file starts with a sync sample"
        );
        writer.push(&sample(0, 0, true, 1)).unwrap();
        // An encoder's inter frames, one packet at a time: not runs of their own.
        writer.push(&sample(512, 512, false, 2)).unwrap();
        writer.push(&sample(1024, 1024, false, 3)).unwrap();
        assert!(
            writer.push(&sample(1024, 1024, false, 4)).is_err(),
            "decode time repeated"
        );
        assert_eq!(writer.samples(), 3);
        writer.finish().unwrap();
        let video = VideoFile::open(&path).unwrap();
        let seconds: Vec<f64> = (0..3).map(|k| f64::from(k * 512) / 15360.0).collect();
        assert_eq!(video.frame_times(), seconds);
        let run = video.encoded_run(0, 2).unwrap();
        assert_eq!(run.iter().map(|(_, s)| s.data[0]).collect::<Vec<_>>(), vec![1, 2, 3]);
        assert_eq!(run.iter().filter(|(_, s)| s.sync).count(), 1);
    }
}
