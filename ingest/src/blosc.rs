//! Decoder (and a store-only encoder) of Blosc 1 frames, the default compressor of zarr v2 /
//! numcodecs and of UMI's replay buffers. Sans-IO: bytes in, bytes out.

/// Why a frame did not decode.
#[derive(Debug, thiserror::Error)]
pub enum BloscError {
    /// The frame's header or layout is not what Blosc 1 writes, or uses a codec or shuffle
    /// touchline does not decode.
    #[error("{0}")]
    Malformed(String),
    /// An LZ4 stream of the frame did not decompress.
    #[error("lz4 block {block}")]
    Lz4 {
        /// The block.
        block: usize,
        /// lz4's error.
        #[source]
        source: lz4_flex::block::DecompressError,
    },
    /// A zstd stream of the frame did not decompress.
    #[error("zstd block {block}")]
    Zstd {
        /// The block.
        block: usize,
        /// zstd's error.
        #[source]
        source: std::io::Error,
    },
}

const HEADER: usize = 16;
const DOSHUFFLE: u8 = 0x1;
const MEMCPYED: u8 = 0x2;
const DOBITSHUFFLE: u8 = 0x4;
const DONT_SPLIT: u8 = 0x10;
const MAX_SPLITS: usize = 16;
const MIN_BUFFERSIZE: usize = 128;

fn u32_at(bytes: &[u8], at: usize) -> Result<usize, BloscError> {
    bytes
        .get(at..at + 4)
        .and_then(|b| <[u8; 4]>::try_from(b).ok())
        .map(|b| u32::from_le_bytes(b) as usize)
        .ok_or_else(|| {
            BloscError::Malformed(format!(
                "frame ends at byte {} inside a header field at {at}",
                bytes.len()
            ))
        })
}

/// Most bytes one frame may decompress to through [`decompress`].
const MAX_FRAME_BYTES: usize = 1 << 29;

/// Decompresses one Blosc 1 frame (blosclz, snappy and zlib streams are reported as
/// unsupported) of at most 512 MiB.
pub fn decompress(frame: &[u8]) -> Result<Vec<u8>, BloscError> {
    decompress_limited(frame, MAX_FRAME_BYTES)
}

/// [`decompress`] of a frame that must decompress to at most `max_bytes` (a zarr chunk knows
/// its size): a header declaring more is refused before anything is allocated.
pub fn decompress_limited(frame: &[u8], max_bytes: usize) -> Result<Vec<u8>, BloscError> {
    let (&[_, _, flags, typesize, ..], true) = (frame, frame.len() >= HEADER) else {
        return Err(BloscError::Malformed(format!(
            "frame of {} bytes is shorter than the 16-byte header",
            frame.len()
        )));
    };
    let typesize = usize::from(typesize).max(1);
    let nbytes = u32_at(frame, 4)?;
    let blocksize = u32_at(frame, 8)?;
    let cbytes = u32_at(frame, 12)?;
    if cbytes > frame.len() {
        return Err(BloscError::Malformed(format!(
            "header says {cbytes} compressed bytes, frame has {}",
            frame.len()
        )));
    }
    if nbytes > max_bytes.min(MAX_FRAME_BYTES) {
        return Err(BloscError::Malformed(format!(
            "header says {nbytes} bytes uncompressed, more than the {} expected",
            max_bytes.min(MAX_FRAME_BYTES)
        )));
    }
    if blocksize > nbytes && nbytes > 0 {
        // Blosc writes blocks no larger than the frame's data.
        return Err(BloscError::Malformed(format!(
            "block size {blocksize} is larger than the frame's {nbytes} bytes"
        )));
    }
    if flags & MEMCPYED != 0 {
        return frame
            .get(HEADER..HEADER + nbytes)
            .map(<[u8]>::to_vec)
            .ok_or_else(|| BloscError::Malformed("memcpyed frame shorter than its size".into()));
    }
    if flags & DOBITSHUFFLE != 0 {
        return Err(BloscError::Malformed(
            "bit-shuffled Blosc frames are not supported (use shuffle=0 or 1)".into(),
        ));
    }
    if blocksize == 0 {
        return if nbytes == 0 {
            Ok(Vec::new())
        } else {
            Err(BloscError::Malformed("block size 0".into()))
        };
    }
    let codec = flags >> 5;
    let blocks = nbytes.div_ceil(blocksize);
    if HEADER + 4 * blocks > frame.len() {
        return Err(BloscError::Malformed(format!(
            "{blocks} blocks declared, frame too short for their offsets"
        )));
    }
    // Grown block by block, so a lying header cannot make us allocate before data backs it.
    let mut out = Vec::new();
    let mut scratch = Vec::new();
    for block in 0..blocks {
        let start = u32_at(frame, HEADER + 4 * block)?;
        let bsize = blocksize.min(nbytes - block * blocksize);
        let leftover = bsize < blocksize;
        let split =
            flags & DONT_SPLIT == 0 && typesize <= MAX_SPLITS && blocksize / typesize >= MIN_BUFFERSIZE && !leftover;
        let streams = if split { typesize } else { 1 };
        let stream_size = bsize / streams;
        let mut at = start;
        scratch.resize(bsize, 0);
        let target = scratch.as_mut_slice();
        for s in 0..streams {
            let csize = u32_at(frame, at)?;
            at += 4;
            let src = frame
                .get(at..at + csize)
                .ok_or_else(|| BloscError::Malformed(format!("block {block} stream {s} runs past the frame end")))?;
            let dst = target
                .get_mut(s * stream_size..(s + 1) * stream_size)
                .ok_or_else(|| BloscError::Malformed(format!("block {block} stream {s} is outside the block")))?;
            if csize == stream_size {
                dst.copy_from_slice(src);
            } else {
                let written = decompress_stream(codec, block, src, dst)?;
                if written != stream_size {
                    return Err(BloscError::Malformed(format!(
                        "block {block} stream {s}: {written} bytes, expected {stream_size}"
                    )));
                }
            }
            at += csize;
        }
        let offset = out.len();
        out.resize(offset + bsize, 0);
        let dest = out.get_mut(offset..).unwrap_or_default();
        if flags & DOSHUFFLE != 0 && typesize > 1 {
            unshuffle(typesize, &scratch, dest);
        } else {
            dest.copy_from_slice(&scratch);
        }
    }
    Ok(out)
}

/// Decompresses one stream of block `block` into `dst` with the frame's codec; returns the
/// bytes written.
fn decompress_stream(codec: u8, block: usize, src: &[u8], dst: &mut [u8]) -> Result<usize, BloscError> {
    Ok(match codec {
        1 => lz4_flex::block::decompress_into(src, dst).map_err(|source| BloscError::Lz4 { block, source })?,
        4 => zstd::bulk::decompress_to_buffer(src, dst).map_err(|source| BloscError::Zstd { block, source })?,
        0 => {
            return Err(BloscError::Malformed(
                "blosclz streams are not supported (use cname lz4 or zstd)".into(),
            ));
        }
        2 => {
            return Err(BloscError::Malformed(
                "snappy streams are not supported (use cname lz4 or zstd)".into(),
            ));
        }
        3 => {
            return Err(BloscError::Malformed(
                "zlib streams are not supported (use cname lz4 or zstd)".into(),
            ));
        }
        other => return Err(BloscError::Malformed(format!("unknown Blosc codec {other}"))),
    })
}

/// Byte unshuffle: byte `j` of element `i` was stored at `j * elements + i`.
fn unshuffle(typesize: usize, src: &[u8], dest: &mut [u8]) {
    let elements = src.len() / typesize;
    if elements > 0 {
        for (j, plane) in src.chunks_exact(elements).take(typesize).enumerate() {
            for (element, &byte) in dest.chunks_exact_mut(typesize).zip(plane) {
                if let Some(d) = element.get_mut(j) {
                    *d = byte;
                }
            }
        }
    }
    let tail = elements * typesize;
    for (d, s) in dest.iter_mut().zip(src).skip(tail) {
        *d = *s;
    }
}

/// A valid Blosc 1 frame that stores `data` uncompressed (the memcpyed flag), which every
/// Blosc reader accepts (the hostile-input tests build frames with it).
pub fn store_uncompressed(data: &[u8], typesize: u8) -> Vec<u8> {
    let mut frame = Vec::with_capacity(HEADER + data.len());
    let size = data.len() as u32;
    frame.extend_from_slice(&[2, 1, MEMCPYED | DONT_SPLIT, typesize]);
    frame.extend_from_slice(&size.to_le_bytes());
    frame.extend_from_slice(&size.max(1).to_le_bytes());
    frame.extend_from_slice(&(size + HEADER as u32).to_le_bytes());
    frame.extend_from_slice(data);
    frame
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn short_and_lying_frames_are_errors() {
        assert!(decompress(&[0; 8]).is_err());
        let mut frame = store_uncompressed(&[1, 2, 3], 1);
        frame[12] = 200;
        assert!(decompress(&frame).unwrap_err().to_string().contains("compressed bytes"));
    }

    proptest! {
        #[test]
        fn memcpyed_frames_round_trip(data in proptest::collection::vec(any::<u8>(), 0..4096), typesize in 1u8..9) {
            prop_assert_eq!(decompress(&store_uncompressed(&data, typesize)).map_err(|e| TestCaseError::fail(e.to_string()))?, data);
        }

        #[test]
        fn garbage_never_panics(data in proptest::collection::vec(any::<u8>(), 0..256)) {
            let _ = decompress(&data);
        }
    }
}
