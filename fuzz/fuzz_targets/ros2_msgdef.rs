#![no_main]
//! Arbitrary schema text never panics the ros2msg parser, and what parses decodes safely.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(set) = touchline_ingest::ros2::parse("fuzz/msg/T", &text) {
        let _ = touchline_ingest::ros2::decode(&set, &[0, 1, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8]);
    }
});
