//! Hostile input: one regression test per way a recording was found to hang, abort, skip or
//! duplicate (the table of the hostile-input issue). Each asserts the error variant and what
//! its message names, and that the store did not change. Inputs that once hung run under a
//! timeout on their own thread.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    clippy::field_reassign_with_default
)] // tests may fail loudly

use std::path::{Path, PathBuf};
use std::time::Duration;

use touchline_ingest::{IngestConfig, IngestError, IngestReport, NoProgress, blosc, ingest_path};
use touchline_store::{FrameIndex, Store, StoreError, StreamName, TableName};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// Ingests `path` into a fresh store at `store_dir` on its own thread, failing the test if it
/// takes longer than `limit` (the hangs this file guards against never return).
fn ingest_within(
    store_dir: &Path,
    path: &Path,
    config: IngestConfig,
    limit: Duration,
) -> Result<IngestReport, IngestError> {
    let (tx, rx) = std::sync::mpsc::channel();
    let (store_dir, owned) = (store_dir.to_owned(), path.to_owned());
    std::thread::spawn(move || {
        let path = owned;
        let outcome = touchline_testkit::runtime(2).block_on(async {
            let store = Store::builder(&store_dir).init_if_missing().open().await.unwrap();
            ingest_path(&store, &path, None, &config, &NoProgress).await
        });
        let _ = tx.send(outcome);
    });
    rx.recv_timeout(limit)
        .unwrap_or_else(|_| panic!("ingest of {} did not return within {limit:?}", path.display()))
}

/// Ingest must fail, and leave the store at version 0 with nothing in it.
fn refused(path: &Path) -> IngestError {
    refused_with(path, IngestConfig::default())
}

fn refused_with(path: &Path, config: IngestConfig) -> IngestError {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let err = ingest_within(&store_dir, path, config, Duration::from_secs(120)).unwrap_err();
    touchline_testkit::runtime(2).block_on(async {
        let store = Store::builder(&store_dir).open().await.unwrap();
        assert_eq!(store.latest_version().await.unwrap(), 0, "nothing committed: {err}");
        assert!(store.verify(None).await.unwrap().ok());
    });
    err
}

/// The chunk record of an MCAP file: the offset of its `uncompressed_size` field.
fn first_chunk_uncompressed_size_at(bytes: &[u8]) -> usize {
    let mut at = 8;
    while at < bytes.len() {
        let opcode = bytes[at];
        let length = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if opcode == 0x06 {
            return at + 9 + 16;
        }
        at += 9 + length;
    }
    panic!("no chunk record");
}

fn mcap_with_uncompressed_size(dir: &Path, name: &str, change: impl Fn(u64) -> u64) -> PathBuf {
    let mut bytes = std::fs::read(fixtures().join("vr_teleop/clean/vr_demo_0.mcap")).unwrap();
    let at = first_chunk_uncompressed_size_at(&bytes);
    let size = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
    bytes[at..at + 8].copy_from_slice(&change(size).to_le_bytes());
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn an_mcap_chunk_whose_uncompressed_size_is_off_is_refused_not_looped_on() {
    let dir = tempfile::tempdir().unwrap();
    let off_by_one = mcap_with_uncompressed_size(dir.path(), "off_by_one.mcap", |s| s + 1);
    let err = refused(&off_by_one);
    assert!(matches!(err, IngestError::Mcap { .. }), "{err}");
    let message = err.to_string();
    assert!(message.contains("off_by_one.mcap"), "{message}");
    assert!(
        message.contains("uncompressed_size") && message.contains("the data holds"),
        "{message}"
    );

    let huge = mcap_with_uncompressed_size(dir.path(), "huge.mcap", |_| 1 << 50);
    let err = refused(&huge);
    assert!(
        matches!(err, IngestError::TooLarge { declared, .. } if declared == 1 << 50),
        "{err}"
    );
    assert!(err.to_string().contains("ingest.limits.max_record_bytes"), "{err}");
}

fn mkfifo(path: &Path) {
    let status = std::process::Command::new("mkfifo").arg(path).status().unwrap();
    assert!(status.success());
}

#[test]
fn fifos_are_refused_at_the_top_and_inside_a_dataset_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    // meta/info.json is a FIFO.
    let dataset = dir.path().join("fifo_info");
    copy_dir(&fixtures().join("lerobot_real"), &dataset);
    std::fs::remove_file(dataset.join("meta/info.json")).unwrap();
    mkfifo(&dataset.join("meta/info.json"));
    let err = refused(&dataset);
    assert!(matches!(err, IngestError::NotRegularFile { kind: "FIFO", .. }), "{err}");
    assert!(
        err.to_string()
            .contains("meta/info.json: is a FIFO, not a regular file"),
        "{err}"
    );

    // A data file inside the dataset is a FIFO.
    let dataset = dir.path().join("fifo_data");
    copy_dir(&fixtures().join("lerobot_real"), &dataset);
    mkfifo(&dataset.join("data/chunk-000/file-001.parquet"));
    let err = refused(&dataset);
    assert!(matches!(err, IngestError::NotRegularFile { kind: "FIFO", .. }), "{err}");
    assert!(err.to_string().contains("file-001.parquet"), "{err}");

    // The .mcap given is a FIFO (was: "Not a directory (os error 20)").
    let bag = dir.path().join("bag.mcap");
    mkfifo(&bag);
    let err = refused(&bag);
    assert!(matches!(err, IngestError::NotRegularFile { kind: "FIFO", .. }), "{err}");
    assert!(err.to_string().contains("bag.mcap: is a FIFO"), "{err}");
}

fn replay_buffer_with(dir: &Path, name: &str, edit: impl Fn(&Path)) -> PathBuf {
    let buffer = dir.join(name);
    copy_dir(&fixtures().join("slam_umi/dataset.zarr"), &buffer);
    std::fs::write(buffer.join(".zgroup"), r#"{"zarr_format": 2}"#).unwrap();
    edit(&buffer);
    buffer
}

fn set_zarray_field(array: &Path, field: &str, value: serde_json::Value) {
    let path = array.join(".zarray");
    let mut json: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    json[field] = value;
    std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
}

#[test]
fn zarr_shapes_past_the_limits_are_refused_before_anything_is_allocated() {
    let dir = tempfile::tempdir().unwrap();
    // 1e15 rows of 3 in chunks of 8: 1.25e14 chunks (was: "memory allocation failed", abort).
    let buffer = replay_buffer_with(dir.path(), "rows_1e15.zarr", |b| {
        set_zarray_field(
            &b.join("data/robot0_eef_pos"),
            "shape",
            serde_json::json!([1_000_000_000_000_000u64, 3]),
        );
    });
    let err = refused(&buffer);
    assert!(matches!(err, IngestError::TooLarge { .. }), "{err}");
    assert!(
        err.to_string().contains("robot0_eef_pos") && err.to_string().contains("ingest.limits.max_chunks"),
        "{err}"
    );

    // 2^62 rows in chunks of 2 (was: "capacity overflow", panic).
    let buffer = replay_buffer_with(dir.path(), "rows_2e62.zarr", |b| {
        let array = b.join("meta/episode_ends");
        set_zarray_field(&array, "shape", serde_json::json!([1u64 << 62]));
        set_zarray_field(&array, "chunks", serde_json::json!([2]));
    });
    let err = refused(&buffer);
    assert!(matches!(err, IngestError::TooLarge { .. }), "{err}");
    assert!(err.to_string().contains("episode_ends"), "{err}");

    // A shape written as a float is not silently dropped to an empty shape.
    let buffer = replay_buffer_with(dir.path(), "float_shape.zarr", |b| {
        set_zarray_field(&b.join("data/robot0_eef_pos"), "shape", serde_json::json!([1e15, 3]));
    });
    let err = refused(&buffer);
    assert!(
        matches!(err, IngestError::Field { ref field, .. } if field == "shape"),
        "{err}"
    );
    assert!(
        err.to_string().contains("1e15") || err.to_string().contains("1000000000000000.0"),
        "{err}"
    );
}

#[test]
fn episode_ends_are_reported_as_written() {
    let dir = tempfile::tempdir().unwrap();
    let buffer = replay_buffer_with(dir.path(), "negative_ends.zarr", |b| {
        let ends: Vec<u8> = [-5i64, 21].iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(b.join("meta/episode_ends/0"), ends).unwrap();
    });
    let err = refused(&buffer);
    assert!(
        matches!(err, IngestError::Field { ref field, .. } if field == "meta/episode_ends"),
        "{err}"
    );
    assert!(err.to_string().contains("got [-5.0, 21.0]"), "{err}");
}

#[test]
fn a_zip_bomb_is_refused_from_its_headers() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let bomb = dir.path().join("bomb.zarr.zip");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&bomb).unwrap());
    let deflated = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    zip.start_file(".zgroup", deflated).unwrap();
    zip.write_all(br#"{"zarr_format": 2}"#).unwrap();
    zip.start_file("data/robot0_eef_pos/0.0", deflated).unwrap();
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..24 {
        zip.write_all(&zeros).unwrap();
    }
    zip.finish().unwrap();
    assert!(std::fs::metadata(&bomb).unwrap().len() < 200_000);
    let err = refused(&bomb);
    assert!(
        matches!(err, IngestError::TooLarge { declared, .. } if declared == 24 << 20),
        "{err}"
    );
    let message = err.to_string();
    assert!(
        message.contains("data/robot0_eef_pos/0.0") && message.contains("max_compression_ratio"),
        "{message}"
    );
}

#[test]
fn garbage_positions_from_an_uncompressed_blosc_chunk_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let buffer = replay_buffer_with(dir.path(), "garbage.zarr", |b| {
        let values: Vec<u8> = std::iter::repeat_n(1e24f32, 8 * 3).flat_map(f32::to_le_bytes).collect();
        std::fs::write(b.join("data/robot0_eef_pos/0.0"), blosc::store_uncompressed(&values, 4)).unwrap();
    });
    let err = refused(&buffer);
    assert!(
        matches!(err, IngestError::Implausible { ref field, .. } if field == "position"),
        "{err}"
    );
    let message = err.to_string();
    assert!(
        message.contains("frame 0 arm 0") && message.contains("1.0000e24") && message.contains("workspace_radius_m"),
        "{message}"
    );
}

fn info_with_fps(dir: &Path, name: &str, fps: serde_json::Value) -> PathBuf {
    let dataset = dir.join(name);
    copy_dir(&fixtures().join("lerobot_real"), &dataset);
    let path = dataset.join("meta/info.json");
    let mut info: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    info["fps"] = fps;
    std::fs::write(&path, serde_json::to_vec_pretty(&info).unwrap()).unwrap();
    dataset
}

#[test]
fn impossible_frame_rates_are_named_with_their_value() {
    let dir = tempfile::tempdir().unwrap();
    for (fps, shown) in [
        (serde_json::json!(1e308), "got 1e308"),
        (serde_json::json!(-30), "got -30"),
        (serde_json::json!(0), "got 0"),
        (serde_json::json!("thirty"), "got \"thirty\""),
    ] {
        let dataset = info_with_fps(dir.path(), &format!("fps_{shown}"), fps);
        let err = refused(&dataset);
        assert!(
            matches!(err, IngestError::Field { ref field, .. } if field == "fps"),
            "{err}"
        );
        assert!(err.to_string().contains(shown), "{shown}: {err}");
        assert!(err.to_string().contains("info.json"), "{err}");
    }
    // A rate that disagrees with the recorded timestamps (60 fps claimed, 30 recorded).
    let dataset = info_with_fps(dir.path(), "fps_60", serde_json::json!(60));
    let err = refused(&dataset);
    assert!(
        matches!(err, IngestError::Implausible { ref field, .. } if field == "timestamps"),
        "{err}"
    );
    assert!(
        err.to_string().contains("the frame rate and the timestamps disagree"),
        "{err}"
    );
}

/// The Hugging Face cache layout: `snapshots/<rev>/…` are symlinks into `blobs/`.
fn link_farm(dir: &Path) -> PathBuf {
    let source = fixtures().join("lerobot_real");
    let blobs = dir.join("blobs");
    let snapshot = dir.join("snapshots/main");
    std::fs::create_dir_all(&blobs).unwrap();
    let mut pending = vec![source.clone()];
    let mut k = 0;
    while let Some(current) = pending.pop() {
        for entry in std::fs::read_dir(&current).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                pending.push(path);
                continue;
            }
            let blob = blobs.join(format!("blob{k}"));
            k += 1;
            std::fs::copy(&path, &blob).unwrap();
            let link = snapshot.join(path.strip_prefix(&source).unwrap());
            std::fs::create_dir_all(link.parent().unwrap()).unwrap();
            std::os::unix::fs::symlink(&blob, &link).unwrap();
        }
    }
    snapshot
}

#[test]
fn a_dataset_of_symlinks_ingests_and_is_identified_by_the_content_behind_the_links() {
    let dir = tempfile::tempdir().unwrap();
    let snapshot = link_farm(dir.path());
    let store_dir = dir.path().join("store");
    let limit = Duration::from_secs(300);
    let linked = ingest_within(&store_dir, &snapshot, IngestConfig::default(), limit).unwrap();
    assert!(!linked.already_present);
    assert!(!linked.episodes.is_empty());

    // The same files as plain copies are the same source.
    let copy = dir.path().join("copy");
    copy_dir(&fixtures().join("lerobot_real"), &copy);
    let copied = ingest_within(&store_dir, &copy, IngestConfig::default(), limit).unwrap();
    assert!(copied.already_present, "same layout, same bytes");
    assert_eq!(copied.sha256, linked.sha256);

    // Change the data behind one link: a new source.
    let data_link = snapshot.join("data/chunk-000/file-000.parquet");
    let blob = std::fs::read_link(&data_link).unwrap();
    let mut bytes = std::fs::read(&blob).unwrap();
    bytes.extend_from_slice(b"trailing");
    std::fs::remove_file(&blob).unwrap();
    std::fs::write(&blob, bytes).unwrap();
    let changed = ingest_within(&store_dir, &snapshot, IngestConfig::default(), limit);
    match changed {
        Ok(report) => assert!(!report.already_present, "the content changed"),
        Err(err) => assert!(err.to_string().contains("file-000.parquet"), "{err}"),
    }
}

#[test]
fn the_same_bag_under_another_name_is_one_source_and_its_summary_has_its_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let first = dir.path().join("take_1.mcap");
    let second = dir.path().join("renamed.mcap");
    std::fs::copy(fixtures().join("vr_teleop/clean/vr_demo_0.mcap"), &first).unwrap();
    std::fs::copy(&first, &second).unwrap();
    let store_dir = dir.path().join("store");
    let limit = Duration::from_secs(120);
    let once = ingest_within(&store_dir, &first, IngestConfig::default(), limit).unwrap();
    let again = ingest_within(&store_dir, &second, IngestConfig::default(), limit).unwrap();
    assert!(!once.already_present);
    assert!(again.already_present, "identity is content, not the file name");
    assert_eq!(again.version, once.version);
    // The summary of an already-ingested source shows what the store holds (was `0 0 -0.0s`).
    assert_eq!(again.episodes.len(), once.episodes.len());
    assert_eq!(again.frames(), once.frames());
    assert!(again.frames() > 0);
    assert!((again.duration_s() - once.duration_s()).abs() < 1e-9);
}

/// Ingests lerobot_real and returns the store and the relative path of one data file of `table`.
fn ingested(dir: &Path, table: &TableName) -> (Store, PathBuf, String) {
    let store_dir = dir.join("store");
    ingest_within(
        &store_dir,
        &fixtures().join("lerobot_real"),
        IngestConfig::default(),
        Duration::from_secs(300),
    )
    .unwrap();
    let store = touchline_testkit::local_store(&store_dir);
    let manifest = touchline_testkit::runtime(2).block_on(store.manifest(1)).unwrap();
    let file = manifest.tables[table].files[0].path.clone();
    (store, store_dir, file)
}

/// Flips one byte three quarters into the largest column chunk of the file's first row group.
fn flip_inside_the_largest_column(path: &Path) {
    use parquet::file::reader::FileReader;
    let reader =
        parquet::file::serialized_reader::SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let group = reader.metadata().row_group(0);
    let column = (0..group.num_columns())
        .map(|i| group.column(i))
        .max_by_key(|c| c.compressed_size())
        .unwrap();
    let start = column.dictionary_page_offset().unwrap_or(column.data_page_offset());
    let at = (start + column.compressed_size() * 3 / 4) as usize;
    let mut bytes = std::fs::read(path).unwrap();
    bytes[at] ^= 0x20;
    std::fs::write(path, bytes).unwrap();
}

fn assert_names_the_file(err: &StoreError, file: &str) {
    assert!(
        matches!(err, StoreError::RowChecksum { .. } | StoreError::CorruptDataFile { .. }),
        "{err:?}"
    );
    assert!(err.to_string().starts_with(file), "{err}");
}

#[test]
fn a_flipped_byte_in_a_media_or_frames_file_fails_the_read_that_would_serve_it() {
    let dir = tempfile::tempdir().unwrap();
    let stream = StreamName::new("wrist_cam").unwrap();
    for (name, table) in [
        ("media", TableName::Media(stream.clone())),
        ("frames", TableName::Frames),
    ] {
        let (store, store_dir, file) = ingested(&dir.path().join(name), &table);
        flip_inside_the_largest_column(&store_dir.join(&file));
        let err = touchline_testkit::runtime(2)
            .block_on(async {
                let snapshot = store.snapshot(None).await?;
                let episodes = snapshot.episodes().await?;
                let requests: Vec<_> = episodes
                    .iter()
                    .flat_map(|e| (0..e.frame_count).map(|k| (e.id.clone(), FrameIndex(k))))
                    .collect();
                snapshot.take(&requests, std::slice::from_ref(&stream)).await
            })
            .unwrap_err();
        assert_names_the_file(&err, &file);
        // verify finds it too.
        let report = touchline_testkit::runtime(2).block_on(store.verify(None)).unwrap();
        assert!(
            report.problems.iter().any(|p| p.contains(&file)),
            "{:?}",
            report.problems
        );
    }
}

#[test]
fn verify_catches_an_edited_episode_span_and_a_missing_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let (store, store_dir, file) = ingested(dir.path(), &TableName::Frames);
    let manifest_path = store_dir.join(touchline_store::manifest_path(1));
    let text = std::fs::read_to_string(&manifest_path).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let spans = &mut json["tables"]["frames"]["files"][0]["episodes"][0]["rows"];
    let rows = spans.as_u64().unwrap();
    *spans = serde_json::json!(rows - 1);
    std::fs::write(&manifest_path, serde_json::to_vec(&json).unwrap()).unwrap();
    let report = touchline_testkit::runtime(2).block_on(store.verify(None)).unwrap();
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.contains(&file) && p.contains("episode spans")),
        "{:?}",
        report.problems
    );

    std::fs::remove_file(store_dir.join(touchline_store::manifest_path(0))).unwrap();
    let report = touchline_testkit::runtime(2).block_on(store.verify(None)).unwrap();
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.starts_with("version 0: its manifest") && p.contains("missing")),
        "{:?}",
        report.problems
    );
}

#[test]
fn fuzz_finds_stay_refused() {
    // A string length of 4 GB inside a 10 KB file (was: out of memory in mcap's parse_record).
    let path = fixtures().join("fuzz/mcap_string_length_4gb.mcap");
    let err =
        touchline_ingest::mcap_file::read_mcap(&path, &touchline_ingest::Limits::default(), |_| Ok(())).unwrap_err();
    assert!(matches!(err, IngestError::Mcap { .. }), "{err}");
    assert!(err.to_string().contains("needs 4059164935 bytes"), "{err}");
}
