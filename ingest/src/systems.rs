//! Which collection system a recording is filed under: the formats each system records, the
//! LeRobot `robot_type`s it writes, and a lab's own systems from the configuration
//! (`[[ingest.systems]]`). Every system, known or a lab's own, is checked the same way.

use serde::{Deserialize, Serialize};
use touchline_store::CollectionSystem;

/// The recording formats touchline reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// LeRobot dataset folder (TacUMI, the fork's bi_arx5).
    #[serde(rename = "lerobot")]
    LeRobot,
    /// UMI replay buffer, `.zarr.zip` or `.zarr` (SLAM-UMI).
    ReplayBuffer,
    /// Raw ORB-SLAM3 `camera_trajectory.csv` of one demo (SLAM-UMI).
    Trajectory,
    /// ROS 2 bag in MCAP (VR teleop).
    Bag,
}

impl SourceKind {
    /// The system a recording of this format is filed under when nothing else says.
    pub fn system(self) -> CollectionSystem {
        match self {
            SourceKind::LeRobot => CollectionSystem::TacUmi,
            SourceKind::ReplayBuffer | SourceKind::Trajectory => CollectionSystem::SlamUmi,
            SourceKind::Bag => CollectionSystem::VrTeleop,
        }
    }

    /// The format's name in the configuration (`lerobot`, `replay_buffer`, ...).
    pub fn as_str(self) -> &'static str {
        match self {
            SourceKind::LeRobot => "lerobot",
            SourceKind::ReplayBuffer => "replay_buffer",
            SourceKind::Trajectory => "trajectory",
            SourceKind::Bag => "bag",
        }
    }
}

/// A collection system of the lab's (`[[ingest.systems]]`), or more formats and robot types
/// for a known one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SystemConfig {
    /// Its name (e.g. `quest-umi`); a known name widens that system.
    pub name: CollectionSystem,
    /// The formats it records (`lerobot`, `replay_buffer`, `trajectory`, `bag`).
    pub formats: Vec<SourceKind>,
    /// LeRobot `robot_type`s filed under it by default (e.g. `bi_arx5`); before the known ones.
    #[serde(default)]
    pub robot_types: Vec<String>,
    /// What it is, for people.
    #[serde(default)]
    pub description: Option<String>,
}

/// The formats a known system records and the LeRobot robot types it writes.
fn known(system: CollectionSystem) -> (&'static [SourceKind], &'static [&'static str]) {
    match system {
        // The fork's TacUMI recorder: `lerobot-record --robot.type=xense_flare`.
        CollectionSystem::TacUmi => (&[SourceKind::LeRobot], &["xense_flare"]),
        CollectionSystem::SlamUmi => (&[SourceKind::ReplayBuffer, SourceKind::Trajectory], &[]),
        CollectionSystem::VrTeleop => (&[SourceKind::Bag], &[]),
        // A UMI-style gripper tracked by a Quest controller writes UMI's or LeRobot's formats.
        CollectionSystem::VrTracker => (&[SourceKind::LeRobot, SourceKind::ReplayBuffer], &[]),
        // The fork records bi_arx5 in TEACH_MODE (gravity-compensated, moved by hand) with
        // `--teleop.type=mock_teleop`, whose commands `send_action` never applies.
        CollectionSystem::Kinesthetic => (&[SourceKind::LeRobot], &["bi_arx5"]),
        CollectionSystem::Lab(_) => (&[], &[]),
    }
}

/// The systems of a configuration: the known ones, widened or joined by `[[ingest.systems]]`.
#[derive(Debug, Clone, Copy)]
pub struct Systems<'a>(pub &'a [SystemConfig]);

impl Systems<'_> {
    /// Whether `system` records `kind`.
    pub fn records(&self, system: CollectionSystem, kind: SourceKind) -> bool {
        known(system).0.contains(&kind) || self.configured(system).any(|c| c.formats.contains(&kind))
    }

    fn configured(&self, system: CollectionSystem) -> impl Iterator<Item = &SystemConfig> {
        self.0.iter().filter(move |c| c.name == system)
    }

    /// Whether the configuration or touchline knows `system`.
    pub fn knows(&self, system: CollectionSystem) -> bool {
        !system.is_lab() || self.configured(system).next().is_some()
    }

    /// The system a LeRobot `robot_type` is filed under: the configuration's first, then the
    /// known ones'.
    pub fn for_robot_type(&self, robot_type: &str) -> Option<CollectionSystem> {
        self.0
            .iter()
            .find(|c| c.robot_types.iter().any(|r| r == robot_type))
            .map(|c| c.name)
            .or_else(|| {
                CollectionSystem::KNOWN
                    .into_iter()
                    .find(|s| known(*s).1.contains(&robot_type))
            })
    }

    /// Why `claimed` cannot be the system of a `kind` recording, if it cannot.
    pub fn refuse(&self, claimed: CollectionSystem, kind: SourceKind) -> Option<String> {
        if !self.knows(claimed) {
            return Some(format!(
                "{claimed} is not a known system (known: {}); a lab names its own in [[ingest.systems]] with the formats it records",
                self.names().join(", ")
            ));
        }
        (!self.records(claimed, kind)).then(|| {
            format!(
                "its layout is a {} recording ({}'s format), which {claimed} does not record (it records {})",
                kind.as_str(),
                kind.system(),
                self.formats(claimed).join(", ")
            )
        })
    }

    fn formats(&self, system: CollectionSystem) -> Vec<&'static str> {
        let mut out: Vec<&'static str> = known(system).0.iter().map(|k| k.as_str()).collect();
        for c in self.configured(system) {
            out.extend(c.formats.iter().map(|k| k.as_str()));
        }
        out.dedup();
        out
    }

    /// Every system's name: the known ones, then the configuration's own.
    pub fn names(&self) -> Vec<String> {
        let mut all: Vec<CollectionSystem> = CollectionSystem::KNOWN.to_vec();
        all.extend(self.0.iter().map(|c| c.name));
        CollectionSystem::present(all).iter().map(|s| s.to_string()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lab() -> Vec<SystemConfig> {
        vec![SystemConfig {
            name: "quest-umi".parse().unwrap(),
            formats: vec![SourceKind::ReplayBuffer],
            robot_types: vec!["bi_arx5".into()],
            description: None,
        }]
    }

    #[test]
    fn every_system_is_checked_alike() {
        let configured = lab();
        let systems = Systems(&configured);
        let quest: CollectionSystem = "quest-umi".parse().unwrap();
        assert!(systems.refuse(quest, SourceKind::ReplayBuffer).is_none());
        let why = systems.refuse(quest, SourceKind::Bag).unwrap();
        assert!(
            why.contains("a bag recording") && why.contains("records replay_buffer"),
            "{why}"
        );
        assert!(
            systems
                .refuse(CollectionSystem::Kinesthetic, SourceKind::LeRobot)
                .is_none()
        );
        assert!(systems.refuse(CollectionSystem::TacUmi, SourceKind::Bag).is_some());
        let unknown = systems.refuse("my-rig".parse().unwrap(), SourceKind::LeRobot).unwrap();
        assert!(
            unknown.contains("[[ingest.systems]]") && unknown.contains("quest-umi"),
            "{unknown}"
        );
    }

    #[test]
    fn robot_types_file_recordings_with_the_configuration_first() {
        assert_eq!(
            Systems(&[]).for_robot_type("bi_arx5"),
            Some(CollectionSystem::Kinesthetic)
        );
        assert_eq!(
            Systems(&[]).for_robot_type("xense_flare"),
            Some(CollectionSystem::TacUmi)
        );
        assert_eq!(Systems(&[]).for_robot_type("so100"), None);
        let configured = lab();
        assert_eq!(
            Systems(&configured).for_robot_type("bi_arx5").map(|s| s.to_string()),
            Some("quest-umi".into())
        );
    }
}
