//! Episode selections (`--where`): any text parses or fails with a position inside it, and
//! whatever parses reads back from its canonical text as the same tree.
#![no_main]

use libfuzzer_sys::fuzz_target;
use touchline_store::{EpisodeQuery, StoreError};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match EpisodeQuery::parse(text) {
        Ok(query) => {
            let canonical = query.expr().to_string();
            let again = EpisodeQuery::parse(&canonical).expect("the canonical text parses");
            assert_eq!(again.expr(), query.expr());
        }
        Err(StoreError::Query { position, .. }) => assert!((1..=text.chars().count() + 1).contains(&position)),
        Err(other) => panic!("not a query error: {other}"),
    }
});
