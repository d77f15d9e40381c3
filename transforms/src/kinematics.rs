//! Forward kinematics of a serial chain read from a URDF robot model: the end-effector pose
//! `base_from_ee` of an arm recorded in joint space (the fork's `bi_arx5`, whose ARX5 SDK ships
//! the URDF its own solver uses), computed only where a model is configured.
//!
//! URDF semantics (ROS `urdf` / KDL): each joint's `origin` is the child frame in the parent
//! link's frame, `rpy` fixed-axis roll, pitch, yaw (`R = Rz(yaw) Ry(pitch) Rx(roll)`), then
//! the joint's motion about (revolute, continuous) or along (prismatic) its unit `axis` in the
//! child frame. Checked against yourdfpy in tests/fixtures/kinematics.

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::error::{Result, TransformError};

/// How one joint of the chain moves.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    Fixed,
    Revolute(Unit<Vector3<f64>>),
    Prismatic(Unit<Vector3<f64>>),
}

/// One joint: the child frame in the parent's at zero, and its motion.
#[derive(Debug, Clone, PartialEq)]
struct ChainJoint {
    name: String,
    parent_from_child: Isometry3<f64>,
    motion: Motion,
}

/// The joints from a base link to an end-effector link of a URDF, in order from the base.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialChain {
    joints: Vec<ChainJoint>,
    base_link: String,
    ee_link: String,
}

/// The longest joint offset accepted (m).
const MAX_LINK_M: f64 = 100.0;

fn model_error(expected: impl Into<String>, got: impl Into<String>) -> TransformError {
    TransformError::InvalidInput {
        field: "robot model",
        expected: expected.into(),
        got: got.into(),
    }
}

fn finite(values: &[f64; 3], what: &str, joint: &str) -> Result<Vector3<f64>> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(Vector3::from(*values))
    } else {
        Err(model_error(
            format!("a finite {what} of joint {joint}"),
            format!("{values:?}"),
        ))
    }
}

impl SerialChain {
    /// The chain from `base_link` to `ee_link` of the URDF document `urdf` (its text).
    /// Refuses a document that does not parse, links that are not in it or not connected,
    /// floating, planar and spherical joints on the chain, and zero or non-finite axes.
    pub fn from_urdf(urdf: &str, base_link: &str, ee_link: &str) -> Result<Self> {
        let robot = urdf_rs::read_from_string(urdf).map_err(|e| model_error("a URDF document", e.to_string()))?;
        let mut joints = Vec::new();
        let mut link = ee_link.to_owned();
        // Walk from the end effector to the base through each link's parent joint: a URDF is a
        // tree, so every link has at most one.
        while link != base_link {
            let Some(joint) = robot.joints.iter().find(|j| j.child.link == link) else {
                return Err(model_error(
                    format!("a chain of joints from link {base_link:?} to link {ee_link:?}"),
                    format!("link {link:?} has no parent joint in robot {:?}", robot.name),
                ));
            };
            if joints.len() > robot.joints.len() {
                return Err(model_error("a tree of links", "a cycle of joints"));
            }
            let origin = &joint.origin;
            let xyz = finite(&origin.xyz, "origin xyz", &joint.name)?;
            // No link of an arm is 100 m long; bounding them keeps every pose finite.
            if xyz.norm() > MAX_LINK_M {
                return Err(model_error(
                    format!("an origin within {MAX_LINK_M} m for joint {}", joint.name),
                    format!("{xyz:?}"),
                ));
            }
            let rpy = finite(&origin.rpy, "origin rpy", &joint.name)?;
            let parent_from_child = Isometry3::from_parts(
                Translation3::from(xyz),
                UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z),
            );
            let axis = || {
                let raw = finite(&joint.axis.xyz, "axis", &joint.name)?;
                Unit::try_new(raw, 1e-9)
                    .ok_or_else(|| model_error(format!("a non-zero axis of joint {}", joint.name), format!("{raw:?}")))
            };
            let motion = match &joint.joint_type {
                urdf_rs::JointType::Fixed => Motion::Fixed,
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => Motion::Revolute(axis()?),
                urdf_rs::JointType::Prismatic => Motion::Prismatic(axis()?),
                other => {
                    return Err(model_error(
                        format!("revolute, continuous, prismatic or fixed joints on the chain to {ee_link:?}"),
                        format!("joint {} of type {other:?}", joint.name),
                    ));
                }
            };
            joints.push(ChainJoint {
                name: joint.name.clone(),
                parent_from_child,
                motion,
            });
            link.clone_from(&joint.parent.link);
        }
        joints.reverse();
        Ok(SerialChain {
            joints,
            base_link: base_link.to_owned(),
            ee_link: ee_link.to_owned(),
        })
    }

    /// The names of the moving joints, from the base: the order [`SerialChain::base_from_ee`]
    /// takes their positions in.
    pub fn joint_names(&self) -> Vec<&str> {
        self.joints
            .iter()
            .filter(|j| j.motion != Motion::Fixed)
            .map(|j| j.name.as_str())
            .collect()
    }

    /// The end-effector link's pose in the base link at joint positions `q` (rad, or m for
    /// prismatic joints), one per moving joint in [`SerialChain::joint_names`] order.
    pub fn base_from_ee(&self, q: &[f64]) -> Result<Isometry3<f64>> {
        let moving = self.joints.iter().filter(|j| j.motion != Motion::Fixed).count();
        if q.len() != moving || q.iter().any(|v| !v.is_finite()) {
            return Err(model_error(
                format!(
                    "{moving} finite joint positions for the chain {} -> {}",
                    self.base_link, self.ee_link
                ),
                format!("{q:?}"),
            ));
        }
        let mut positions = q.iter();
        let mut base_from_link = Isometry3::identity();
        for joint in &self.joints {
            let moved = match joint.motion {
                Motion::Fixed => Isometry3::identity(),
                Motion::Revolute(axis) => Isometry3::from_parts(
                    Translation3::identity(),
                    UnitQuaternion::from_axis_angle(&axis, positions.next().copied().unwrap_or(0.0)),
                ),
                Motion::Prismatic(axis) => Isometry3::from_parts(
                    Translation3::from(axis.into_inner() * positions.next().copied().unwrap_or(0.0)),
                    UnitQuaternion::identity(),
                ),
            };
            base_from_link = base_from_link * joint.parent_from_child * moved;
        }
        Ok(base_from_link)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ARM: &str = r#"<robot name="two_link">
      <link name="base"/><link name="upper"/><link name="lower"/><link name="tool"/>
      <joint name="shoulder" type="revolute">
        <origin xyz="0 0 0.1" rpy="0 0 0"/><parent link="base"/><child link="upper"/>
        <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
      </joint>
      <joint name="elbow" type="revolute">
        <origin xyz="0.3 0 0" rpy="0 0 0"/><parent link="upper"/><child link="lower"/>
        <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
      </joint>
      <joint name="flange" type="fixed">
        <origin xyz="0.2 0 0" rpy="0 0 0"/><parent link="lower"/><child link="tool"/>
      </joint>
    </robot>"#;

    #[test]
    fn a_planar_two_link_arm_reaches_where_trigonometry_says() {
        let chain = SerialChain::from_urdf(ARM, "base", "tool").unwrap();
        assert_eq!(chain.joint_names(), ["shoulder", "elbow"]);
        let (a, b) = (0.4_f64, -0.9_f64);
        let pose = chain.base_from_ee(&[a, b]).unwrap();
        let expected = Vector3::new(
            0.3 * a.cos() + 0.2 * (a + b).cos(),
            0.3 * a.sin() + 0.2 * (a + b).sin(),
            0.1,
        );
        assert!((pose.translation.vector - expected).norm() < 1e-12, "{pose}");
        assert!((pose.rotation.angle() - (a + b).abs()).abs() < 1e-12);
    }

    #[test]
    fn the_x5_arm_matches_yourdfpy() {
        // tests/fixtures/kinematics/generate.py: yourdfpy on the ARX5 SDK's X5.urdf.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/kinematics");
        let urdf = std::fs::read_to_string(dir.join("X5.urdf")).unwrap();
        let fixture: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("x5_fk.json")).unwrap()).unwrap();
        let chain = SerialChain::from_urdf(&urdf, "base_link", "eef_link").unwrap();
        let names: Vec<&str> = fixture["joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(chain.joint_names(), names);
        let cases = fixture["cases"].as_array().unwrap();
        assert!(cases.len() >= 10);
        for case in cases {
            let q: Vec<f64> = case["q"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let matrix = chain.base_from_ee(&q).unwrap().to_homogeneous();
            for (r, row) in case["base_from_ee"].as_array().unwrap().iter().enumerate() {
                for (c, v) in row.as_array().unwrap().iter().enumerate() {
                    let expected = v.as_f64().unwrap();
                    assert!(
                        (matrix[(r, c)] - expected).abs() < 1e-9,
                        "q {q:?} [{r},{c}]: {} vs yourdfpy {expected}",
                        matrix[(r, c)]
                    );
                }
            }
        }
    }

    #[test]
    fn bad_models_and_positions_are_refused_by_name() {
        let error = |r: Result<SerialChain>| r.unwrap_err().to_string();
        assert!(error(SerialChain::from_urdf(ARM, "base", "hand")).contains("\"hand\" has no parent joint"));
        assert!(error(SerialChain::from_urdf("<robot", "base", "tool")).contains("a URDF document"));
        let zero_axis = ARM.replace(
            r#"<axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
      </joint>
      <joint name="flange""#,
            r#"<axis xyz="0 0 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
      </joint>
      <joint name="flange""#,
        );
        assert!(error(SerialChain::from_urdf(&zero_axis, "base", "tool")).contains("non-zero axis of joint elbow"));
        let floating = ARM.replace(
            r#"name="shoulder" type="revolute""#,
            r#"name="shoulder" type="floating""#,
        );
        assert!(error(SerialChain::from_urdf(&floating, "base", "tool")).contains("joint shoulder of type Floating"));
        let chain = SerialChain::from_urdf(ARM, "base", "tool").unwrap();
        assert!(
            chain
                .base_from_ee(&[0.1])
                .unwrap_err()
                .to_string()
                .contains("2 finite joint positions")
        );
        assert!(chain.base_from_ee(&[0.1, f64::NAN]).is_err());
    }
}
