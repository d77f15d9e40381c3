#![no_main]
//! Arbitrary bytes never panic the Blosc decoder.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // As zarr calls it: the chunk's size is known (here up to 1 MiB).
    if let Ok(out) = touchline_ingest::blosc::decompress_limited(data, 1 << 20) {
        assert!(out.len() <= 1 << 20);
    }
});
