//! Identifiers and small value types parsed at the edge, so the rest of the code cannot hold bad states.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Result, StoreError};

/// An episode identifier: 1 to 128 characters of `[A-Za-z0-9._-]`, not starting with `.`.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct EpisodeId(String);

/// The OpenAPI schema states what [`EpisodeId::new`] accepts.
#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for EpisodeId {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .pattern(Some("^[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}$"))
            .description(Some("An episode id"))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for EpisodeId {}

impl EpisodeId {
    /// Parses an episode id.
    pub fn new(raw: impl Into<String>) -> Result<Self> {
        let raw = raw.into();
        let ok_chars = raw
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
        if raw.is_empty() || raw.len() > 128 || !ok_chars || raw.starts_with('.') {
            return Err(StoreError::invalid(
                "episode_id",
                "1-128 characters of [A-Za-z0-9._-], not starting with '.'",
                raw,
            ));
        }
        Ok(EpisodeId(raw))
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for EpisodeId {
    type Error = StoreError;
    fn try_from(value: String) -> Result<Self> {
        EpisodeId::new(value)
    }
}

impl From<EpisodeId> for String {
    fn from(value: EpisodeId) -> Self {
        value.0
    }
}

impl FromStr for EpisodeId {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<Self> {
        EpisodeId::new(s)
    }
}

impl fmt::Display for EpisodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// Index of a frame within its episode (0-based, on the episode's frame clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct FrameIndex(pub u32);

impl fmt::Display for FrameIndex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// The collection system a demonstration was recorded with: one of the systems touchline
/// knows, or a lab's own, named in its configuration. In the store and on the wire, its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum CollectionSystem {
    /// TacUMI handheld gripper: Vive tracker, Xense tactile sensors, LeRobot v3 recordings.
    TacUmi,
    /// SLAM-based UMI (GoPro + ORB-SLAM3), replay buffer and camera trajectories.
    SlamUmi,
    /// VR teleoperation recorded as ROS 2 MCAP bags.
    VrTeleop,
    /// A handheld gripper tracked by a VR motion tracker (a Meta Quest controller): the
    /// paper's user-study row "VR Motion Tracker" (exUMI, ViTaMIn-B).
    VrTracker,
    /// Kinesthetic teaching: the robot itself moved by hand, gravity-compensated (the TouchGuide
    /// fork records `bi_arx5` in its default `TEACH_MODE` with `--teleop.type=mock_teleop`, a
    /// stub whose commands the robot ignores), recorded robot-side in joint space.
    Kinesthetic,
    /// A lab's own system.
    Lab(SystemName),
}

/// The name of a lab's own collection system: 1 to 31 characters of `a-z`, `0-9`, `-` and
/// `_`, starting with a letter. Kept inline so that a [`CollectionSystem`] is `Copy`.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SystemName {
    len: u8,
    bytes: [u8; SystemName::MAX],
}

impl SystemName {
    /// The longest name.
    pub const MAX: usize = 31;

    /// Parses a name.
    pub fn new(raw: &str) -> Result<Self> {
        let ok = !raw.is_empty()
            && raw.len() <= Self::MAX
            && raw.bytes().next().is_some_and(|b| b.is_ascii_lowercase())
            && raw
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
        if !ok {
            return Err(StoreError::invalid(
                "system",
                format!(
                    "a known system ({}) or a lab's own name: 1 to {} of a-z, 0-9, - and _, starting with a letter",
                    CollectionSystem::KNOWN.map(CollectionSystem::name).join(", "),
                    Self::MAX
                ),
                raw,
            ));
        }
        let mut bytes = [0u8; Self::MAX];
        bytes.iter_mut().zip(raw.bytes()).for_each(|(slot, b)| *slot = b);
        Ok(SystemName {
            len: raw.len() as u8,
            bytes,
        })
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        // Only ASCII is ever stored (checked by `new`).
        std::str::from_utf8(self.bytes.get(..usize::from(self.len)).unwrap_or_default()).unwrap_or_default()
    }
}

impl fmt::Debug for SystemName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl CollectionSystem {
    /// The systems touchline knows, in the paper's order (its user study: VR teleop, SLAM-UMI,
    /// VR motion tracker, TacUMI), then kinesthetic teaching.
    pub const KNOWN: [CollectionSystem; 5] = [
        CollectionSystem::TacUmi,
        CollectionSystem::SlamUmi,
        CollectionSystem::VrTeleop,
        CollectionSystem::VrTracker,
        CollectionSystem::Kinesthetic,
    ];

    /// The name of a known system (`tacumi`, `slam-umi`, `vr-teleop`, `vr-tracker`,
    /// `kinesthetic`); a lab's own: `lab` (see [`Self::as_str`]).
    pub const fn name(self) -> &'static str {
        match self {
            CollectionSystem::TacUmi => "tacumi",
            CollectionSystem::SlamUmi => "slam-umi",
            CollectionSystem::VrTeleop => "vr-teleop",
            CollectionSystem::VrTracker => "vr-tracker",
            CollectionSystem::Kinesthetic => "kinesthetic",
            CollectionSystem::Lab(_) => "lab",
        }
    }

    /// The name used in the store and on the command line.
    pub fn as_str(&self) -> &str {
        match self {
            CollectionSystem::Lab(name) => name.as_str(),
            known => known.name(),
        }
    }

    /// Whether it is a lab's own system.
    pub fn is_lab(&self) -> bool {
        matches!(self, CollectionSystem::Lab(_))
    }

    /// The systems of `systems`, each once: known ones in the paper's order, then a lab's
    /// own by name (what a table or a chart has a column for).
    pub fn present(systems: impl IntoIterator<Item = CollectionSystem>) -> Vec<CollectionSystem> {
        let set: std::collections::BTreeSet<CollectionSystem> = systems.into_iter().collect();
        set.into_iter().collect()
    }
}

impl FromStr for CollectionSystem {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<Self> {
        match CollectionSystem::KNOWN.into_iter().find(|system| system.name() == s) {
            Some(known) => Ok(known),
            None => SystemName::new(s).map(CollectionSystem::Lab),
        }
    }
}

impl TryFrom<String> for CollectionSystem {
    type Error = StoreError;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<CollectionSystem> for String {
    fn from(system: CollectionSystem) -> String {
        system.as_str().to_owned()
    }
}

impl fmt::Display for CollectionSystem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for CollectionSystem {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .pattern(Some("^[a-z][a-z0-9_-]{0,30}$"))
            .description(Some(
                "A collection system: tacumi, slam-umi, vr-teleop, vr-tracker, kinesthetic, or a lab's own (named in \
                 its configuration)",
            ))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for CollectionSystem {}

/// How a frame's pose came to be: measured, filled in by interpolation, or not known at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingState {
    /// Tracked at this frame.
    Ok = 0,
    /// Filled in between tracked samples (a short gap).
    Interpolated = 1,
    /// Tracking lost: the pose is held, not measured.
    Lost = 2,
}

impl TrackingState {
    /// The code stored in the `tracking` column.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The state of a stored code; other codes are an error.
    pub fn from_code(code: u8) -> Result<Self> {
        match code {
            0 => Ok(TrackingState::Ok),
            1 => Ok(TrackingState::Interpolated),
            2 => Ok(TrackingState::Lost),
            other => Err(StoreError::invalid(
                "tracking",
                "0 (ok), 1 (interpolated) or 2 (lost)",
                other.to_string(),
            )),
        }
    }
}

/// Name of a media stream (`wrist_cam`, `left_tactile`, ...): 1-64 characters of `[a-z0-9_]`.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct StreamName(String);

/// The OpenAPI schema states what [`StreamName::new`] accepts, so that a schema-valid name
/// is never refused.
#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for StreamName {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .pattern(Some("^[a-z0-9_]{1,64}$"))
            .description(Some("A media stream's name (`wrist_cam`, `left_tactile`)"))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for StreamName {}

impl StreamName {
    /// A stream name: lower-case letters, digits and `_`, not empty.
    pub fn new(raw: impl Into<String>) -> Result<Self> {
        let raw = raw.into();
        let ok = !raw.is_empty()
            && raw.len() <= 64
            && raw
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
        if !ok {
            return Err(StoreError::invalid("stream", "1-64 characters of [a-z0-9_]", raw));
        }
        Ok(StreamName(raw))
    }

    /// The name as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for StreamName {
    type Error = StoreError;
    fn try_from(value: String) -> Result<Self> {
        StreamName::new(value)
    }
}

impl From<StreamName> for String {
    fn from(value: StreamName) -> Self {
        value.0
    }
}

impl fmt::Display for StreamName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A table of the store: `episodes`, `frames`, or the media table of one stream.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum TableName {
    /// One row per episode.
    Episodes,
    /// One row per frame.
    Frames,
    /// One row per frame of one image stream.
    Media(StreamName),
    /// One row per compressed sample of one recorded video stream, as the recorder wrote it.
    Video(StreamName),
    /// CPM feasibility scores: one row per frame and observation offset (`touchline score`).
    Scores,
    /// Frozen-encoder embeddings of one image stream: one row per frame (`touchline embed`).
    Embeddings {
        /// The image stream embedded.
        stream: StreamName,
        /// The encoder's name (the same characters as a stream's).
        encoder: StreamName,
    },
}

impl TableName {
    /// The name used in manifests and as the data folder: `episodes`, `frames`, `media.<stream>`.
    pub fn as_string(&self) -> String {
        match self {
            TableName::Episodes => "episodes".to_owned(),
            TableName::Frames => "frames".to_owned(),
            TableName::Media(stream) => format!("media.{stream}"),
            TableName::Video(stream) => format!("video.{stream}"),
            TableName::Scores => "scores".to_owned(),
            TableName::Embeddings { stream, encoder } => format!("embeddings.{stream}.{encoder}"),
        }
    }

    /// Parses a table name as manifests write it.
    pub fn parse(raw: &str) -> Result<Self> {
        match raw {
            "episodes" => Ok(TableName::Episodes),
            "frames" => Ok(TableName::Frames),
            "scores" => Ok(TableName::Scores),
            other => {
                if let Some(stream) = other.strip_prefix("media.") {
                    return Ok(TableName::Media(StreamName::new(stream)?));
                }
                if let Some(stream) = other.strip_prefix("video.") {
                    return Ok(TableName::Video(StreamName::new(stream)?));
                }
                // Stream and encoder names hold no dots.
                if let Some((stream, encoder)) = other.strip_prefix("embeddings.").and_then(|r| r.split_once('.')) {
                    return Ok(TableName::Embeddings {
                        stream: StreamName::new(stream)?,
                        encoder: StreamName::new(encoder)?,
                    });
                }
                Err(StoreError::invalid(
                    "table",
                    "episodes, frames, scores, media.<stream>, video.<stream> or embeddings.<stream>.<encoder>",
                    other,
                ))
            }
        }
    }
}

impl fmt::Display for TableName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.as_string())
    }
}

// In manifests a table is its name: `episodes`, `frames`, `media.<stream>`. The derived
// order (episodes < frames < media by stream) is the order of those names, so manifests
// keep their key order.
impl serde::Serialize for TableName {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.as_string())
    }
}

impl<'de> serde::Deserialize<'de> for TableName {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        let raw = String::deserialize(deserializer)?;
        TableName::parse(&raw).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn episode_id_rejects_path_tricks() {
        for bad in ["", "../x", "a/b", ".hidden", "a b", &"x".repeat(129)] {
            let err = EpisodeId::new(bad).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains("invalid episode_id"), "{bad:?} gave {err:?}");
        }
        assert_eq!(
            EpisodeId::new("tacumi-0a1b-007").map(String::from).ok().as_deref(),
            Some("tacumi-0a1b-007")
        );
    }

    #[test]
    fn table_names_round_trip() {
        for raw in [
            "episodes",
            "frames",
            "scores",
            "media.wrist_cam",
            "media.left_tactile",
            "embeddings.wrist_cam.dinov2_small",
        ] {
            let table = TableName::parse(raw).ok();
            assert_eq!(table.map(|t| t.as_string()).as_deref(), Some(raw));
        }
        assert!(matches!(
            TableName::parse("media.Wrist"),
            Err(StoreError::InvalidValue { field: "stream", .. })
        ));
        for bad in ["embeddings.wrist_cam", "embeddings.wrist_cam.dino.v2", "embeddings..x"] {
            assert!(TableName::parse(bad).is_err(), "{bad}");
        }
        assert!(matches!(
            TableName::parse("poses"),
            Err(StoreError::InvalidValue { field: "table", .. })
        ));
    }

    #[test]
    fn systems_parse_and_print() {
        for system in CollectionSystem::KNOWN {
            assert_eq!(system.as_str().parse::<CollectionSystem>().ok(), Some(system));
        }
        // A lab's own system is any well-formed name; a known name is never a lab's.
        let own: CollectionSystem = "quest-umi_2".parse().unwrap();
        assert!(own.is_lab() && own.as_str() == "quest-umi_2");
        assert_eq!(serde_json::to_string(&own).unwrap(), "\"quest-umi_2\"");
        assert_eq!(
            serde_json::from_str::<CollectionSystem>("\"kinesthetic\"").unwrap(),
            CollectionSystem::Kinesthetic
        );
        for bad in ["", "Umi", "2umi", "umi rig", "a".repeat(32).as_str(), "ümi"] {
            let error = bad.parse::<CollectionSystem>().unwrap_err().to_string();
            assert!(error.contains("a lab's own name"), "{bad:?}: {error}");
        }
        assert!(serde_json::from_str::<CollectionSystem>("\"Bad Name\"").is_err());
    }

    proptest! {
        #[test]
        fn tracking_codes_round_trip(code in 0u8..=255) {
            match TrackingState::from_code(code) {
                Ok(state) => prop_assert_eq!(state.code(), code),
                Err(_) => prop_assert!(code > 2),
            }
        }
    }
}
