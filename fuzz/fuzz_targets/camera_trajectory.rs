#![no_main]
//! Arbitrary CSV text never panics the ORB-SLAM3 trajectory parser.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(rig) = touchline_transforms::Rig::new(&touchline_transforms::Calibration::default()) {
        let _ =
            touchline_ingest::slam_umi::parse_trajectory(std::path::Path::new("camera_trajectory.csv"), &text, &rig);
    }
});
