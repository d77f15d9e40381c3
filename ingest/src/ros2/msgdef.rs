//! Parser of ROS 2 message definitions (`ros2msg` schema text as rosbag2 writes it into
//! MCAP): the main definition, then each dependency after a `=====` line and `MSG: pkg/Type`.

use std::collections::HashMap;

/// A primitive ROS type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Primitive {
    /// `bool`.
    Bool,
    /// `byte`.
    Byte,
    /// `char`.
    Char,
    /// `int8`.
    Int8,
    /// `uint8`.
    UInt8,
    /// `int16`.
    Int16,
    /// `uint16`.
    UInt16,
    /// `int32`.
    Int32,
    /// `uint32`.
    UInt32,
    /// `int64`.
    Int64,
    /// `uint64`.
    UInt64,
    /// `float32`.
    Float32,
    /// `float64`.
    Float64,
    /// `string`.
    String,
    /// `wstring`.
    WString,
}

impl Primitive {
    fn parse(name: &str) -> Option<Self> {
        // Bounded strings (`string<=10`) decode like strings.
        let base = name.split("<=").next().unwrap_or(name);
        Some(match base {
            "bool" => Primitive::Bool,
            "byte" => Primitive::Byte,
            "char" => Primitive::Char,
            "int8" => Primitive::Int8,
            "uint8" => Primitive::UInt8,
            "int16" => Primitive::Int16,
            "uint16" => Primitive::UInt16,
            "int32" => Primitive::Int32,
            "uint32" => Primitive::UInt32,
            "int64" => Primitive::Int64,
            "uint64" => Primitive::UInt64,
            "float32" => Primitive::Float32,
            "float64" => Primitive::Float64,
            "string" => Primitive::String,
            "wstring" => Primitive::WString,
            _ => return None,
        })
    }
}

/// A field's type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FieldType {
    /// A primitive.
    Primitive(Primitive),
    /// Index into [`MessageSet::messages`].
    Message(usize),
}

/// How many values a field holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arity {
    /// One.
    Single,
    /// A fixed-size array.
    Fixed(usize),
    /// Unbounded or bounded (`T[<=N]`) sequence: a uint32 count precedes the elements.
    Sequence,
}

/// One field of a message definition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    /// Its name.
    pub name: String,
    /// Its type.
    pub field_type: FieldType,
    /// How many values.
    pub arity: Arity,
}

/// One message type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MessageDef {
    /// `pkg/msg/Type` as written, or the schema name for the root.
    pub name: String,
    /// Its fields in order.
    pub fields: Vec<Field>,
}

/// A root message and every type it uses, with nested references resolved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MessageSet {
    /// The root type first, then the types it uses.
    pub messages: Vec<MessageDef>,
}

impl MessageSet {
    /// The schema's own type.
    pub fn root(&self) -> Option<&MessageDef> {
        self.messages.first()
    }
}

/// Why a definition could not be parsed: the line and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {reason}")]
pub struct MsgDefError {
    /// The line of the definition.
    pub line: usize,
    /// What was expected there.
    pub reason: String,
}

struct RawField {
    type_name: String,
    arity: Arity,
    name: String,
    line: usize,
}

fn split_type(raw: &str, line: usize) -> Result<(String, Arity), MsgDefError> {
    let Some(open) = raw.find('[') else {
        return Ok((raw.to_owned(), Arity::Single));
    };
    let inner = raw[open + 1..].strip_suffix(']').ok_or_else(|| MsgDefError {
        line,
        reason: format!("unterminated array type `{raw}`"),
    })?;
    let arity = if inner.is_empty() || inner.starts_with("<=") {
        Arity::Sequence
    } else {
        Arity::Fixed(inner.parse().map_err(|_| MsgDefError {
            line,
            reason: format!("array length `{inner}` is not a number"),
        })?)
    };
    Ok((raw[..open].to_owned(), arity))
}

fn parse_section(text: &str, first_line: usize) -> Result<Vec<RawField>, MsgDefError> {
    let mut fields = Vec::new();
    for (offset, raw_line) in text.lines().enumerate() {
        let line = first_line + offset;
        let content = raw_line.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let mut parts = content.split_whitespace();
        let (Some(type_token), Some(name_token)) = (parts.next(), parts.next()) else {
            return Err(MsgDefError {
                line,
                reason: format!("expected `type name`, got `{content}`"),
            });
        };
        // Constants (`uint8 FOO=1`, or `int32 X = 3`) take no space in the message.
        if name_token.contains('=') || parts.clone().next().is_some_and(|p| p.starts_with('=')) {
            continue;
        }
        let (type_name, arity) = split_type(type_token, line)?;
        fields.push(RawField {
            type_name,
            arity,
            name: name_token.to_owned(),
            line,
        });
    }
    Ok(fields)
}

/// `pkg/msg/Type`, `pkg/Type` -> (`pkg`, `Type`).
fn package_and_name(full: &str) -> (Option<&str>, &str) {
    let parts: Vec<&str> = full.split('/').collect();
    match parts.as_slice() {
        [name] => (None, name),
        [package, .., name] => (Some(package), name),
        [] => (None, full),
    }
}

/// Parses a `ros2msg` schema named `root_name` (e.g. `geometry_msgs/msg/PoseStamped`).
#[expect(clippy::too_many_lines, reason = "one match over the ros2msg grammar's line kinds")]
pub fn parse(root_name: &str, text: &str) -> Result<MessageSet, MsgDefError> {
    // Split into sections at `===` lines.
    let mut sections: Vec<(String, String, usize)> = Vec::new();
    let mut current_name = root_name.to_owned();
    let mut current_text = String::new();
    let mut current_start = 1;
    let mut lines = text.lines().enumerate().peekable();
    while let Some((index, line)) = lines.next() {
        if line.trim_start().starts_with("===") {
            sections.push((
                std::mem::take(&mut current_name),
                std::mem::take(&mut current_text),
                current_start,
            ));
            let Some((msg_index, msg_line)) = lines.next() else {
                return Err(MsgDefError {
                    line: index + 1,
                    reason: "separator at end of schema without a `MSG:` line".into(),
                });
            };
            let name = msg_line
                .trim()
                .strip_prefix("MSG:")
                .map(str::trim)
                .ok_or_else(|| MsgDefError {
                    line: msg_index + 1,
                    reason: format!(
                        "expected `MSG: pkg/Type` after the separator, got `{}`",
                        msg_line.trim()
                    ),
                })?;
            current_name = name.to_owned();
            current_start = msg_index + 2;
            continue;
        }
        current_text.push_str(line);
        current_text.push('\n');
    }
    sections.push((current_name, current_text, current_start));

    let raw: Vec<(String, Vec<RawField>)> = sections
        .into_iter()
        .map(|(name, text, start)| Ok((name, parse_section(&text, start)?)))
        .collect::<Result<_, MsgDefError>>()?;

    // Index by full name and by (package, short name).
    let mut by_key: HashMap<(Option<String>, String), usize> = HashMap::new();
    for (index, (name, _)) in raw.iter().enumerate() {
        let (package, short) = package_and_name(name);
        by_key
            .entry((package.map(str::to_owned), short.to_owned()))
            .or_insert(index);
        by_key.entry((None, short.to_owned())).or_insert(index);
    }
    let mut messages = Vec::with_capacity(raw.len());
    for (name, fields) in &raw {
        let (own_package, _) = package_and_name(name);
        let mut resolved = Vec::with_capacity(fields.len());
        for field in fields {
            let field_type = match Primitive::parse(&field.type_name) {
                Some(p) => FieldType::Primitive(p),
                None => {
                    let (package, short) = package_and_name(&field.type_name);
                    // `Header` in old definitions means std_msgs/Header.
                    let package = package.or(if short == "Header" {
                        Some("std_msgs")
                    } else {
                        own_package
                    });
                    let index = by_key
                        .get(&(package.map(str::to_owned), short.to_owned()))
                        .or_else(|| by_key.get(&(None, short.to_owned())))
                        .ok_or_else(|| MsgDefError {
                            line: field.line,
                            reason: format!(
                                "type `{}` of field `{}` is not defined in the schema",
                                field.type_name, field.name
                            ),
                        })?;
                    FieldType::Message(*index)
                }
            };
            resolved.push(Field {
                name: field.name.clone(),
                field_type,
                arity: field.arity,
            });
        }
        messages.push(MessageDef {
            name: name.clone(),
            fields: resolved,
        });
    }
    // A message that contains itself (directly or not) by value cannot be decoded.
    for start in 0..messages.len() {
        let mut stack = vec![(start, 0usize)];
        while let Some((index, depth)) = stack.pop() {
            if depth > messages.len() {
                return Err(MsgDefError {
                    line: 1,
                    reason: format!(
                        "type `{}` contains itself",
                        messages.get(start).map_or("", |m| m.name.as_str())
                    ),
                });
            }
            for field in messages.get(index).map(|m| m.fields.as_slice()).unwrap_or_default() {
                if let (FieldType::Message(inner), Arity::Single | Arity::Fixed(_)) = (&field.field_type, field.arity) {
                    stack.push((*inner, depth + 1));
                }
            }
        }
    }
    Ok(MessageSet { messages })
}

#[cfg(test)]
mod tests {
    use super::*;

    const POSE_STAMPED: &str = "# A Pose with reference coordinate frame and timestamp\n\
std_msgs/Header header\nPose pose\n\
================================================================================\nMSG: std_msgs/Header\n\
builtin_interfaces/Time stamp\nstring frame_id\n\
================================================================================\nMSG: builtin_interfaces/Time\n\
int32 sec\nuint32 nanosec\n\
================================================================================\nMSG: geometry_msgs/Pose\n\
Point position\nQuaternion orientation\n\
================================================================================\nMSG: geometry_msgs/Point\n\
float64 x\nfloat64 y\nfloat64 z\n\
================================================================================\nMSG: geometry_msgs/Quaternion\n\
float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";

    #[test]
    fn pose_stamped_resolves_nested_types_and_defaults() {
        let set = parse("geometry_msgs/msg/PoseStamped", POSE_STAMPED).unwrap();
        assert_eq!(set.messages.len(), 6);
        let root = set.root().unwrap();
        assert_eq!(root.fields.len(), 2);
        let FieldType::Message(pose) = root.fields[1].field_type else {
            panic!()
        };
        assert_eq!(set.messages[pose].name, "geometry_msgs/Pose");
        let quaternion = &set.messages[5];
        assert_eq!(
            quaternion.fields.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(),
            ["x", "y", "z", "w"]
        );
    }

    #[test]
    fn arrays_constants_and_bounded_types() {
        let text = "uint8 FLAG=3\nint32 A = 5\nfloat64[] values\nuint8[16] fixed\nstring<=8[<=4] names\nbool flag\n";
        let set = parse("pkg/msg/T", text).unwrap();
        let fields = &set.root().unwrap().fields;
        assert_eq!(fields.len(), 4);
        assert_eq!(fields[0].arity, Arity::Sequence);
        assert_eq!(fields[1].arity, Arity::Fixed(16));
        assert_eq!(fields[2].arity, Arity::Sequence);
        assert_eq!(fields[2].field_type, FieldType::Primitive(Primitive::String));
    }

    #[test]
    fn unknown_types_and_srv_text_are_errors_with_line() {
        let err = parse("pkg/msg/T", "int32 a\nMystery b\n").unwrap_err();
        assert_eq!(err.line, 2);
        assert!(err.reason.contains("Mystery"), "{}", err.reason);
        // rosbag2 service-event channels carry raw .srv text.
        let err = parse("pkg/srv/AddTwoInts_Event", "int64 a\nint64 b\n---\nint64 sum\n").unwrap_err();
        assert_eq!(err.line, 3);
    }
}
