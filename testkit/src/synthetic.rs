//! Synthetic episodes: every table's rows of a recording-shaped episode, deterministic in
//! its name and seed, and staged into a transaction the way ingest writes them.

use touchline_store::{
    ArmState, CollectionSystem, EpisodeId, EpisodeRecord, FORCE_FIELD_LEN, ForceField, FrameIndex, FrameRecord,
    MediaRecord, Result, RgbImage, SourceRecord, StreamName, TableName, TrackingState, Transaction, episodes_to_batch,
    frames_to_batch, media_to_batch,
};

/// What a synthetic episode holds.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    /// Frames.
    pub frames: u32,
    /// Arms per frame (two also give joint positions and wrenches, as bi_arx5 records).
    pub arms: usize,
    /// Force sensors per frame.
    pub force_sensors: usize,
    /// Media streams.
    pub streams: &'static [&'static str],
    /// Side of the square training images.
    pub image_side: u32,
}

/// A dozen frames of one arm, two force sensors and two small image streams.
pub const SMALL: Shape = Shape {
    frames: 12,
    arms: 1,
    force_sensors: 2,
    streams: &["wrist_cam", "left_tactile"],
    image_side: 8,
};

/// One episode's rows in every table.
#[derive(Debug, Clone)]
pub struct SyntheticEpisode {
    /// Its `episodes` row.
    pub episode: EpisodeRecord,
    /// Its `frames` rows.
    pub frames: Vec<FrameRecord>,
    /// Its `media.<stream>` rows, per stream.
    pub media: Vec<(StreamName, Vec<MediaRecord>)>,
}

/// An episode id (a test's literal, which must be valid).
pub fn id(raw: &str) -> EpisodeId {
    EpisodeId::new(raw).expect("valid test id")
}

/// A deterministic fake sha256 digest of `label`.
pub fn sha_of(label: &str) -> String {
    use std::fmt::Write;
    // Deterministic fake digest: the label's bytes, hex, padded.
    let mut out = String::new();
    for b in label.bytes().chain(std::iter::repeat(0)).take(32) {
        let _ = write!(out, "{b:02x}");
    }
    out
}

/// The `episodes` row of a valid, successful one-arm episode `name` of `frames` frames at
/// 30 fps from `system`, with no media streams, sensors or metrics: a test changes the fields
/// it is about (`EpisodeRecord { media_streams: ..., ..episode_record(..) }`).
pub fn episode_record(name: &str, system: CollectionSystem, frames: u32) -> EpisodeRecord {
    EpisodeRecord {
        id: id(name),
        system,
        task: "wipe".into(),
        operator: None,
        source_sha256: sha_of(name),
        source_name: format!("{name}.bin"),
        fps: 30.0,
        frame_count: frames,
        duration_s: f64::from(frames) / 30.0,
        arms: 1,
        valid: true,
        invalid_reason: None,
        success: Some(true),
        joint_names: Vec::new(),
        force_sensors: Vec::new(),
        media_streams: Vec::new(),
        quality: None,
        joint_quality: None,
        robot_type: None,
        recorded_state_names: None,
        recorded_action_names: None,
        tags: Vec::new(),
    }
}

/// A force field whose values cycle from `offset`.
fn force_field(offset: u32) -> ForceField {
    ForceField::new(
        (0..FORCE_FIELD_LEN)
            .map(|i| ((i as u32 + offset) % 97) as f32 * 0.01)
            .collect(),
    )
    .expect("valid force field")
}

/// The episode `name` of `shape`; `seed` varies its values and collection system.
pub fn synthetic(name: &str, shape: &Shape, seed: u32) -> SyntheticEpisode {
    let episode_id = id(name);
    let frames: Vec<FrameRecord> = (0..shape.frames)
        .map(|k| {
            let t = f64::from(k) / 30.0;
            let arms = (0..shape.arms)
                .map(|a| {
                    let angle = 0.01 * f64::from(k + seed) + a as f64;
                    ArmState::from_parts(
                        [
                            0.3 + 0.001 * f64::from(k),
                            0.1 * a as f64,
                            0.2 + 0.0001 * f64::from(seed),
                        ],
                        [0.0, 0.0, (angle / 2.0).sin(), (angle / 2.0).cos()],
                        0.04 + 0.0001 * k as f32,
                        if k % 5 == 4 {
                            TrackingState::Lost
                        } else {
                            TrackingState::Ok
                        },
                    )
                    .expect("valid pose")
                })
                .collect();
            FrameRecord {
                episode: episode_id.clone(),
                index: FrameIndex(k),
                timestamp_s: t,
                arms,
                joint_positions: (shape.arms == 2).then(|| vec![0.1 * k as f32; 12]),
                force_fields: (0..shape.force_sensors)
                    .map(|s| force_field(k + seed + s as u32))
                    .collect(),
                wrench: if shape.arms == 2 {
                    vec![[0.5, -0.5, 9.81, 0.0, 0.01, 0.0]; 2]
                } else {
                    vec![]
                },
                recorded_state: None,
                recorded_action: None,
            }
        })
        .collect();
    let side = shape.image_side;
    let media = shape
        .streams
        .iter()
        .map(|stream| {
            let rows = (0..shape.frames)
                .map(|k| MediaRecord {
                    episode: episode_id.clone(),
                    index: FrameIndex(k),
                    timestamp_s: f64::from(k) / 30.0,
                    encoding: None,
                    original: None,
                    source_height: 480,
                    source_width: 640,
                    image: RgbImage::new(
                        side,
                        side,
                        (0..side * side * 3).map(|i| ((i + k * 7 + seed) % 251) as u8).collect(),
                    )
                    .expect("valid image"),
                })
                .collect();
            (StreamName::new(*stream).expect("valid stream"), rows)
        })
        .collect();
    let episode = EpisodeRecord {
        id: episode_id,
        system: CollectionSystem::KNOWN[seed as usize % 3],
        task: "lock opening".into(),
        operator: Some("tester".into()),
        source_sha256: sha_of(name),
        source_name: format!("{name}.bin"),
        fps: 30.0,
        frame_count: shape.frames,
        duration_s: f64::from(shape.frames) / 30.0,
        arms: shape.arms as u8,
        valid: true,
        invalid_reason: None,
        success: Some(true),
        joint_names: Vec::new(),
        force_sensors: (0..shape.force_sensors).map(|s| format!("sensor{s}")).collect(),
        media_streams: shape
            .streams
            .iter()
            .map(|s| StreamName::new(*s).expect("valid"))
            .collect(),
        quality: None,
        joint_quality: None,
        robot_type: None,
        recorded_state_names: None,
        recorded_action_names: None,
        tags: Vec::new(),
    };
    SyntheticEpisode { episode, frames, media }
}

/// Stages episodes (all tables) in a transaction, one data file per table.
pub async fn stage(txn: &mut Transaction, episodes: &[SyntheticEpisode]) -> Result<()> {
    let records: Vec<EpisodeRecord> = episodes.iter().map(|e| e.episode.clone()).collect();
    txn.write_table(TableName::Episodes, &[episodes_to_batch(&records)?])
        .await?;
    let mut frames = txn.table_writer(TableName::Frames)?;
    for e in episodes {
        frames.write(&frames_to_batch(&e.frames)?)?;
    }
    txn.finish_file(frames).await?;
    let mut streams: std::collections::BTreeMap<StreamName, Vec<&MediaRecord>> = Default::default();
    for e in episodes {
        for (stream, rows) in &e.media {
            streams.entry(stream.clone()).or_default().extend(rows.iter());
        }
    }
    for (stream, rows) in streams {
        let rows: Vec<MediaRecord> = rows.into_iter().cloned().collect();
        txn.write_table(TableName::Media(stream), &[media_to_batch(&rows)?])
            .await?;
    }
    for e in episodes {
        txn.record_source(SourceRecord {
            sha256: e.episode.source_sha256.clone(),
            name: e.episode.source_name.clone(),
            system: e.episode.system,
            episodes: vec![e.episode.id.clone()],
            added_in: 0,
            bytes: None,
            upload: None,
        });
    }
    Ok(())
}
