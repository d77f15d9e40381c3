#![no_main]
//! Arbitrary `.zarray` bytes never panic the zarr metadata parser, and what it accepts has
//! chunks within the limits it was given.
use libfuzzer_sys::fuzz_target;
use touchline_ingest::Limits;
use touchline_ingest::zarr::ArrayMeta;

fuzz_target!(|data: &[u8]| {
    let limits = Limits::default();
    if let Ok(meta) = ArrayMeta::parse(std::path::Path::new(".zarray"), "data/a", data, &limits) {
        let chunk: u128 = meta.chunks.iter().map(|&c| c as u128).product();
        assert!(chunk * 8 <= u128::from(limits.max_record_bytes));
        let _ = (meta.rows(), meta.row_len());
    }
});
