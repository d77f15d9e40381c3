//! Ingest of touchline: readers of the three collection systems' recordings (TacUMI as
//! LeRobot datasets, SLAM-UMI replay buffers and camera trajectories, VR teleoperation as
//! ROS 2 MCAP bags), and the pipeline that turns them into one store commit per source.

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod arrow_util;
mod assemble;
pub mod blosc;
mod config;
mod error;
pub mod lerobot;
pub mod mcap_file;
pub mod media;
mod pipeline;
mod plausible;
mod report;
pub mod ros2;
mod sink;
pub mod slam_umi;
mod systems;
pub mod vr_teleop;
pub mod zarr;

pub use assemble::{ArmTrack, EpisodeMeta, FrameTable, JointTrack};
pub use config::{IngestConfig, Limits, RobotModel, SlamUmiConfig, StateFrame, TacUmiConfig, TopicMap, VrTeleopConfig};
pub use error::{IngestError, Result};
pub use pipeline::{detect, ingest_path, ingest_paths};
pub use report::{EpisodeSummary, IngestReport, NoProgress, Progress};
pub use sink::{EpisodeSink, MemorySink, SourceInfo, StoreSink, files_under};
pub use systems::{SourceKind, SystemConfig, Systems};
pub use touchline_transforms::XENSE_FLARE_FULL_OPENING_M;
