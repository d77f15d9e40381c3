#![no_main]
//! Arbitrary bytes as a `.zarr.zip` never panic the archive reader, and no entry it reads is
//! larger than the limit it was given, whatever the headers claim.
use libfuzzer_sys::fuzz_target;
use std::io::Write;
use touchline_ingest::Limits;
use touchline_ingest::zarr::ZarrStore;

fuzz_target!(|data: &[u8]| {
    let Ok(mut file) = tempfile::NamedTempFile::new() else {
        return;
    };
    if file.write_all(data).is_err() {
        return;
    }
    let limits = Limits {
        max_record_bytes: 1 << 20,
        ..Limits::default()
    };
    let Ok(mut store) = ZarrStore::open(file.path(), &limits) else {
        return;
    };
    for group in ["data", "meta"] {
        for name in store.arrays(group).unwrap_or_default() {
            let key = format!("{group}/{name}/.zarray");
            if let Ok(Some(bytes)) = store.get(&key) {
                assert!(bytes.len() as u64 <= limits.max_record_bytes);
            }
        }
    }
});
