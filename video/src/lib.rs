//! Video of touchline: MP4 demuxing (re_mp4), AV1 decoding in process (rav1d, the Rust port
//! of dav1d), YUV -> RGB at full size or straight to the training resolution, FFmpeg as an
//! optional backend for H.264 / HEVC found at run time, re-muxing of compressed samples as
//! they were recorded ([`Mp4Writer`]), and (feature `encode`) AV1 encoding into MP4 with rav1e. Nothing here needs a system package.
//!
//! A request names the times of the frames it wants (LeRobot's `from_timestamp + timestamp`);
//! only the samples from the keyframe before the first of them to the last are read.
//!
//! ```
//! # #[cfg(feature = "encode")]
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use touchline_video::{DecodeOptions, EncodeOptions, VideoFile, encode_av1_mp4};
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("wrist.mp4");
//! // Six 32 x 16 frames, each a solid grey a little brighter than the last.
//! let frames: Vec<Vec<u8>> = (0..6u8).map(|k| vec![60 + 20 * k; 32 * 16 * 3]).collect();
//! encode_av1_mp4(&path, 32, 16, frames.iter().map(Vec::as_slice), &EncodeOptions::default())?;
//!
//! let video = VideoFile::open(&path)?;
//! assert_eq!((video.info().width, video.info().height, video.info().frames), (32, 16, 6));
//! let times = &video.frame_times()[3..5]; // frames 3 and 4 only
//! let decoded: Vec<_> = video.decode(times, &DecodeOptions::default())?.collect::<Result<_, _>>()?;
//! assert_eq!(decoded.len(), 2);
//! let rgb = decoded[0].to_rgb();
//! assert!((i32::from(rgb[0]) - 120).abs() <= 3, "{}", rgb[0]);
//! # Ok(())
//! # }
//! # #[cfg(not(feature = "encode"))]
//! # fn main() {}
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod av1;
mod boxes;
mod decode;
mod demux;
#[cfg(feature = "encode")]
mod encode;
mod error;
mod mux;
mod yuv;

pub use boxes::EntryInfo;
pub use decode::{DecodeOptions, Frames, Picture, resize_rgb};
pub use demux::{Codec, EncodedSample, Selection, VideoFile, VideoInfo};
#[cfg(feature = "encode")]
pub use encode::{Av1Encoder, EncodeOptions, EncodeQuality, EncodeReport, FALLBACK_QUANTIZERS, encode_av1_mp4};
pub use error::{Result, VideoError};
pub use fast_image_resize::Resizer;
pub use mux::{Mp4Writer, TrackFormat};
pub use yuv::{ChromaLayout, ColorMatrix, YuvFrame};

/// Whether this build decodes AV1 with rav1d's assembly (feature `asm`, needs nasm to build).
pub const AV1_ASM: bool = cfg!(feature = "asm");
