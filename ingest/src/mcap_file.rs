//! Streaming reader of MCAP files (record framing, chunks and the four record kinds used:
//! schema, channel, message, metadata; every length checked before it is allocated), which
//! resolves channels to decoders built from the schema text in the file.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use std::sync::Arc;

use crate::config::Limits;
use crate::error::{IngestError, Result};
use crate::ros2::{self, MessageSet, Value};

/// How a channel's messages decode.
#[derive(Debug, Clone)]
pub enum Decoder {
    /// CDR with the schema's ros2msg definitions.
    Cdr(Arc<MessageSet>),
    /// JSON messages.
    Json,
    /// Cannot be decoded; the reason is reported once per channel.
    Undecodable(String),
    /// The channel's message encoding is not one we read.
    UnsupportedEncoding(String),
}

/// A channel of a bag with how its messages decode.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    /// The topic.
    pub topic: String,
    /// The schema name (`geometry_msgs/msg/PoseStamped`).
    pub schema_name: String,
    /// The message encoding (`cdr`, `json`, ...).
    pub message_encoding: String,
    /// How its messages decode.
    pub decoder: Decoder,
}

impl ChannelInfo {
    /// `geometry_msgs/msg/PoseStamped` -> `PoseStamped`.
    pub fn type_name(&self) -> &str {
        self.schema_name.rsplit('/').next().unwrap_or(&self.schema_name)
    }

    /// Decodes one message of this channel.
    pub fn decode(&self, data: &[u8]) -> std::result::Result<Value, DecodeError> {
        match &self.decoder {
            Decoder::Cdr(set) => Ok(ros2::decode(set, data)?),
            Decoder::Json => Ok(ros2::from_json(&serde_json::from_slice::<serde_json::Value>(data)?)),
            Decoder::Undecodable(reason) => Err(DecodeError::Schema(reason.clone())),
            Decoder::UnsupportedEncoding(encoding) => Err(DecodeError::UnsupportedEncoding(encoding.clone())),
        }
    }
}

// In the error module, which names it in `IngestError`, so that the two modules do not
// depend on each other.
pub use crate::error::DecodeError;

/// What the reader reports, in file order.
#[derive(Debug)]
pub enum McapEvent<'a> {
    /// A channel, before its first message.
    Channel(&'a ChannelInfo),
    /// One message.
    Message {
        /// Its channel.
        channel: &'a ChannelInfo,
        /// Its log time (ns).
        log_time_ns: u64,
        /// Its bytes.
        data: &'a [u8],
    },
    /// A metadata record.
    Metadata {
        /// Its name.
        name: &'a str,
        /// Its key-value pairs.
        values: &'a std::collections::BTreeMap<String, String>,
    },
}

fn decoder_for(schema_name: &str, schema_encoding: &str, schema: &[u8], message_encoding: &str) -> Decoder {
    match message_encoding {
        "cdr" => match schema_encoding {
            "ros2msg" => match ros2::parse(schema_name, &String::from_utf8_lossy(schema)) {
                Ok(set) => Decoder::Cdr(Arc::new(set)),
                Err(e) => Decoder::Undecodable(format!("schema {schema_name} line {}: {}", e.line, e.reason)),
            },
            other => Decoder::Undecodable(format!("schema encoding `{other}` (expected ros2msg)")),
        },
        "json" => Decoder::Json,
        other => Decoder::UnsupportedEncoding(other.to_owned()),
    }
}

/// MCAP's magic, at the start and the end of every file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_METADATA: u8 = 0x0C;
/// Records whose content we use; the rest (indexes, attachments, statistics) are skipped
/// without being read into memory.
const WANTED: [u8; 5] = [OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_METADATA];

/// Reads `path` from start to end, calling `on_event` for every channel, message and
/// metadata record. Memory stays at one record (or one chunk, compressed and not), each
/// bounded by the bytes left in the file and by `limits.max_record_bytes` before it is
/// allocated.
///
/// Records are read here rather than by the mcap crate, whose `LinearReader` loops forever on
/// a chunk whose `uncompressed_size` disagrees with its data, and whose `parse_record`
/// allocates a string's declared length before checking it (both found by fuzzing and
/// reported in docs/RELIABILITY.md).
pub fn read_mcap(path: &Path, limits: &Limits, on_event: impl FnMut(McapEvent<'_>) -> Result<()>) -> Result<()> {
    let file = crate::sink::open_regular(path)?;
    let file_len = file.metadata().map_err(|e| IngestError::io(path, e))?.len();
    read_mcap_from(
        path,
        std::io::BufReader::with_capacity(1 << 20, file),
        file_len,
        limits,
        on_event,
    )
}

/// [`read_mcap`] over any reader of `file_len` bytes (`path` names it in errors): what the
/// fuzz target calls on bytes in memory.
pub fn read_mcap_from<R: Read + std::io::Seek>(
    path: &Path,
    mut input: std::io::BufReader<R>,
    file_len: u64,
    limits: &Limits,
    mut on_event: impl FnMut(McapEvent<'_>) -> Result<()>,
) -> Result<()> {
    let mut state = McapState::default();
    let mcap_error = |offset: u64, reason: String| IngestError::Mcap {
        path: path.to_owned(),
        offset,
        reason,
    };
    let read = |input: &mut std::io::BufReader<R>, buffer: &mut [u8], offset: u64| {
        input.read_exact(buffer).map_err(|e| match e.kind() {
            std::io::ErrorKind::UnexpectedEof => mcap_error(offset, "file ends inside a record (truncated?)".into()),
            _ => IngestError::io(path, e),
        })
    };
    let mut magic = [0u8; 8];
    read(&mut input, &mut magic, 0)?;
    if &magic != MAGIC {
        return Err(mcap_error(
            0,
            format!("expected the MCAP magic {MAGIC:?}, got {magic:?}"),
        ));
    }
    let mut offset = MAGIC.len() as u64;
    let mut content = Vec::new();
    loop {
        let mut header = [0u8; 9];
        if file_len.saturating_sub(offset) < header.len() as u64 {
            return Err(mcap_error(
                offset,
                "file ends before the MCAP footer (truncated?)".into(),
            ));
        }
        read(&mut input, &mut header, offset)?;
        let [opcode, length @ ..] = header;
        let length = u64::from_le_bytes(length);
        let body = offset + header.len() as u64;
        let left = file_len - body;
        if length > left {
            return Err(mcap_error(
                offset,
                format!(
                    "record (opcode {opcode:#04x}) declares {length} bytes, {left} are left in the file (truncated, or a corrupt length)"
                ),
            ));
        }
        if opcode == OP_FOOTER {
            return Ok(());
        }
        if !WANTED.contains(&opcode) {
            let skip = i64::try_from(length).map_err(|_| mcap_error(offset, format!("record length {length}")))?;
            input.seek_relative(skip).map_err(|e| IngestError::io(path, e))?;
            offset = body + length;
            continue;
        }
        check_record_size(path, limits, length, || {
            format!("MCAP record (opcode {opcode:#04x}) at byte {offset}")
        })?;
        content.clear();
        content.resize(length as usize, 0);
        read(&mut input, &mut content, body)?;
        if opcode == OP_CHUNK {
            let records = decompress_chunk(path, limits, &content, offset)?;
            for_each_record(&records, |inner, opcode, data| {
                state.record(opcode, data, &mut on_event).map_err(|e| match e {
                    RecordError::Framing { reason, .. } => RecordError::Framing {
                        inner: Some(inner),
                        reason,
                    },
                    event => event,
                })
            })
            .map_err(|e| e.into_error(path, offset))?;
        } else {
            state
                .record(opcode, &content, &mut on_event)
                .map_err(|e| e.into_error(path, offset))?;
        }
        offset = body + length;
    }
}

fn check_record_size(path: &Path, limits: &Limits, declared: u64, what: impl FnOnce() -> String) -> Result<()> {
    if declared > limits.max_record_bytes {
        return Err(IngestError::over_limit(
            path,
            what(),
            declared,
            "max_record_bytes",
            limits.max_record_bytes,
        ));
    }
    Ok(())
}

/// The records of one chunk record's content (its header checked against its data: the
/// declared uncompressed size must be what the data decompresses to, and its CRC match).
fn decompress_chunk(path: &Path, limits: &Limits, content: &[u8], offset: u64) -> Result<Vec<u8>> {
    let bad = |reason: String| IngestError::Mcap {
        path: path.to_owned(),
        offset,
        reason: format!("chunk: {reason}"),
    };
    let mut at = 0usize;
    let mut take = |n: usize| -> Result<&[u8]> {
        let slice = content
            .get(at..at.saturating_add(n))
            .ok_or_else(|| bad(format!("header ends after {} of {} bytes", content.len(), at + n)))?;
        at += n;
        Ok(slice)
    };
    let u64_at = |bytes: &[u8]| bytes.try_into().map(u64::from_le_bytes).unwrap_or(0);
    let _times = take(16)?;
    let uncompressed_size = u64_at(take(8)?);
    let crc = take(4)?.try_into().map(u32::from_le_bytes).unwrap_or(0);
    let compression_len = take(4)?.try_into().map(u32::from_le_bytes).unwrap_or(0) as usize;
    let compression = String::from_utf8_lossy(take(compression_len)?).into_owned();
    let records_len = u64_at(take(8)?);
    let data = content.get(at..).unwrap_or_default();
    if records_len != data.len() as u64 {
        return Err(bad(format!(
            "records field declares {records_len} bytes, {} follow in the chunk",
            data.len()
        )));
    }
    check_record_size(path, limits, uncompressed_size, || {
        format!("MCAP chunk at byte {offset} (uncompressed_size)")
    })?;
    let records = match compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, uncompressed_size as usize).map_err(|e| {
            bad(format!(
                "zstd data does not decompress to its uncompressed_size of {uncompressed_size} bytes: {e}"
            ))
        })?,
        "lz4" => {
            let mut out = Vec::with_capacity(uncompressed_size as usize);
            lz4::Decoder::new(data)
                .and_then(|decoder| decoder.take(uncompressed_size + 1).read_to_end(&mut out))
                .map_err(|e| bad(format!("lz4 data does not decompress: {e}")))?;
            out
        }
        other => {
            return Err(bad(format!(
                "compression `{other}` (touchline reads none, zstd and lz4)"
            )));
        }
    };
    if records.len() as u64 != uncompressed_size {
        return Err(bad(format!(
            "uncompressed_size says {uncompressed_size} bytes, the data holds {}",
            records.len()
        )));
    }
    if crc != 0 && crc32fast::hash(&records) != crc {
        return Err(bad(format!(
            "uncompressed CRC {crc:#010x} does not match the data ({:#010x})",
            crc32fast::hash(&records)
        )));
    }
    Ok(records)
}

/// Why a record inside a chunk (or the file) failed: framing errors get the chunk's offset
/// added; errors of the callback pass through unchanged.
enum RecordError {
    Framing { inner: Option<usize>, reason: String },
    Event(IngestError),
}

impl RecordError {
    fn into_error(self, path: &Path, offset: u64) -> IngestError {
        match self {
            RecordError::Framing { inner, reason } => IngestError::Mcap {
                path: path.to_owned(),
                offset,
                reason: match inner {
                    None => reason,
                    Some(inner) => format!("chunk record at byte {inner} of the chunk's records: {reason}"),
                },
            },
            RecordError::Event(e) => e,
        }
    }
}

/// Calls `each(offset, opcode, data)` for the records of a chunk's decompressed records.
fn for_each_record(
    records: &[u8],
    mut each: impl FnMut(usize, u8, &[u8]) -> std::result::Result<(), RecordError>,
) -> std::result::Result<(), RecordError> {
    let mut at = 0usize;
    while at < records.len() {
        let framing = |reason: String| RecordError::Framing {
            inner: Some(at),
            reason,
        };
        let header = records
            .get(at..at + 9)
            .ok_or_else(|| framing("record header ends with the chunk".into()))?;
        let opcode = header.first().copied().unwrap_or(0);
        let length = header
            .get(1..9)
            .and_then(|b| b.try_into().ok())
            .map_or(0, u64::from_le_bytes);
        let left = (records.len() - at - 9) as u64;
        if length > left {
            return Err(framing(format!(
                "record (opcode {opcode:#04x}) declares {length} bytes, {left} are left in the chunk"
            )));
        }
        let data = records.get(at + 9..at + 9 + length as usize).unwrap_or_default();
        each(at, opcode, data)?;
        at += 9 + length as usize;
    }
    Ok(())
}

/// The fields of one record's content, each length checked against the bytes left before
/// anything is allocated (the mcap crate's record parser reserves a string's declared length
/// first: a 4 GB length in a 30 KB file aborts the process).
struct Fields<'a> {
    data: &'a [u8],
    at: usize,
    opcode: u8,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&end| end <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "record (opcode {:#04x}) needs {n} bytes at byte {} of its {}",
                    self.opcode,
                    self.at,
                    self.data.len()
                )
            })?;
        let slice = self.data.get(self.at..end).unwrap_or_default();
        self.at = end;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self) -> std::result::Result<[u8; N], String> {
        let bytes = self.take(N)?;
        bytes.try_into().map_err(|_| "short field".to_owned())
    }

    fn u16(&mut self) -> std::result::Result<u16, String> {
        self.array().map(u16::from_le_bytes)
    }

    fn u32(&mut self) -> std::result::Result<u32, String> {
        self.array().map(u32::from_le_bytes)
    }

    fn u64(&mut self) -> std::result::Result<u64, String> {
        self.array().map(u64::from_le_bytes)
    }

    fn bytes_u32(&mut self) -> std::result::Result<&'a [u8], String> {
        let n = self.u32()? as usize;
        self.take(n)
    }

    fn string(&mut self) -> std::result::Result<String, String> {
        let bytes = self.bytes_u32()?;
        String::from_utf8(bytes.to_vec()).map_err(|e| {
            format!(
                "record (opcode {:#04x}): a string field is not UTF-8 ({e})",
                self.opcode
            )
        })
    }

    fn string_map(&mut self) -> std::result::Result<std::collections::BTreeMap<String, String>, String> {
        let mut entries = Fields {
            data: self.bytes_u32()?,
            at: 0,
            opcode: self.opcode,
        };
        let mut map = std::collections::BTreeMap::new();
        while entries.at < entries.data.len() {
            let key = entries.string()?;
            map.insert(key, entries.string()?);
        }
        Ok(map)
    }

    fn rest(&self) -> &'a [u8] {
        self.data.get(self.at..).unwrap_or_default()
    }
}

/// Schemas and channels seen so far.
#[derive(Default)]
struct McapState {
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, ChannelInfo>,
}

impl McapState {
    fn record(
        &mut self,
        opcode: u8,
        data: &[u8],
        on_event: &mut impl FnMut(McapEvent<'_>) -> Result<()>,
    ) -> std::result::Result<(), RecordError> {
        let framing = |reason: String| RecordError::Framing { inner: None, reason };
        let mut fields = Fields { data, at: 0, opcode };
        match opcode {
            OP_SCHEMA => {
                let id = fields.u16().map_err(framing)?;
                let name = fields.string().map_err(framing)?;
                let encoding = fields.string().map_err(framing)?;
                let schema = fields.bytes_u32().map_err(framing)?.to_vec();
                self.schemas.insert(id, (name, encoding, schema));
            }
            OP_CHANNEL => {
                let id = fields.u16().map_err(framing)?;
                let schema_id = fields.u16().map_err(framing)?;
                let topic = fields.string().map_err(framing)?;
                let message_encoding = fields.string().map_err(framing)?;
                let (schema_name, schema_encoding, schema_data) = self
                    .schemas
                    .get(&schema_id)
                    .map(|(n, e, d)| (n.as_str(), e.as_str(), d.as_slice()))
                    .unwrap_or(("", "", &[]));
                let info = ChannelInfo {
                    topic,
                    schema_name: schema_name.to_owned(),
                    decoder: decoder_for(schema_name, schema_encoding, schema_data, &message_encoding),
                    message_encoding,
                };
                on_event(McapEvent::Channel(&info)).map_err(RecordError::Event)?;
                self.channels.insert(id, info);
            }
            OP_MESSAGE => {
                let channel_id = fields.u16().map_err(framing)?;
                let _sequence = fields.take(4).map_err(framing)?;
                let log_time_ns = fields.u64().map_err(framing)?;
                let _publish_time = fields.take(8).map_err(framing)?;
                let Some(channel) = self.channels.get(&channel_id) else {
                    return Err(framing(format!("message on unknown channel {channel_id}")));
                };
                on_event(McapEvent::Message {
                    channel,
                    log_time_ns,
                    data: fields.rest(),
                })
                .map_err(RecordError::Event)?;
            }
            OP_METADATA => {
                let name = fields.string().map_err(framing)?;
                let values = fields.string_map().map_err(framing)?;
                on_event(McapEvent::Metadata {
                    name: &name,
                    values: &values,
                })
                .map_err(RecordError::Event)?;
            }
            _ => {}
        }
        Ok(())
    }
}
