#![no_main]
//! Arbitrary bytes never panic the Blosc decoder.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = touchline_ingest::blosc::decompress(data);
});
