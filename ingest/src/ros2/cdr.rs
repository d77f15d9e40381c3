//! Decoder of CDR-encoded ROS 2 messages (XCDR1, as rmw_fastrtps/cyclonedds write them),
//! driven by a parsed [`MessageSet`]; bytes in, a [`Value`] tree out.

use super::msgdef::{Arity, FieldType, MessageSet, Primitive};

/// A decoded message or field.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A bool.
    Bool(bool),
    /// A signed integer.
    Int(i64),
    /// An unsigned integer (bytes too).
    UInt(u64),
    /// A float.
    Float(f64),
    /// A string.
    String(String),
    /// `uint8[]` / `byte[]`, kept as bytes (image payloads).
    Bytes(Vec<u8>),
    /// A sequence or fixed array.
    Array(Vec<Value>),
    /// A message: its fields in order.
    Struct(Vec<(String, Value)>),
}

impl Value {
    /// The field at a dotted path (`pose.position.x`).
    pub fn get(&self, path: &str) -> Option<&Value> {
        path.split('.').try_fold(self, |value, key| match value {
            Value::Struct(fields) => fields.iter().find(|(name, _)| name == key).map(|(_, v)| v),
            _ => None,
        })
    }

    /// Any number as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Float(v) => Some(v),
            Value::Int(v) => Some(v as f64),
            Value::UInt(v) => Some(v as f64),
            _ => None,
        }
    }

    /// A string's text.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// An array's elements.
    pub fn as_array(&self) -> Option<&[Value]> {
        match self {
            Value::Array(items) => Some(items),
            _ => None,
        }
    }

    /// A `uint8[]` as bytes.
    pub fn as_bytes(&self) -> Option<&[u8]> {
        match self {
            Value::Bytes(bytes) => Some(bytes),
            _ => None,
        }
    }

    /// `builtin_interfaces/Time` (sec, nanosec) at `path`, in seconds.
    pub fn stamp_s(&self, path: &str) -> Option<f64> {
        let stamp = self.get(path)?;
        Some(stamp.get("sec")?.as_f64()? + stamp.get("nanosec")?.as_f64()? * 1e-9)
    }
}

/// Why a message did not decode: the byte offset and what was expected there.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("CDR at byte {offset}: {reason}")]
pub struct CdrError {
    /// Byte offset in the message.
    pub offset: usize,
    /// What was expected there.
    pub reason: String,
}

/// Sequences longer than this are rejected before allocation (a corrupt count would
/// otherwise ask for gigabytes).
const MAX_SEQUENCE_BYTES: usize = 256 * 1024 * 1024;

struct Cursor<'a> {
    data: &'a [u8],
    /// Position within `data`; alignment is relative to the byte after the 4-byte header.
    pos: usize,
    little_endian: bool,
}

impl<'a> Cursor<'a> {
    fn err(&self, reason: impl Into<String>) -> CdrError {
        CdrError {
            offset: self.pos + 4,
            reason: reason.into(),
        }
    }

    fn align(&mut self, n: usize) {
        let rem = self.pos % n;
        if rem != 0 {
            self.pos += n - rem;
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let end = self.pos.checked_add(n).ok_or_else(|| self.err("length overflow"))?;
        let bytes = self.data.get(self.pos..end).ok_or_else(|| {
            self.err(format!(
                "expected {n} more bytes, message has {}",
                self.data.len().saturating_sub(self.pos)
            ))
        })?;
        self.pos = end;
        Ok(bytes)
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        self.align(N.min(8));
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        if !self.little_endian {
            out.reverse();
        }
        Ok(out)
    }

    fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.fixed::<4>()?))
    }

    fn count(&mut self, element_size: usize) -> Result<usize, CdrError> {
        let n = self.u32()? as usize;
        if n.saturating_mul(element_size.max(1)) > MAX_SEQUENCE_BYTES
            || n.saturating_mul(element_size) > self.data.len()
        {
            return Err(self.err(format!("sequence of {n} elements does not fit in the message")));
        }
        Ok(n)
    }

    fn primitive(&mut self, p: Primitive) -> Result<Value, CdrError> {
        Ok(match p {
            Primitive::Bool => Value::Bool(u8::from_le_bytes(self.fixed::<1>()?) != 0),
            Primitive::Byte | Primitive::UInt8 | Primitive::Char => {
                Value::UInt(u64::from(u8::from_le_bytes(self.fixed::<1>()?)))
            }
            Primitive::Int8 => Value::Int(i64::from(i8::from_le_bytes(self.fixed::<1>()?))),
            Primitive::Int16 => Value::Int(i64::from(i16::from_le_bytes(self.fixed::<2>()?))),
            Primitive::UInt16 => Value::UInt(u64::from(u16::from_le_bytes(self.fixed::<2>()?))),
            Primitive::Int32 => Value::Int(i64::from(i32::from_le_bytes(self.fixed::<4>()?))),
            Primitive::UInt32 => Value::UInt(u64::from(u32::from_le_bytes(self.fixed::<4>()?))),
            Primitive::Int64 => Value::Int(i64::from_le_bytes(self.fixed::<8>()?)),
            Primitive::UInt64 => Value::UInt(u64::from_le_bytes(self.fixed::<8>()?)),
            Primitive::Float32 => Value::Float(f64::from(f32::from_le_bytes(self.fixed::<4>()?))),
            Primitive::Float64 => Value::Float(f64::from_le_bytes(self.fixed::<8>()?)),
            Primitive::String => {
                let n = self.count(1)?;
                let bytes = self.take(n)?;
                // The length counts the terminating NUL.
                let text = bytes.strip_suffix(&[0]).unwrap_or(bytes);
                Value::String(String::from_utf8_lossy(text).into_owned())
            }
            Primitive::WString => {
                let n = self.count(4)?;
                let bytes = self.take(n * 4)?;
                let text: String = bytes
                    .chunks_exact(4)
                    .filter_map(|c| {
                        <[u8; 4]>::try_from(c)
                            .ok()
                            .and_then(|b| char::from_u32(u32::from_le_bytes(b)))
                    })
                    .take_while(|c| *c != '\0')
                    .collect();
                Value::String(text)
            }
        })
    }
}

fn element_size(field_type: &FieldType) -> usize {
    match field_type {
        FieldType::Primitive(
            Primitive::Bool | Primitive::Byte | Primitive::Char | Primitive::Int8 | Primitive::UInt8,
        ) => 1,
        FieldType::Primitive(Primitive::Int16 | Primitive::UInt16) => 2,
        FieldType::Primitive(Primitive::Int64 | Primitive::UInt64 | Primitive::Float64) => 8,
        _ => 4,
    }
}

fn decode_message(set: &MessageSet, index: usize, cursor: &mut Cursor<'_>, depth: usize) -> Result<Value, CdrError> {
    if depth > 64 {
        return Err(cursor.err("messages nested deeper than 64 levels"));
    }
    let def = set
        .messages
        .get(index)
        .ok_or_else(|| cursor.err("unknown nested type"))?;
    if def.fields.is_empty() {
        // rosidl gives a message without fields one dummy `uint8 structure_needs_at_least_one_member`.
        cursor.take(1)?;
        return Ok(Value::Struct(Vec::new()));
    }
    let mut fields = Vec::with_capacity(def.fields.len());
    for field in &def.fields {
        let value = match field.arity {
            Arity::Single => decode_one(set, &field.field_type, cursor, depth)?,
            Arity::Fixed(n) => decode_many(set, &field.field_type, n, cursor, depth)?,
            Arity::Sequence => {
                let n = cursor.count(element_size(&field.field_type))?;
                decode_many(set, &field.field_type, n, cursor, depth)?
            }
        };
        fields.push((field.name.clone(), value));
    }
    Ok(Value::Struct(fields))
}

fn decode_one(
    set: &MessageSet,
    field_type: &FieldType,
    cursor: &mut Cursor<'_>,
    depth: usize,
) -> Result<Value, CdrError> {
    match field_type {
        FieldType::Primitive(p) => cursor.primitive(*p),
        FieldType::Message(index) => decode_message(set, *index, cursor, depth + 1),
    }
}

fn decode_many(
    set: &MessageSet,
    field_type: &FieldType,
    n: usize,
    cursor: &mut Cursor<'_>,
    depth: usize,
) -> Result<Value, CdrError> {
    if let FieldType::Primitive(Primitive::UInt8 | Primitive::Byte) = field_type {
        return Ok(Value::Bytes(cursor.take(n)?.to_vec()));
    }
    let mut items = Vec::with_capacity(n.min(1 << 16));
    for _ in 0..n {
        items.push(decode_one(set, field_type, cursor, depth)?);
    }
    Ok(Value::Array(items))
}

/// Decodes one CDR message (with its 4-byte encapsulation header) of the set's root type.
pub fn decode(set: &MessageSet, message: &[u8]) -> Result<Value, CdrError> {
    let short = || CdrError {
        offset: 0,
        reason: format!("expected a 4-byte CDR header, message has {} bytes", message.len()),
    };
    let (header, data) = message.split_at_checked(4).ok_or_else(short)?;
    let &[_, representation, ..] = header else {
        return Err(short());
    };
    let little_endian = match representation {
        0x01 | 0x03 => true,
        0x00 | 0x02 => false,
        other => {
            return Err(CdrError {
                offset: 1,
                reason: format!("unsupported CDR representation 0x{other:02x} (expected CDR_LE/CDR_BE)"),
            });
        }
    };
    let mut cursor = Cursor {
        data,
        pos: 0,
        little_endian,
    };
    decode_message(set, 0, &mut cursor, 0)
}

/// Converts a JSON-encoded message (foxglove/JSON channels) into the same [`Value`] tree.
pub fn from_json(value: &serde_json::Value) -> Value {
    match value {
        serde_json::Value::Null => Value::Struct(Vec::new()),
        serde_json::Value::Bool(b) => Value::Bool(*b),
        serde_json::Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => Value::UInt(u),
            (None, Some(i)) => Value::Int(i),
            _ => Value::Float(n.as_f64().unwrap_or(f64::NAN)),
        },
        serde_json::Value::String(s) => Value::String(s.clone()),
        serde_json::Value::Array(items) => Value::Array(items.iter().map(from_json).collect()),
        serde_json::Value::Object(map) => Value::Struct(map.iter().map(|(k, v)| (k.clone(), from_json(v))).collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::super::msgdef::parse;
    use super::*;

    fn le_message(body: &[u8]) -> Vec<u8> {
        let mut out = vec![0x00, 0x01, 0x00, 0x00];
        out.extend_from_slice(body);
        out
    }

    #[test]
    fn alignment_strings_and_sequences() {
        let set = parse("t/msg/T", "uint8 a\nfloat64 b\nstring s\nint16[] xs\nuint8[] raw\n").unwrap();
        let mut body = vec![7u8, 0, 0, 0, 0, 0, 0, 0]; // a + padding to 8
        body.extend_from_slice(&1.5f64.to_le_bytes());
        body.extend_from_slice(&3u32.to_le_bytes());
        body.extend_from_slice(b"hi\0");
        body.push(0); // pad to 4 for the count
        body.extend_from_slice(&2u32.to_le_bytes());
        body.extend_from_slice(&(-2i16).to_le_bytes());
        body.extend_from_slice(&5i16.to_le_bytes());
        body.extend_from_slice(&3u32.to_le_bytes());
        body.extend_from_slice(&[9, 8, 7]);
        let value = decode(&set, &le_message(&body)).unwrap();
        assert_eq!(value.get("a"), Some(&Value::UInt(7)));
        assert_eq!(value.get("b").and_then(Value::as_f64), Some(1.5));
        assert_eq!(value.get("s").and_then(Value::as_str), Some("hi"));
        assert_eq!(
            value.get("xs"),
            Some(&Value::Array(vec![Value::Int(-2), Value::Int(5)]))
        );
        assert_eq!(value.get("raw").and_then(Value::as_bytes), Some(&[9u8, 8, 7][..]));
    }

    #[test]
    fn truncated_and_absurd_messages_are_errors_not_panics() {
        let set = parse("t/msg/T", "float64 b\nfloat64[] xs\n").unwrap();
        let err = decode(&set, &le_message(&[1, 2, 3])).unwrap_err();
        assert!(err.reason.contains("expected 8 more bytes"), "{}", err.reason);
        let mut body = 1.0f64.to_le_bytes().to_vec();
        body.extend_from_slice(&u32::MAX.to_le_bytes());
        let err = decode(&set, &le_message(&body)).unwrap_err();
        assert!(err.reason.contains("does not fit"), "{}", err.reason);
        assert!(decode(&set, &[0, 1]).is_err());
        assert!(
            decode(&set, &[0, 9, 0, 0])
                .unwrap_err()
                .reason
                .contains("representation")
        );
    }

    proptest::proptest! {
        #[test]
        fn arbitrary_bytes_never_panic_the_decoder(data in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..512)) {
            let set = parse("t/msg/T", "string s\nfloat64[] xs\nuint8[] raw\nint16[3] fixed\nN n\n===\nMSG: t/N\nstring[] names\nbool flag\n").unwrap();
            let _ = decode(&set, &data);
        }

        #[test]
        fn arbitrary_schema_text_never_panics_the_parser(text in "[a-z0-9_/\\[\\]<=# \n=:-]{0,200}") {
            if let Ok(set) = parse("t/msg/T", &text) {
                let _ = decode(&set, &[0, 1, 0, 0, 9, 9, 9, 9, 9, 9, 9, 9]);
            }
        }
    }

    #[test]
    fn json_messages_map_to_the_same_tree() {
        let json: serde_json::Value = serde_json::json!({"pose": {"position": {"x": 1.5, "y": 0, "z": -2}}});
        let value = from_json(&json);
        assert_eq!(value.get("pose.position.x").and_then(Value::as_f64), Some(1.5));
        assert_eq!(value.get("pose.position.z").and_then(Value::as_f64), Some(-2.0));
    }
}
