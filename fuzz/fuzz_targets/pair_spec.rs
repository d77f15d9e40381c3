#![no_main]
//! Arbitrary JSON never panics the sampler's spec parsing and epoch planning (a spec arrives
//! from HTTP requests); an accepted spec plans every anchor exactly once.
use libfuzzer_sys::fuzz_target;
use touchline_transforms::{PairSpec, plan_epoch, shard_batches};

fuzz_target!(|data: &[u8]| {
    let Ok(spec) = serde_json::from_slice::<PairSpec>(data) else {
        return;
    };
    if spec.check().is_err() {
        return;
    }
    let anchors: Vec<Vec<u32>> = vec![(0..50).collect(), (0..3).collect(), Vec::new()];
    if let Ok(plan) = plan_epoch(&anchors, &spec, 1) {
        assert_eq!(plan.samples.len(), 53);
        let _ = shard_batches(plan.samples.len(), spec.batch_size, 0, 2, spec.drop_last);
    }
});
