//! Calibration: the rigid transforms between tracker, end effector, world and robot base.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TransformError};

/// A rigid transform as written in a config file: translation in metres and a rotation,
/// either as roll/pitch/yaw in radians (applied as R = Rz(yaw) Ry(pitch) Rx(roll)) or as a
/// quaternion `[w, x, y, z]` (the fork's `vive_to_ee_quat` order), not both.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RigidTransform {
    /// Translation (m).
    #[serde(default)]
    pub translation: [f64; 3],
    /// Roll, pitch, yaw (rad); zero where `quat_wxyz` is given.
    #[serde(default)]
    pub rpy: [f64; 3],
    /// Rotation as a unit quaternion `[w, x, y, z]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quat_wxyz: Option<[f64; 4]>,
}

/// How far from 1 a configured quaternion's norm may be (the fork's constants are rounded to
/// three digits: |q| = 0.9998) before it is refused rather than normalised.
const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

impl RigidTransform {
    /// A pure translation.
    pub fn translation(translation: [f64; 3]) -> Self {
        RigidTransform {
            translation,
            rpy: [0.0; 3],
            quat_wxyz: None,
        }
    }

    /// A transform from a position and a `[w, x, y, z]` quaternion.
    pub fn from_quaternion(translation: [f64; 3], quat_wxyz: [f64; 4]) -> Self {
        RigidTransform {
            translation,
            rpy: [0.0; 3],
            quat_wxyz: Some(quat_wxyz),
        }
    }

    /// The transform as an isometry; a non-unit quaternion or both rotations set is an error naming `field`.
    pub fn to_isometry(&self, field: &'static str) -> Result<Isometry3<f64>> {
        let quat = self.quat_wxyz.unwrap_or([1.0, 0.0, 0.0, 0.0]);
        if self
            .translation
            .iter()
            .chain(&self.rpy)
            .chain(&quat)
            .any(|v| !v.is_finite())
        {
            return Err(TransformError::InvalidInput {
                field,
                expected: "finite translation, rpy and quat_wxyz".into(),
                got: format!("{self:?}"),
            });
        }
        let rotation = match self.quat_wxyz {
            Some([w, x, y, z]) => {
                if self.rpy != [0.0; 3] {
                    return Err(TransformError::InvalidInput {
                        field,
                        expected: "either rpy or quat_wxyz, not both".into(),
                        got: format!("{self:?}"),
                    });
                }
                let q = nalgebra::Quaternion::new(w, x, y, z);
                if (q.norm() - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                    return Err(TransformError::InvalidInput {
                        field,
                        expected: format!(
                            "a unit quaternion [w, x, y, z] (norm within {QUATERNION_NORM_TOLERANCE} of 1)"
                        ),
                        got: format!("{quat:?} (norm {})", q.norm()),
                    });
                }
                UnitQuaternion::from_quaternion(q)
            }
            None => {
                let [roll, pitch, yaw] = self.rpy;
                UnitQuaternion::from_euler_angles(roll, pitch, yaw)
            }
        };
        Ok(Isometry3::from_parts(
            Translation3::from(Vector3::from(self.translation)),
            rotation,
        ))
    }
}

/// The Xense Flare gripper's full opening (the fork's `gripper_max_pos`, 85 mm): TacUMI's
/// recorded gripper value is the opening over it. Here, below ingest and the simulator, so
/// that both read the same value.
pub const XENSE_FLARE_FULL_OPENING_M: f64 = 0.085;

/// The TouchGuide fork's tracker-to-TCP transform (`vive_to_ee_pos`, `vive_to_ee_quat` of
/// `teleoperators/vive_tracker/config_vive_tracker.py`): 16 cm along the tracker's z axis and
/// the tracker's mounting rotation.
pub const TACUMI_TRACKER_FROM_EE: [f64; 3] = [0.0, 0.0, 0.16];
/// The rotation of [`TACUMI_TRACKER_FROM_EE`], `[w, x, y, z]`.
pub const TACUMI_TRACKER_FROM_EE_QUAT_WXYZ: [f64; 4] = [0.676, -0.207, -0.207, -0.676];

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
    RigidTransform::from_quaternion(TACUMI_TRACKER_FROM_EE, TACUMI_TRACKER_FROM_EE_QUAT_WXYZ)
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
    /// The rig of a calibration, its transforms checked.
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

    /// The fork's anchoring (`teleop_vive_tracker.py`, `connect`): the base frame is chosen
    /// so that the end effector at the first tracker reading `world_from_tracker_0` is
    /// `base_from_ee_0` (the robot's `init_tcp_pose`), i.e.
    /// `base_from_world = base_from_ee_0 * inv(world_from_tracker_0 * tracker_from_ee)`.
    pub fn anchored(&self, world_from_tracker_0: &Isometry3<f64>, base_from_ee_0: &Isometry3<f64>) -> Rig {
        Rig {
            base_from_world: base_from_ee_0 * (world_from_tracker_0 * self.tracker_from_ee).inverse(),
            tracker_from_ee: self.tracker_from_ee,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn tracker_offset_moves_the_tcp_along_the_tracker_z_axis() {
        let rig = Rig::new(&Calibration {
            world_from_base: RigidTransform::default(),
            tracker_from_ee: RigidTransform::translation(TACUMI_TRACKER_FROM_EE),
        })
        .unwrap();
        // Tracker at (1, 0, 0) rotated 90 degrees about x: its z axis points along world -y.
        let world_from_tracker = Isometry3::from_parts(
            Translation3::new(1.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0),
        );
        let ee = rig.base_from_ee(&world_from_tracker);
        assert!((ee.translation.vector - Vector3::new(1.0, -0.16, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn the_default_tracker_from_ee_is_the_forks_vive_to_ee() {
        // The fork builds the matrix with quaternion_to_matrix([pos, quat], "wxyz") and uses
        // it as `vive_current @ vive2ee`; its rotation columns, computed by hand from the
        // normalised quaternion (0.676, -0.207, -0.207, -0.676) / 0.99982:
        let rig = Rig::new(&Calibration::default()).unwrap();
        let m = rig.tracker_from_ee.rotation.to_rotation_matrix();
        let n = (2.0 * 0.676_f64.powi(2) + 2.0 * 0.207_f64.powi(2)).sqrt();
        let (w, x, y, z) = (0.676 / n, -0.207 / n, -0.207 / n, -0.676 / n);
        let expected = nalgebra::Matrix3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        );
        assert!((m.matrix() - expected).norm() < 1e-12, "{m}");
        assert!((rig.tracker_from_ee.translation.vector - Vector3::new(0.0, 0.0, 0.16)).norm() < 1e-15);
        // Mostly a quarter turn about z with the tracker's tilt: not the identity.
        assert!(rig.tracker_from_ee.rotation.angle() > 1.0);
    }

    #[test]
    fn quaternions_that_are_not_unit_or_doubled_with_rpy_are_refused() {
        let far = RigidTransform::from_quaternion([0.0; 3], [2.0, 0.0, 0.0, 0.0]);
        let err = far.to_isometry("tracker_from_ee").unwrap_err().to_string();
        assert!(
            err.contains("tracker_from_ee") && err.contains("unit quaternion"),
            "{err}"
        );
        let both = RigidTransform {
            rpy: [0.1, 0.0, 0.0],
            ..RigidTransform::from_quaternion([0.0; 3], [1.0, 0.0, 0.0, 0.0])
        };
        assert!(both.to_isometry("x").unwrap_err().to_string().contains("not both"));
    }

    #[test]
    fn anchoring_puts_the_first_reading_at_the_init_pose() {
        let rig = Rig::new(&Calibration::default()).unwrap();
        let first = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 0.5),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0),
        );
        // The fork's Flexiv Rizon 4 home pose (config_xense_flare.py `init_tcp_pose`).
        let init = Isometry3::from_parts(
            Translation3::new(0.693307, -0.114902, 0.14589),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.004567, 0.003238, 0.999984, 0.001246)),
        );
        let anchored = rig.anchored(&first, &init);
        let at_first = anchored.base_from_ee(&first);
        assert!((at_first.translation.vector - init.translation.vector).norm() < 1e-12);
        assert!(at_first.rotation.angle_to(&init.rotation) < 1e-12);
        // A later reading moves the TCP by the tracker's motion, expressed through vive2ee.
        let later = first * Isometry3::translation(0.0, 0.0, 0.1);
        let moved = anchored.base_from_ee(&later);
        let expected =
            init * rig.tracker_from_ee.inverse() * Isometry3::translation(0.0, 0.0, 0.1) * rig.tracker_from_ee;
        assert!((moved.translation.vector - expected.translation.vector).norm() < 1e-12);
    }

    #[test]
    fn non_finite_calibration_is_rejected_with_its_field() {
        let calibration = Calibration {
            world_from_base: RigidTransform {
                translation: [f64::NAN, 0.0, 0.0],
                ..RigidTransform::default()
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
                world_from_base: RigidTransform { translation: [bx, by, 0.0], rpy: [0.0, 0.0, yaw], quat_wxyz: None },
                tracker_from_ee: RigidTransform { translation: [0.01, -0.02, 0.16], rpy: [0.1, 0.0, 0.2], quat_wxyz: None },
            };
            let rig = Rig::new(&calibration).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let ee = Isometry3::from_parts(Translation3::new(px, py, pz), UnitQuaternion::from_euler_angles(roll, pitch, 0.3));
            let back = rig.base_from_ee(&rig.world_from_tracker(&ee));
            prop_assert!((back.translation.vector - ee.translation.vector).norm() < 1e-9);
            prop_assert!((back.rotation.to_rotation_matrix().matrix() - ee.rotation.to_rotation_matrix().matrix()).norm() < 1e-9);
        }
    }
}
