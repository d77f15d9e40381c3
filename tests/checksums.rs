//! Every read path checks what it serves against the checksums stored with it: a byte changed
//! inside a media file's pixel page fails the pair batch that would serve it (a projection of
//! the media table, as `touchline pairs` and `/v1/batches` read it) with the store's typed
//! error, naming the file, table, column, episode and frame.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use std::path::Path;

use touchline_store::arrow::array::AsArray;
use touchline_store::arrow::datatypes::{UInt8Type, UInt32Type};
use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FrameIndex, FrameRecord, MediaRecord, RgbImage, Store,
    StoreError, StreamName, TableName, TrackingState, episodes_to_batch, frames_to_batch, media_to_batch,
};
use touchline_transforms::{PairSampler, PairSpec, TransformError};

const FRAMES: u32 = 40;
const SIDE: u32 = 32;

fn episode(id: &EpisodeId, stream: &StreamName) -> EpisodeRecord {
    EpisodeRecord {
        media_streams: vec![stream.clone()],
        ..touchline_testkit::episode_record(id.as_str(), CollectionSystem::TacUmi, FRAMES)
    }
}

fn frame_rows(id: &EpisodeId) -> Vec<FrameRecord> {
    (0..FRAMES)
        .map(|k| {
            let half = 0.005 * f64::from(k);
            let position = [0.3 + 0.001 * f64::from(k), 0.0, 0.2];
            let rotation = [0.0, 0.0, half.sin(), half.cos()];
            let arm = ArmState::from_parts(position, rotation, 0.04, TrackingState::Ok).unwrap();
            FrameRecord {
                episode: id.clone(),
                index: FrameIndex(k),
                timestamp_s: f64::from(k) / 30.0,
                arms: vec![arm],
                joint_positions: None,
                force_fields: Vec::new(),
                wrench: Vec::new(),
                recorded_state: None,
                recorded_action: None,
            }
        })
        .collect()
}

fn media_rows(id: &EpisodeId) -> Vec<MediaRecord> {
    (0..FRAMES)
        .map(|k| MediaRecord {
            episode: id.clone(),
            index: FrameIndex(k),
            timestamp_s: f64::from(k) / 30.0,
            encoding: None,
            original: None,
            source_height: 480,
            source_width: 640,
            image: RgbImage::new(
                SIDE,
                SIDE,
                touchline_testkit::noise(u64::from(k) + 1, (SIDE * SIDE * 3) as usize),
            )
            .unwrap(),
        })
        .collect()
}

/// Flips one bit inside `value`'s bytes in the file at `local`.
fn flip_inside(local: &Path, value: &[u8]) {
    let mut bytes = std::fs::read(local).unwrap();
    let needle = &value[value.len() / 2..value.len() / 2 + 32];
    assert_eq!(
        bytes.windows(needle.len()).filter(|w| *w == needle).count(),
        1,
        "the value's bytes once in {}",
        local.display()
    );
    let at = bytes.windows(needle.len()).position(|w| w == needle).unwrap();
    bytes[at + 5] ^= 0x10;
    std::fs::write(local, bytes).unwrap();
}

#[test]
fn a_changed_pixel_byte_fails_the_pair_batch_that_would_serve_it() {
    let dir = tempfile::tempdir().unwrap();
    let runtime = touchline_testkit::current_thread_runtime();
    runtime.block_on(async {
        let store = Store::builder(dir.path()).init_if_missing().open().await.unwrap();
        let id = EpisodeId::new("ep-0").unwrap();
        let stream = StreamName::new("wrist_cam").unwrap();
        let media = media_rows(&id);
        let mut txn = store.begin().await.unwrap();
        let episodes = episodes_to_batch(&[episode(&id, &stream)]).unwrap();
        txn.write_table(TableName::Episodes, &[episodes]).await.unwrap();
        txn.write_table(TableName::Frames, &[frames_to_batch(&frame_rows(&id)).unwrap()])
            .await
            .unwrap();
        txn.write_table(TableName::Media(stream.clone()), &[media_to_batch(&media).unwrap()])
            .await
            .unwrap();
        txn.commit("one episode").await.unwrap();

        let snapshot = store.snapshot(None).await.unwrap();
        let spec = PairSpec {
            image_side: Some(SIDE),
            ..PairSpec::default()
        };
        let sampler = PairSampler::new(snapshot.clone(), spec).await.unwrap();
        let plan = sampler.plan(0).unwrap();
        let batches = sampler.shard(&plan, 0, 1).unwrap();
        // Unchanged, every frame's pixels are served as stored, once an epoch.
        let mut served = 0;
        for range in &batches {
            let batch = sampler.batch(&plan, range.clone()).await.unwrap();
            let frame = batch
                .column_by_name("frame_index")
                .unwrap()
                .as_primitive::<UInt32Type>();
            let images = batch
                .column_by_name("observation.images.wrist_cam")
                .unwrap()
                .as_fixed_size_list();
            for row in 0..batch.num_rows() {
                let image = images.value(row);
                let pixels = image.as_primitive::<UInt8Type>().values();
                assert_eq!(&pixels[..], media[frame.value(row) as usize].image.pixels());
                served += 1;
            }
        }
        assert_eq!(served, FRAMES as usize);

        let table = TableName::Media(stream.clone());
        let file = snapshot.manifest().tables[&table].files[0].path.clone();
        flip_inside(&dir.path().join(&file), media[17].image.pixels());
        let mut failed = None;
        for range in &batches {
            if let Err(e) = sampler.batch(&plan, range.clone()).await {
                failed = Some(e);
                break;
            }
        }
        let error = match failed {
            Some(TransformError::Store(error)) => error,
            other => panic!("expected the store's error, got {other:?}"),
        };
        match *error {
            StoreError::ValueChecksum {
                path,
                table,
                column,
                row,
                expected,
                got,
            } => {
                assert_eq!(
                    (path.as_str(), table.as_str(), column.as_str()),
                    (file.as_str(), "media.wrist_cam", "pixels")
                );
                assert!(row.starts_with("episode ep-0 frame 17 "), "{row}");
                assert_ne!(expected, got);
            }
            other => panic!("expected a value checksum error, got {other:?}"),
        }
    });
}
