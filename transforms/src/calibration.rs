//! Calibration: the rigid transforms between tracker, end effector, world and robot base.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TransformError};

/// A rigid transform as written in a config file: translation in metres and a rotation as
/// roll/pitch/yaw in radians (applied as R = Rz(yaw) Ry(pitch) Rx(roll)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RigidTransform {
    #[serde(default)]
    pub translation: [f64; 3],
    #[serde(default)]
    pub rpy: [f64; 3],
}

impl RigidTransform {
    pub fn translation(translation: [f64; 3]) -> Self {
        RigidTransform {
            translation,
            rpy: [0.0; 3],
        }
    }

    pub fn to_isometry(&self, field: &'static str) -> Result<Isometry3<f64>> {
        if self.translation.iter().chain(&self.rpy).any(|v| !v.is_finite()) {
            return Err(TransformError::InvalidInput {
                field,
                expected: "finite translation and rpy".into(),
                got: format!("{self:?}"),
            });
        }
        let [roll, pitch, yaw] = self.rpy;
        Ok(Isometry3::from_parts(
            Translation3::from(Vector3::from(self.translation)),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        ))
    }
}

/// The TouchGuide fork's default tracker-to-TCP offset: 16 cm along the tracker's z axis.
pub const TACUMI_TRACKER_FROM_EE: [f64; 3] = [0.0, 0.0, 0.16];

/// Calibration of one collection rig (TOML section `[calibration]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Robot base in the tracking world frame {W} (Lighthouse / SLAM map), `^W T_B`.
    #[serde(default)]
    pub world_from_base: RigidTransform,
    /// End effector (TCP) in the tracker frame, `^T T_E`, from CAD.
    #[serde(default = "default_tracker_from_ee")]
    pub tracker_from_ee: RigidTransform,
}

fn default_tracker_from_ee() -> RigidTransform {
    RigidTransform::translation(TACUMI_TRACKER_FROM_EE)
}

impl Default for Calibration {
    fn default() -> Self {
        Calibration {
            world_from_base: RigidTransform::default(),
            tracker_from_ee: default_tracker_from_ee(),
        }
    }
}

/// Calibration in the form the hot loop uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rig {
    base_from_world: Isometry3<f64>,
    tracker_from_ee: Isometry3<f64>,
}

impl Rig {
    pub fn new(calibration: &Calibration) -> Result<Self> {
        Ok(Rig {
            base_from_world: calibration.world_from_base.to_isometry("world_from_base")?.inverse(),
            tracker_from_ee: calibration.tracker_from_ee.to_isometry("tracker_from_ee")?,
        })
    }

    /// `base_from_ee = base_from_world * world_from_tracker * tracker_from_ee`.
    pub fn base_from_ee(&self, world_from_tracker: &Isometry3<f64>) -> Isometry3<f64> {
        self.base_from_world * world_from_tracker * self.tracker_from_ee
    }

    /// The inverse: what a tracker in the world reads for a given end-effector pose in the base.
    pub fn world_from_tracker(&self, base_from_ee: &Isometry3<f64>) -> Isometry3<f64> {
        self.base_from_world.inverse() * base_from_ee * self.tracker_from_ee.inverse()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn tracker_offset_moves_the_tcp_along_the_tracker_z_axis() {
        let rig = Rig::new(&Calibration::default()).unwrap();
        // Tracker at (1, 0, 0) rotated 90 degrees about x: its z axis points along world -y.
        let world_from_tracker = Isometry3::from_parts(
            Translation3::new(1.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0),
        );
        let ee = rig.base_from_ee(&world_from_tracker);
        assert!((ee.translation.vector - Vector3::new(1.0, -0.16, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn non_finite_calibration_is_rejected_with_its_field() {
        let calibration = Calibration {
            world_from_base: RigidTransform {
                translation: [f64::NAN, 0.0, 0.0],
                rpy: [0.0; 3],
            },
            ..Default::default()
        };
        let err = Rig::new(&calibration).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("world_from_base"), "{err}");
    }

    proptest! {
        #[test]
        fn world_from_tracker_inverts_base_from_ee(
            bx in -1.0f64..1.0, by in -1.0f64..1.0, yaw in -3.0f64..3.0,
            px in -1.0f64..1.0, py in -1.0f64..1.0, pz in 0.0f64..1.0, roll in -3.0f64..3.0, pitch in -1.5f64..1.5,
        ) {
            let calibration = Calibration {
                world_from_base: RigidTransform { translation: [bx, by, 0.0], rpy: [0.0, 0.0, yaw] },
                tracker_from_ee: RigidTransform { translation: [0.01, -0.02, 0.16], rpy: [0.1, 0.0, 0.2] },
            };
            let rig = Rig::new(&calibration).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let ee = Isometry3::from_parts(Translation3::new(px, py, pz), UnitQuaternion::from_euler_angles(roll, pitch, 0.3));
            let back = rig.base_from_ee(&rig.world_from_tracker(&ee));
            prop_assert!((back.translation.vector - ee.translation.vector).norm() < 1e-9);
            prop_assert!((back.rotation.to_rotation_matrix().matrix() - ee.rotation.to_rotation_matrix().matrix()).norm() < 1e-9);
        }
    }
}
