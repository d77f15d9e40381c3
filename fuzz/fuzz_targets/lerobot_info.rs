#![no_main]
//! Arbitrary info.json text never panics the LeRobot metadata parser.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = touchline_ingest::lerobot::parse_info(std::path::Path::new("info.json"), &text);
});
