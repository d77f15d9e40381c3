#![no_main]
//! Arbitrary text never panics the URDF chain reader, and a chain it accepts takes any
//! finite joint positions.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(chain) = touchline_transforms::SerialChain::from_urdf(text, "base_link", "eef_link") {
        let q = vec![0.5; chain.joint_names().len()];
        let pose = chain.base_from_ee(&q).expect("finite positions of the right count");
        assert!(pose.translation.vector.iter().all(|v| v.is_finite()));
    }
});
