//! The few ISO-BMFF box walks re_mp4 does not expose: where the top-level `moov` is, and the
//! video track's sample entry (`av01`, `avc1`, `hvc1`, ... with its `av1C` / `avcC` / `hvcC`
//! and whatever else the recorder wrote) as the bytes it was written with. Sans-IO: the
//! caller reads the bytes.

/// A box header: its type, where its body starts (relative to the slice) and its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct BoxHeader {
    pub kind: [u8; 4],
    pub body: usize,
    pub end: usize,
}

/// The box at the start of `bytes`, if its header is whole and its size fits `bytes`
/// (`size` 0: to the end).
fn header_at(bytes: &[u8]) -> Option<BoxHeader> {
    let size32 = u32::from_be_bytes(bytes.get(0..4)?.try_into().ok()?);
    let kind: [u8; 4] = bytes.get(4..8)?.try_into().ok()?;
    let (size, body) = match size32 {
        0 => (bytes.len() as u64, 8),
        1 => (u64::from_be_bytes(bytes.get(8..16)?.try_into().ok()?), 16),
        n => (u64::from(n), 8),
    };
    let end = usize::try_from(size).ok()?;
    (end >= body && end <= bytes.len()).then_some(BoxHeader { kind, body, end })
}

/// The children of a container box's body, in order; stops at the first malformed one.
pub(crate) fn children(body: &[u8]) -> impl Iterator<Item = (BoxHeader, &[u8])> {
    let mut rest = body;
    std::iter::from_fn(move || {
        let header = header_at(rest)?;
        let whole = rest.get(..header.end)?;
        rest = rest.get(header.end..).unwrap_or_default();
        Some((header, whole))
    })
}

/// The first child of `kind` in a container's body: its body bytes.
fn child<'a>(body: &'a [u8], kind: &[u8; 4]) -> Option<&'a [u8]> {
    children(body)
        .find(|(h, _)| &h.kind == kind)
        .and_then(|(h, whole)| whole.get(h.body..))
}

/// Reads a top-level box header at a file position: `(type, header length, box size)`;
/// `None` past the end or on a header that does not parse.
pub(crate) fn top_level_header(head: &[u8], file_size: u64, at: u64) -> Option<([u8; 4], u64, u64)> {
    let size32 = u32::from_be_bytes(head.get(0..4)?.try_into().ok()?);
    let kind: [u8; 4] = head.get(4..8)?.try_into().ok()?;
    let (size, header) = match size32 {
        0 => (file_size.checked_sub(at)?, 8),
        1 => (u64::from_be_bytes(head.get(8..16)?.try_into().ok()?), 16),
        n => (u64::from(n), 8),
    };
    (size >= header && at.checked_add(size)? <= file_size).then_some((kind, header, size))
}

/// The first sample entry of the first video track (`hdlr` type `vide`) of a `moov` body,
/// whole (header included), as written.
pub(crate) fn video_sample_entry(moov_body: &[u8]) -> Option<Vec<u8>> {
    children(moov_body)
        .filter(|(h, _)| &h.kind == b"trak")
        .find_map(|(h, whole)| {
            let mdia = child(whole.get(h.body..)?, b"mdia")?;
            // hdlr: version/flags (4), pre_defined (4), handler_type (4).
            let handler = child(mdia, b"hdlr")?.get(8..12)?;
            if handler != b"vide" {
                return None;
            }
            let stbl = child(child(mdia, b"minf")?, b"stbl")?;
            // stsd: version/flags (4), entry_count (4), then the entries.
            let stsd = child(stbl, b"stsd")?;
            let (_, entry) = children(stsd.get(8..)?).next()?;
            Some(entry.to_vec())
        })
}

/// What a visual sample entry says of its stream: the codec's FFmpeg name, the frame size
/// and (AV1: from `av1C`) the pixel format; `None` where the entry is too short to hold
/// the visual fields.
pub(crate) fn describe_entry(entry: &[u8]) -> Option<EntryInfo> {
    let kind: [u8; 4] = entry.get(4..8)?.try_into().ok()?;
    // Visual sample entry: 8 header, 6 reserved, 2 data_reference_index, 16 pre-defined and
    // reserved, then width and height (16 bits each), ... 78 bytes of fields in all.
    let width = u16::from_be_bytes(entry.get(32..34)?.try_into().ok()?);
    let height = u16::from_be_bytes(entry.get(34..36)?.try_into().ok()?);
    let codec = match &kind {
        b"av01" => "av1",
        b"avc1" | b"avc3" => "h264",
        b"hvc1" | b"hev1" => "hevc",
        b"vp09" => "vp9",
        b"vp08" => "vp8",
        _ => "unknown",
    };
    let mut pix_fmt = "yuv420p".to_owned();
    if &kind == b"av01"
        && let Some(config) = entry.get(86..).and_then(|rest| child(rest, b"av1C"))
        && let Some(&flags) = config.get(2)
    {
        // av1C byte 2: high_bitdepth, twelve_bit, monochrome, subsampling x, y, position.
        let (high, twelve, mono, x, y) = (
            flags & 0x40 != 0,
            flags & 0x20 != 0,
            flags & 0x10 != 0,
            flags & 0x08 != 0,
            flags & 0x04 != 0,
        );
        let depth = match (high, twelve) {
            (false, _) => "",
            (true, false) => "10le",
            (true, true) => "12le",
        };
        let layout = match (mono, x, y) {
            (true, _, _) => "gray",
            (false, true, true) => "yuv420p",
            (false, true, false) => "yuv422p",
            (false, false, _) => "yuv444p",
        };
        pix_fmt = format!("{layout}{depth}");
    }
    Some(EntryInfo {
        codec,
        width: u32::from(width),
        height: u32::from(height),
        pix_fmt,
    })
}

/// What a sample entry says of its stream (`TrackFormat::describe`): codec, size, pixel format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EntryInfo {
    /// FFmpeg's name of the codec (`av1`, `h264`, `hevc`, ...), as lerobot's info.json has it.
    pub codec: &'static str,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// FFmpeg's name of the pixel format (`yuv420p`, ...).
    pub pix_fmt: String,
}

/// A box of `kind` with `body`, its size in a 32-bit header (a 64-bit one past 4 GiB).
pub(crate) fn boxed(kind: &[u8; 4], body: &[&[u8]]) -> Vec<u8> {
    let len: usize = body.iter().map(|b| b.len()).sum();
    let mut out = Vec::with_capacity(len + 16);
    match u32::try_from(len + 8) {
        Ok(size) => {
            out.extend_from_slice(&size.to_be_bytes());
            out.extend_from_slice(kind);
        }
        Err(_) => {
            out.extend_from_slice(&1u32.to_be_bytes());
            out.extend_from_slice(kind);
            out.extend_from_slice(&(len as u64 + 16).to_be_bytes());
        }
    }
    for part in body {
        out.extend_from_slice(part);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn full(kind: &[u8; 4], body: &[u8]) -> Vec<u8> {
        boxed(kind, &[&[0, 0, 0, 0], body])
    }

    #[test]
    fn finds_the_video_tracks_sample_entry_as_written() {
        let entry = boxed(b"av01", &[&[7u8; 78], &boxed(b"av1C", &[&[0x81, 0x04, 0x0c, 0x00]])]);
        let trak = |handler: &[u8; 4], entry: &[u8]| {
            let stsd = full(b"stsd", &[&1u32.to_be_bytes()[..], entry].concat());
            let stbl = boxed(b"stbl", &[&stsd]);
            let minf = boxed(b"minf", &[&boxed(b"vmhd", &[&[0; 12]]), &stbl]);
            let hdlr = full(b"hdlr", &[&[0, 0, 0, 0][..], handler, &[0; 12]].concat());
            let mdia = boxed(b"mdia", &[&full(b"mdhd", &[0; 20]), &hdlr, &minf]);
            boxed(b"trak", &[&full(b"tkhd", &[0; 80]), &mdia])
        };
        let sound = trak(b"soun", &boxed(b"mp4a", &[&[0; 28]]));
        let moov = [full(b"mvhd", &[0; 96]), sound, trak(b"vide", &entry)].concat();
        assert_eq!(video_sample_entry(&moov), Some(entry));
        // Truncated anywhere: no entry, no panic.
        for cut in 0..moov.len() {
            let _ = video_sample_entry(&moov[..cut]);
        }
        assert_eq!(video_sample_entry(b"\0\0\0\x08trak"), None);
    }

    #[test]
    fn an_entry_tells_codec_size_and_pixel_format() {
        let mut visual = [0u8; 78];
        visual[24..26].copy_from_slice(&64u16.to_be_bytes());
        visual[26..28].copy_from_slice(&48u16.to_be_bytes());
        // av1C: marker/version, profile/level, then 8-bit 4:2:0 (x and y subsampled).
        let entry = boxed(b"av01", &[&visual, &boxed(b"av1C", &[&[0x81, 0x04, 0x0c, 0x00]])]);
        let info = describe_entry(&entry).unwrap();
        assert_eq!(
            (info.codec, info.width, info.height, info.pix_fmt.as_str()),
            ("av1", 64, 48, "yuv420p")
        );
        let ten_bit_444 = boxed(b"av01", &[&visual, &boxed(b"av1C", &[&[0x81, 0x04, 0x40, 0x00]])]);
        assert_eq!(describe_entry(&ten_bit_444).unwrap().pix_fmt, "yuv444p10le");
        assert_eq!(describe_entry(&boxed(b"avc1", &[&visual])).unwrap().codec, "h264");
        assert_eq!(describe_entry(&entry[..20]), None);
    }

    #[test]
    fn headers_hold_sizes_that_fit() {
        assert_eq!(top_level_header(b"\0\0\0\x10moov", 100, 0), Some((*b"moov", 8, 16)));
        assert_eq!(top_level_header(b"\0\0\0\x10moov", 10, 0), None, "past the end");
        assert_eq!(
            top_level_header(b"\0\0\0\x04moov", 100, 0),
            None,
            "smaller than its header"
        );
        let large = [&1u32.to_be_bytes()[..], b"mdat", &40u64.to_be_bytes()].concat();
        assert_eq!(top_level_header(&large, 50, 10), Some((*b"mdat", 16, 40)));
        assert_eq!(top_level_header(b"\0\0\0\0mdat", 50, 10), Some((*b"mdat", 8, 40)));
    }
}
