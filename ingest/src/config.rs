//! Ingest configuration (the `[ingest]` section of touchline.toml).

use serde::{Deserialize, Serialize};
use touchline_store::CollectionSystem;
use touchline_transforms::XENSE_FLARE_FULL_OPENING_M;
use touchline_transforms::{Calibration, GapPolicy, RigidTransform, Rot6dConvention};

use crate::systems::{SystemConfig, Systems};

/// Settings shared by every system, plus one section per system.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Frame clock of the stored episodes, where the source does not fix one (MCAP, SLAM CSV).
    pub fps: f64,
    /// Tracking gaps longer than this are "lost" rather than interpolated, and trigger `gap_policy`.
    pub max_gap_s: f64,
    /// What a gap longer than `max_gap_s` does to its episode.
    pub gap_policy: GapPolicy,
    /// Episodes (or split pieces) shorter than this are dropped; UMI uses 24.
    pub min_frames: usize,
    /// Side of the training-resolution image copy.
    pub image_side: u32,
    /// Task label when the recording carries none.
    pub task: Option<String>,
    /// Operator when the recording names none.
    pub operator: Option<String>,
    /// TacUMI (LeRobot) settings.
    pub tacumi: TacUmiConfig,
    /// SLAM-UMI settings.
    pub slam_umi: SlamUmiConfig,
    /// VR teleop (ROS 2 bag) settings.
    pub vr_teleop: VrTeleopConfig,
    /// Bounds on what a recording may ask to be allocated or looped over, and on what is
    /// physically possible.
    pub limits: Limits,
    /// Robot models of arms recorded in joint space only (`[[ingest.robot_model]]`): one per
    /// arm in the recording's order, or one for every arm. Where given, each frame's
    /// end-effector pose is computed from the joints by forward kinematics; where not, such
    /// episodes hold joints and no invented poses.
    pub robot_model: Vec<RobotModel>,
    /// A lab's own collection systems, or more formats and robot types for known ones
    /// (`[[ingest.systems]]`).
    pub systems: Vec<SystemConfig>,
    /// The system this ingest files its episodes under (`--system`, `?system=`); none: by
    /// the recording's `robot_type` and format. Not read from the file.
    #[serde(skip)]
    pub system: Option<CollectionSystem>,
    /// The service upload the recording came in, recorded with its source (the lineage of
    /// its episodes). Not read from the file.
    #[serde(skip)]
    pub upload: Option<touchline_store::UploadOrigin>,
}

impl IngestConfig {
    /// The systems this configuration knows.
    pub fn systems(&self) -> Systems<'_> {
        Systems(&self.systems)
    }
}

/// A URDF and the chain of it that is the arm (`[[ingest.robot_model]]`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotModel {
    /// The URDF file (the fork's ARX5 SDK: `ARX5_SDK/models/X5.urdf`).
    pub urdf: std::path::PathBuf,
    /// The link the poses are in (the SDK's `base_link`).
    pub base_link: String,
    /// The end-effector link (the SDK's `eef_link`).
    pub ee_link: String,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            fps: 30.0,
            max_gap_s: 0.5,
            gap_policy: GapPolicy::Invalidate,
            min_frames: 24,
            image_side: touchline_store::TRAIN_IMAGE_SIDE,
            task: None,
            operator: None,
            tacumi: TacUmiConfig::default(),
            slam_umi: SlamUmiConfig::default(),
            vr_teleop: VrTeleopConfig::default(),
            limits: Limits::default(),
            robot_model: Vec::new(),
            systems: Vec::new(),
            system: None,
            upload: None,
        }
    }
}

/// Limits checked before anything a file declares is allocated, decompressed or looped
/// over (sizes), and on the physical values read (`[ingest.limits]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Largest single piece held in memory at once: an MCAP record or decompressed chunk, a
    /// zarr chunk, a zip entry, a metadata file.
    pub max_record_bytes: u64,
    /// Largest array a reader decodes whole (a replay buffer's low-dimensional arrays).
    pub max_array_bytes: u64,
    /// Most bytes all of a zip archive's entries may declare, uncompressed.
    pub max_archive_bytes: u64,
    /// Most entries a zip archive may hold.
    pub max_archive_entries: usize,
    /// Highest uncompressed-to-compressed ratio of a zip entry larger than 16 MiB (deflate
    /// reaches about 1000 on zeros; a replay buffer's chunks are Blosc, JPEG XL or stored:
    /// near 1).
    pub max_compression_ratio: u64,
    /// Most chunks a zarr array may be split into.
    pub max_chunks: u64,
    /// Highest frame rate accepted (Hz); the lowest is anything above 0.
    pub max_fps: f64,
    /// Positions farther than this from the base (m) are refused: no arm reaches there.
    pub workspace_radius_m: f64,
    /// Frames whose end effector moves faster than this (m/s) are outliers: past what a hand
    /// or a robot arm moves (a human hand peaks near 5 m/s).
    pub max_speed_m_s: f64,
    /// Frames whose end effector accelerates past this (m/s²) are outliers (about 50 g;
    /// tracking noise at 1 kHz stays below it).
    pub max_accel_m_s2: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_record_bytes: 256 << 20,
            max_array_bytes: 1 << 30,
            max_archive_bytes: 1 << 40,
            max_archive_entries: 10_000_000,
            max_compression_ratio: 100,
            max_chunks: 100_000_000,
            max_fps: 10_000.0,
            workspace_radius_m: 10.0,
            max_speed_m_s: 10.0,
            max_accel_m_s2: 500.0,
        }
    }
}

impl IngestConfig {
    /// The same configuration with another tracking-gap limit.
    pub fn with_max_gap(mut self, max_gap_s: f64) -> Self {
        self.max_gap_s = max_gap_s;
        self
    }
}

/// What the pose of a LeRobot dataset's `observation.state` (`tcp.*`) is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StateFrame {
    /// The end effector in the robot base, `base_from_ee`: what the TouchGuide fork records
    /// (`teleop_vive_tracker.py` `get_action`: `ee_init @ inv(vive_init @ vive2ee) @
    /// (vive_current @ vive2ee)`), stored as it is.
    #[default]
    BaseFromEe,
    /// The Vive tracker in the Lighthouse world, `world_from_tracker` (raw tracker logs):
    /// `calibration` (or `anchor`) brings it into the base at ingest.
    WorldFromTracker,
}

/// How TacUMI's LeRobot datasets are read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TacUmiConfig {
    /// Used only with `state_frame = "world_from_tracker"`; its default `tracker_from_ee` is
    /// the fork's `vive_to_ee` (0.16 m along z, quaternion wxyz [0.676, -0.207, -0.207, -0.676]).
    pub calibration: Calibration,
    /// What `observation.state` holds (the fork: `base_from_ee`).
    pub state_frame: StateFrame,
    /// With `world_from_tracker`: one `[x, y, z, qw, qx, qy, qz]` per arm, the end effector's
    /// pose in the base at each episode's first frame (the fork's `init_tcp_pose`, by which it
    /// anchors the tracker at connect time). Replaces `calibration.world_from_base`.
    pub anchor: Option<Vec<[f64; 7]>>,
    /// The rot6d convention of the state (the fork: columns).
    pub rot6d: Rot6dConvention,
    /// Feature holding the pose (`observation.state`).
    pub state_key: String,
    /// Gripper width in metres that `gripper.pos = 1` stands for. The fork records the Xense
    /// Flare's encoder normalised to [0, 1] (`xense_flare.py` `get_gripper_position`: readout
    /// over `gripper_max_readout` = 83, 1 = fully open); the Flare opens 85 mm
    /// (`gripper_max_pos`). A dataset that already holds metres takes 1.0.
    pub gripper_full_opening_m: f64,
    /// The FFmpeg binary for videos that are not AV1 (H.264, HEVC); AV1 needs none.
    pub ffmpeg: String,
    /// How far a frame's time may be from `from_timestamp + timestamp` (LeRobot's
    /// `tolerance_s`, 1e-4 s).
    pub video_tolerance_s: f64,
}

impl Default for TacUmiConfig {
    fn default() -> Self {
        TacUmiConfig {
            calibration: Calibration::default(),
            state_frame: StateFrame::BaseFromEe,
            anchor: None,
            rot6d: Rot6dConvention::Columns,
            state_key: "observation.state".into(),
            gripper_full_opening_m: XENSE_FLARE_FULL_OPENING_M,
            ffmpeg: "ffmpeg".into(),
            video_tolerance_s: 1e-4,
        }
    }
}

/// How SLAM-UMI outputs are read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlamUmiConfig {
    /// SLAM map frame to robot base, and camera to TCP.
    pub calibration: Calibration,
    /// Frame rate of replay buffers (zarr stores none; UMI's GoPros record 59.94 fps).
    pub replay_buffer_fps: f64,
}

impl Default for SlamUmiConfig {
    fn default() -> Self {
        SlamUmiConfig {
            replay_buffer_fps: 59.94,
            calibration: Calibration {
                world_from_base: RigidTransform::default(),
                tracker_from_ee: RigidTransform::default(),
            },
        }
    }
}

/// Which topics of a bag are what. Empty entries are detected by schema name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TopicMap {
    /// End-effector pose per arm: PoseStamped, TransformStamped or TFMessage topics.
    pub ee_pose: Vec<String>,
    /// Child frame to follow on TFMessage/TransformStamped topics, per arm.
    pub ee_child_frame: Vec<String>,
    /// Gripper width per arm: std_msgs Float32/Float64 or JointState (first gripper joint).
    pub gripper: Vec<String>,
    /// JointState topic (none: not read).
    pub joint_states: Option<String>,
    /// WrenchStamped topic per arm (force/torque sensor or the robot's estimate).
    pub wrench: Vec<String>,
    /// Image or CompressedImage topic of the wrist camera (`""`: record no camera).
    pub wrist_image: Option<String>,
}

/// How VR teleop bags are read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VrTeleopConfig {
    /// Which topics hold what (empty: detected by schema and name).
    pub topics: TopicMap,
    /// The recorded poses are the robot's end effector in its base frame: identity by default.
    pub calibration: Calibration,
}

impl Default for VrTeleopConfig {
    fn default() -> Self {
        VrTeleopConfig {
            topics: TopicMap::default(),
            calibration: Calibration {
                world_from_base: RigidTransform::default(),
                tracker_from_ee: RigidTransform::default(),
            },
        }
    }
}
