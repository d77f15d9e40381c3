#![no_main]
//! Arbitrary bytes as an MCAP file never panic, hang or over-allocate the reader (record
//! framing, chunk headers and decompression, and the records' decoding by channel).
use libfuzzer_sys::fuzz_target;
use touchline_ingest::Limits;
use touchline_ingest::mcap_file::{McapEvent, read_mcap_from};

fuzz_target!(|data: &[u8]| {
    let limits = Limits {
        max_record_bytes: 1 << 20,
        ..Limits::default()
    };
    let reader = std::io::BufReader::new(std::io::Cursor::new(data));
    let _ = read_mcap_from(
        std::path::Path::new("fuzz.mcap"),
        reader,
        data.len() as u64,
        &limits,
        |event| {
            if let McapEvent::Message { channel, data, .. } = event {
                let _ = channel.decode(data);
            }
            Ok(())
        },
    );
});
