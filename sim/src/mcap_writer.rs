//! VR teleoperation as a ROS 2 bag in MCAP (rosbag2's storage): CDR messages with the
//! ros2msg schema text rosbag2 embeds.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use touchline_store::CollectionSystem;

use super::render::{encode_jpeg, wrist_image};
use super::{SimulateOptions, Task, Written, expert_for, gaussian, rng_for};

use crate::error::{Result, SimError};

const HEADER: &str = "================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const POSE_BODY: &str = "================================================================================\nMSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n================================================================================\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n================================================================================\nMSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";

/// A little-endian CDR writer; alignment is relative to the end of the 4-byte header.
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(vec![0x00, 0x01, 0x00, 0x00])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
    }
    fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.0.extend_from_slice(b);
    }
    fn f64s(&mut self, values: &[f64]) {
        self.u32(values.len() as u32);
        for v in values {
            self.f64(*v);
        }
    }
    fn header(&mut self, t_ns: u64, frame: &str) {
        self.i32((t_ns / 1_000_000_000) as i32);
        self.u32((t_ns % 1_000_000_000) as u32);
        self.string(frame);
    }
}

/// Maps teleoperator time to expert time: slower overall, with hesitation pauses.
struct Timeline {
    stretch: f64,
    latency_s: f64,
    pauses: Vec<(f64, f64)>,
}

impl Timeline {
    fn expert_time(&self, t: f64) -> f64 {
        let mut t = (t - self.latency_s).max(0.0);
        for &(at, length) in &self.pauses {
            if t > at {
                t = (t - length).max(at);
            }
        }
        t / self.stretch
    }

    fn duration(&self, expert_duration: f64) -> f64 {
        expert_duration * self.stretch + self.pauses.iter().map(|p| p.1).sum::<f64>() + self.latency_s
    }
}

#[expect(
    clippy::too_many_lines,
    reason = "writes one bag top to bottom: schemas, channels, then the messages in time order"
)]
pub(crate) fn write_bag(dir: &Path, options: &SimulateOptions, task: Task, demo: usize) -> Result<Written> {
    std::fs::create_dir_all(dir).map_err(|e| SimError::io(dir, e))?;
    let expert = expert_for(options, task, demo);
    let mut rng = rng_for(options.seed, 4, task, demo);
    let stretch = rng.random_range(1.25..1.45);
    let mut pauses: Vec<(f64, f64)> = (0..2)
        .map(|_| {
            (
                rng.random_range(0.2..0.8) * expert.duration_s * stretch,
                rng.random_range(0.6..1.2),
            )
        })
        .collect();
    pauses.sort_by(|a, b| a.0.total_cmp(&b.0));
    let timeline = Timeline {
        stretch,
        latency_s: 0.15,
        pauses,
    };
    let duration = timeline.duration(expert.duration_s);

    let path = dir.join(format!(
        "{}_0.mcap",
        dir.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    ));
    let file = std::io::BufWriter::new(std::fs::File::create(&path).map_err(|e| SimError::io(&path, e))?);
    let mcap_err = |e: mcap::McapError| SimError::encode(&path, "MCAP", e);
    let mut writer = mcap::WriteOptions::new()
        .profile("ros2")
        // The summary's schema and channel copies come out of a HashMap in mcap 0.25, in a
        // different order each run; without them the same seed writes the same bytes.
        .repeat_channels(false)
        .repeat_schemas(false)
        .create(file)
        .map_err(mcap_err)?;
    let schema = |w: &mut mcap::Writer<_>, name: &str, text: String| w.add_schema(name, "ros2msg", text.as_bytes());
    let pose_schema = schema(
        &mut writer,
        "geometry_msgs/msg/PoseStamped",
        format!("std_msgs/Header header\ngeometry_msgs/Pose pose\n{HEADER}{POSE_BODY}"),
    )
    .map_err(mcap_err)?;
    let joint_schema = schema(
        &mut writer,
        "sensor_msgs/msg/JointState",
        format!(
            "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n{HEADER}"
        ),
    )
    .map_err(mcap_err)?;
    let gripper_schema = schema(&mut writer, "std_msgs/msg/Float32", "float32 data\n".into()).map_err(mcap_err)?;
    let image_schema = schema(
        &mut writer,
        "sensor_msgs/msg/CompressedImage",
        format!("std_msgs/Header header\nstring format\nuint8[] data\n{HEADER}"),
    )
    .map_err(mcap_err)?;
    let no_metadata = BTreeMap::new();
    let channel = |w: &mut mcap::Writer<_>, schema: u16, topic: &str| w.add_channel(schema, topic, "cdr", &no_metadata);
    let pose_channel = channel(&mut writer, pose_schema, "/robot/ee_pose").map_err(mcap_err)?;
    let joint_channel = channel(&mut writer, joint_schema, "/robot/joint_states").map_err(mcap_err)?;
    let gripper_channel = channel(&mut writer, gripper_schema, "/robot/gripper_width").map_err(mcap_err)?;
    let image_channel = channel(&mut writer, image_schema, "/wrist_camera/image/compressed").map_err(mcap_err)?;
    let mut labels = BTreeMap::new();
    labels.insert("task".to_owned(), task.label().to_owned());
    labels.insert("operator".to_owned(), "simulator".to_owned());
    labels.insert("success".to_owned(), "true".to_owned());
    writer
        .write_metadata(&mcap::records::Metadata {
            name: "touchline".into(),
            metadata: labels,
        })
        .map_err(mcap_err)?;

    let t0_ns: u64 = 1_760_000_000_000_000_000 + options.seed % 1000 * 1_000_000_000;
    // (time, kind, k): poses 90 Hz, joints 50 Hz, gripper 20 Hz, images 15 Hz.
    let mut events: Vec<(f64, u8, usize)> = Vec::new();
    for (kind, rate) in [(0u8, 90.0), (1, 50.0), (2, 20.0), (3, 15.0)] {
        for k in 0..=((duration * rate) as usize) {
            events.push((k as f64 / rate, kind, k));
        }
    }
    events.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    for (sequence, (t, kind, _)) in events.into_iter().enumerate() {
        let state = expert.at(timeline.expert_time(t));
        let t_ns = t0_ns + (t * 1e9).round() as u64;
        let mut cdr = Cdr::new();
        let channel_id = match kind {
            0 => {
                // Hand tremor through the VR controller: 0.5 mm.
                let tremor = Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * 0.0005;
                let pose = Isometry3::from_parts(
                    Translation3::from(state.base_from_ee.translation.vector + tremor),
                    state.base_from_ee.rotation,
                );
                cdr.header(t_ns, "base");
                let (v, q): (Vector3<f64>, &UnitQuaternion<f64>) = (pose.translation.vector, &pose.rotation);
                for x in [v.x, v.y, v.z, q.i, q.j, q.k, q.w] {
                    cdr.f64(x);
                }
                pose_channel
            }
            1 => {
                cdr.header(t_ns, "base");
                let names: Vec<String> = (1..=7).map(|j| format!("joint{j}")).collect();
                cdr.u32(names.len() as u32);
                for n in &names {
                    cdr.string(n);
                }
                let p = state.base_from_ee.translation.vector;
                let yaw = state.base_from_ee.rotation.euler_angles().2;
                let joints: Vec<f64> = (0..7)
                    .map(|j| 0.4 * (j as f64 + 1.0) * p.x - 0.3 * p.y + 0.2 * p.z * j as f64 + 0.1 * yaw)
                    .collect();
                cdr.f64s(&joints);
                cdr.f64s(&[]);
                cdr.f64s(&[]);
                joint_channel
            }
            2 => {
                cdr.f32(state.gripper_width as f32);
                gripper_channel
            }
            _ => {
                cdr.header(t_ns, "wrist_camera");
                cdr.string("jpeg");
                let frame = wrist_image(&state, 128, 96, [200, 60 + 40 * task as u8, 40]);
                cdr.bytes(&encode_jpeg(&path, &frame, 85)?);
                image_channel
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: sequence as u32,
            log_time: t_ns,
            publish_time: t_ns,
        };
        writer.write_to_known_channel(&header, &cdr.0).map_err(mcap_err)?;
    }
    writer.finish().map_err(mcap_err)?;
    Ok(Written {
        system: CollectionSystem::VrTeleop,
        path: dir.to_owned(),
        episodes: 1,
    })
}
