#![no_main]
//! CDR messages of a schema with strings, sequences and nested types never panic the decoder.
use libfuzzer_sys::fuzz_target;

const SCHEMA: &str = "std_msgs/Header header\nstring[] name\nfloat64[] position\nuint8[] data\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

fuzz_target!(|data: &[u8]| {
    if let Ok(set) = touchline_ingest::ros2::parse("sensor_msgs/msg/JointState", SCHEMA) {
        let _ = touchline_ingest::ros2::decode(&set, data);
    }
});
