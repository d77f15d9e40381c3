//! The CDR decoder against the reference decoder (mcap-ros2-support) on real rosbag2 files.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value as Json;
use sha2::{Digest, Sha256};
use touchline_ingest::Limits;
use touchline_ingest::mcap_file::{Decoder, McapEvent, read_mcap};
use touchline_ingest::ros2::Value;

fn shared_mcap() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/third_party/mcap")
}

fn to_json(value: &Value) -> Json {
    match value {
        Value::Bool(b) => Json::Bool(*b),
        Value::Int(i) => Json::from(*i),
        Value::UInt(u) => Json::from(*u),
        Value::Float(f) if f.is_nan() => Json::from("NaN"),
        Value::Float(f) if f.is_infinite() => Json::from(if *f > 0.0 { "inf" } else { "-inf" }),
        Value::Float(f) => Json::from(*f),
        Value::String(s) => Json::from(s.clone()),
        Value::Bytes(b) => serde_json::json!({"bytes_len": b.len(), "bytes_sha256": hex::encode(Sha256::digest(b))}),
        Value::Array(items) => Json::Array(items.iter().map(to_json).collect()),
        Value::Struct(fields) => Json::Object(fields.iter().map(|(k, v)| (k.clone(), to_json(v))).collect()),
    }
}

/// Equality where the reference's integer lists may stand for our byte arrays.
fn same(ours: &Json, reference: &Json, at: &str) -> Result<(), String> {
    match (ours, reference) {
        (Json::Object(o), Json::Array(r)) if o.contains_key("bytes_len") => {
            if o["bytes_len"] == r.len() {
                Ok(())
            } else {
                Err(format!("{at}: byte array length {} vs {}", o["bytes_len"], r.len()))
            }
        }
        (Json::Number(a), Json::Number(b)) => {
            let (a, b) = (a.as_f64().unwrap_or(f64::NAN), b.as_f64().unwrap_or(f64::NAN));
            if a == b {
                Ok(())
            } else {
                Err(format!("{at}: {a} vs {b}"))
            }
        }
        (Json::Object(o), Json::Object(r)) => {
            if o.len() != r.len() {
                return Err(format!(
                    "{at}: fields {:?} vs {:?}",
                    o.keys().collect::<Vec<_>>(),
                    r.keys().collect::<Vec<_>>()
                ));
            }
            for (k, v) in r {
                same(o.get(k).ok_or(format!("{at}.{k} missing"))?, v, &format!("{at}.{k}"))?;
            }
            Ok(())
        }
        (Json::Array(o), Json::Array(r)) => {
            if o.len() != r.len() {
                return Err(format!("{at}: length {} vs {}", o.len(), r.len()));
            }
            o.iter()
                .zip(r)
                .enumerate()
                .try_for_each(|(i, (a, b))| same(a, b, &format!("{at}[{i}]")))
        }
        (a, b) if a == b => Ok(()),
        (a, b) => Err(format!("{at}: {a} vs {b}")),
    }
}

#[test]
fn cdr_decoder_matches_mcap_ros2_support_on_every_real_bag() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ros2_reference");
    let mut compared = 0;
    for entry in std::fs::read_dir(&fixtures).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let reference: Json = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        let bag = shared_mcap().join(reference["source"].as_str().unwrap());
        let mut expected: BTreeMap<(String, u64), Vec<Json>> = BTreeMap::new();
        for m in reference["messages"].as_array().unwrap() {
            expected
                .entry((m["topic"].as_str().unwrap().to_owned(), m["log_time"].as_u64().unwrap()))
                .or_default()
                .push(m["value"].clone());
        }
        let skipped: Vec<String> = reference["skipped"].as_object().unwrap().keys().cloned().collect();
        let mut ours_failed: Vec<String> = Vec::new();
        read_mcap(&bag, &Limits::default(), |event| {
            if let McapEvent::Message {
                channel,
                log_time_ns,
                data,
            } = event
            {
                match channel.decode(data) {
                    Ok(value) => {
                        if let Some(values) = expected.get_mut(&(channel.topic.clone(), log_time_ns)) {
                            let reference = values.remove(0);
                            if let Err(diff) = same(&to_json(&value), &reference, &channel.topic) {
                                panic!("{}: {diff}", bag.display());
                            }
                            compared += 1;
                        } else {
                            assert!(
                                skipped.contains(&channel.topic),
                                "{}: we decoded {} which the reference could not",
                                bag.display(),
                                channel.topic
                            );
                        }
                    }
                    Err(_) => ours_failed.push(channel.topic.clone()),
                }
            }
            Ok(())
        })
        .unwrap();
        for topic in &ours_failed {
            assert!(
                skipped.contains(topic),
                "{}: we failed on {topic}, the reference did not",
                bag.display()
            );
        }
        assert!(
            expected.values().all(Vec::is_empty),
            "{}: not every reference message was seen",
            bag.display()
        );
    }
    assert!(compared > 180, "compared only {compared} messages");
}

#[test]
fn service_event_channels_are_undecodable_not_fatal_and_wrong_encoding_is_named() {
    let mut kinds = BTreeMap::new();
    read_mcap(
        &shared_mcap().join("rosbag2_bag_with_topics_and_service_events/bag_with_topics_and_service_events.mcap"),
        &Limits::default(),
        |event| {
            if let McapEvent::Channel(channel) = event {
                kinds.insert(channel.topic.clone(), matches!(channel.decoder, Decoder::Cdr(_)));
            }
            Ok(())
        },
    )
    .unwrap();
    assert!(kinds["/test_topic1"]);
    assert!(!kinds["/test_service1/_service_event"]);

    let mut decoders = Vec::new();
    read_mcap(
        &shared_mcap().join("rosbag2_wrong_rmw_test/wrong_rmw_test_0.mcap"),
        &Limits::default(),
        |event| {
            if let McapEvent::Channel(channel) = event {
                decoders.push(channel.decoder.clone());
            }
            Ok(())
        },
    )
    .unwrap();
    assert!(
        decoders
            .iter()
            .all(|d| matches!(d, Decoder::UnsupportedEncoding(e) if e == "wrong_format"))
    );
}

#[test]
fn truncated_mcap_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(shared_mcap().join("rosbag2_talker/talker.mcap")).unwrap();
    let truncated = dir.path().join("talker.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = read_mcap(&truncated, &Limits::default(), |_| Ok(())).unwrap_err();
    let message = err.to_string();
    assert!(
        message.contains("talker.mcap") && message.contains("not a valid MCAP file"),
        "{message}"
    );
    std::fs::write(&truncated, b"not an mcap at all").unwrap();
    assert!(read_mcap(&truncated, &Limits::default(), |_| Ok(())).is_err());
}
