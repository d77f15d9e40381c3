//! Streaming reader of MCAP files (sans-IO `LinearReader` fed from a file in chunks), which
//! resolves channels to decoders built from the schema text in the file.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use std::sync::Arc;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};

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

/// Why one message did not decode.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The CDR bytes do not match the schema.
    #[error(transparent)]
    Cdr(#[from] ros2::CdrError),
    /// The JSON does not parse.
    #[error("JSON")]
    Json(#[from] serde_json::Error),
    /// The channel's schema could not be used (the reason names it).
    #[error("{0}")]
    Schema(String),
    /// The channel's encoding is not read.
    #[error("unsupported message encoding `{0}`")]
    UnsupportedEncoding(String),
}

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

const READ_CHUNK: usize = 1 << 20;

/// Reads `path` from start to end, calling `on_event` for every channel, message and
/// metadata record. Memory stays at one chunk of the file plus one decompressed MCAP chunk.
pub fn read_mcap(path: &Path, mut on_event: impl FnMut(McapEvent<'_>) -> Result<()>) -> Result<()> {
    let mut file = std::fs::File::open(path).map_err(|e| IngestError::io(path, e))?;
    let mut reader = LinearReader::new();
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let mut channels: HashMap<u16, ChannelInfo> = HashMap::new();
    let mut offset: u64 = 0;
    let mcap_error = |offset: u64, reason: String| IngestError::Mcap {
        path: path.to_owned(),
        offset,
        reason,
    };
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| mcap_error(offset, e.to_string()))?;
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let buffer = reader.insert(need.clamp(1, READ_CHUNK));
                let read = file.read(buffer).map_err(|e| IngestError::io(path, e))?;
                if read == 0 {
                    return Err(mcap_error(
                        offset,
                        "file ends before the MCAP footer (truncated?)".into(),
                    ));
                }
                offset += read as u64;
                reader.notify_read(read);
            }
            LinearReadEvent::Record { opcode, data } => {
                let record = mcap::parse_record(opcode, data).map_err(|e| mcap_error(offset, e.to_string()))?;
                match record {
                    Record::Schema { header, data } => {
                        schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
                    }
                    Record::Channel(channel) => {
                        let (schema_name, schema_encoding, schema_data) = schemas
                            .get(&channel.schema_id)
                            .map(|(n, e, d)| (n.as_str(), e.as_str(), d.as_slice()))
                            .unwrap_or(("", "", &[]));
                        let info = ChannelInfo {
                            topic: channel.topic.clone(),
                            schema_name: schema_name.to_owned(),
                            message_encoding: channel.message_encoding.clone(),
                            decoder: decoder_for(schema_name, schema_encoding, schema_data, &channel.message_encoding),
                        };
                        on_event(McapEvent::Channel(&info))?;
                        channels.insert(channel.id, info);
                    }
                    Record::Message { header, data } => {
                        let Some(channel) = channels.get(&header.channel_id) else {
                            return Err(mcap_error(
                                offset,
                                format!("message on unknown channel {}", header.channel_id),
                            ));
                        };
                        on_event(McapEvent::Message {
                            channel,
                            log_time_ns: header.log_time,
                            data: &data,
                        })?;
                    }
                    Record::Metadata(metadata) => {
                        on_event(McapEvent::Metadata {
                            name: &metadata.name,
                            values: &metadata.metadata,
                        })?;
                    }
                    _ => {}
                }
            }
        }
    }
    Ok(())
}
