//! Rerun recordings of episodes: trajectories in the robot base frame per collection system,
//! the gripper pose per frame, tracking loss and jumps drawn apart, the same task of every
//! system overlaid at its start pose, camera and tactile images, force fields as arrows,
//! time series of gripper width, speed, jerk and feasibility, and a blueprint that lays it out.

use std::collections::BTreeMap;
use std::path::Path;

use re_sdk::RecordingStream;
use re_sdk::blueprint::components::{PanelState, PlayState};
use re_sdk::blueprint::{
    BarChartView, Blueprint, BlueprintActivation, BlueprintPanel, ContainerLike, Horizontal, SelectionPanel,
    Spatial2DView, Spatial3DView, TimePanel, TimeSeriesView, Vertical,
};
use re_sdk_types::archetypes::{
    Arrows3D, BarChart, EncodedImage, LineStrips3D, Points3D, Scalars, SeriesLines, Transform3D, TransformAxes3D,
};
use re_sdk_types::components::Color;
use re_sdk_types::datatypes::Quaternion;
use touchline_store::nalgebra::Vector3;
use touchline_store::{
    CollectionSystem, EpisodeRecord, FORCE_FIELD_COLS, FORCE_FIELD_ROWS, MediaRecord, StreamName, TrackingState,
};

use crate::error::{Result, VizError};
use crate::views::EpisodeView;

/// The Rerun application id of touchline's recordings.
pub const APPLICATION_ID: &str = "touchline";
/// The frame-index timeline.
pub const FRAME_TIMELINE: &str = "frame";
/// The episode-time timeline (seconds since the episode's first frame).
pub const TIME_TIMELINE: &str = "time";
/// The timeline of the appendix view: observation offset (frames) around a chosen frame.
pub const OFFSET_TIMELINE: &str = "observation_offset";

/// Spacing of the force-field grid when drawn (m): the Xense pad is about 35 x 20 mm.
const FORCE_GRID_M: f32 = 0.001;
/// Metres of arrow per newton-ish unit of the stored field, so a press reads at 1 mm pitch.
const FORCE_ARROW_SCALE: f32 = 0.002;
/// From one pad's drawing to the next (x, the sensors side by side) and to its strongest
/// contact (y, below it): the pad's extent and a 5 mm gap.
const FORCE_PAD_PITCH_M: [f32; 2] = [
    FORCE_FIELD_COLS as f32 * FORCE_GRID_M + 0.005,
    FORCE_FIELD_ROWS as f32 * FORCE_GRID_M + 0.005,
];
/// The strongest contact's arrows: grey, apart from the live field's default colour.
const STRONGEST_RGB: [u8; 3] = [0x80, 0x80, 0x80];

/// What was written: counts a test or a user can check against the store.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RecordingSummary {
    /// Episodes drawn.
    pub episodes: usize,
    /// Frames with a gripper pose logged.
    pub poses: usize,
    /// Frames drawn as interpolated.
    pub interpolated: usize,
    /// Frames drawn as lost.
    pub lost: usize,
    /// Frames flagged as jumps.
    pub jumps: usize,
    /// Images logged.
    pub images: usize,
    /// Force fields logged.
    pub force_fields: usize,
    /// Feasibility scores logged (time series points).
    pub scores: usize,
    /// Entity paths written, sorted.
    pub entities: Vec<String>,
    /// The views of the blueprint sent with it, where each sits and what it shows.
    pub views: Vec<ViewSpec>,
}

/// An entity-path part from a free-form label (task names have spaces).
pub fn slug(label: &str) -> String {
    let s: String = label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() { "_".into() } else { s }
}

/// The colour each system is drawn in, everywhere (recording and dashboard).
pub fn system_rgb(system: CollectionSystem) -> [u8; 3] {
    match system {
        CollectionSystem::TacUmi => [0x2e, 0x9e, 0x6b],
        CollectionSystem::SlamUmi => [0x34, 0x6f, 0xc4],
        CollectionSystem::VrTeleop => [0x9b, 0x59, 0xb6],
        CollectionSystem::VrTracker => [0xe6, 0x7e, 0x22],
        CollectionSystem::Kinesthetic => [0x8c, 0x56, 0x4b],
        // A lab's own system: a colour from its name, the same on every page and recording.
        CollectionSystem::Lab(name) => {
            let h = name
                .as_str()
                .bytes()
                .fold(2166136261u32, |h, b| (h ^ u32::from(b)).wrapping_mul(16777619));
            [
                0x40 + (h & 0x7f) as u8,
                0x40 + ((h >> 8) & 0x7f) as u8,
                0x40 + ((h >> 16) & 0x7f) as u8,
            ]
        }
    }
}

fn color([r, g, b]: [u8; 3]) -> Color {
    Color::from_rgb(r, g, b)
}

const LOST_RGB: [u8; 3] = [0xd6, 0x27, 0x28];
const INTERPOLATED_RGB: [u8; 3] = [0xff, 0x98, 0x1f];
const JUMP_RGB: [u8; 3] = [0xe3, 0x1a, 0xc8];

/// Where one episode's entities live: `<system>/<task>/<episode>`.
fn episode_root(view: &EpisodeView) -> String {
    record_root(&view.record)
}

pub(crate) fn record_root(record: &EpisodeRecord) -> String {
    format!(
        "{}/{}/{}",
        record.system.as_str(),
        slug(&record.task),
        record.id.as_str()
    )
}

/// Logs `views` into `rec` and sends the default blueprint.
pub fn log_views(rec: &RecordingStream, views: &[EpisodeView]) -> Result<RecordingSummary> {
    let mut logged = Logged::default();
    for view in views {
        log_episode(rec, view, &mut logged.summary, &mut logged.entities)?;
        logged.note(view);
    }
    for view in views {
        log_comparison(rec, view, &mut logged.entities)?;
    }
    finish_views(rec, logged)
}

/// What the views after the episodes need of the episodes logged, kept while the next ones
/// are: the counts and entities, each scored episode's means by offset, and where the first
/// images and force fields are. None of it grows with an episode's frames, so a recording
/// written episode by episode ([`crate::RrdStream`]) holds one episode's frames at a time.
#[derive(Debug, Default)]
pub(crate) struct Logged {
    pub(crate) summary: RecordingSummary,
    pub(crate) entities: Entities,
    offsets: Vec<OffsetMeans>,
    firsts: Firsts,
}

impl Logged {
    /// Keeps what the closing views need of `view`, once it is logged.
    pub(crate) fn note(&mut self, view: &EpisodeView) {
        self.summary.episodes += 1;
        self.offsets.extend(OffsetMeans::of(view));
        self.firsts.note(view);
    }

    /// Keeps where `stream` of the episode at `root` is, once its images are logged apart
    /// from the episode (the first episode with images gets the image views).
    pub(crate) fn note_images(&mut self, root: &str, stream: &StreamName) {
        if let Some((first, streams)) = self.firsts.images.as_mut() {
            if first.as_str() == root && !streams.contains(stream) {
                streams.push(stream.clone());
            }
        } else {
            self.firsts.images = Some((root.to_owned(), vec![stream.clone()]));
        }
    }
}

/// One scored episode's share of the appendix figure over whole episodes
/// ([`log_feasibility_by_offset`]): its system, its offsets and its means by offset.
#[derive(Debug, Clone)]
struct OffsetMeans {
    system: CollectionSystem,
    offsets: Vec<i32>,
    means: Vec<(i32, f64)>,
}

impl OffsetMeans {
    fn of(view: &EpisodeView) -> Option<Self> {
        view.scores.as_ref().map(|scores| OffsetMeans {
            system: view.record.system,
            offsets: scores.offsets.clone(),
            means: scores.mean_by_offset(),
        })
    }
}

/// Where the blueprint's image and force views look: the first episode drawn with images (its
/// root and streams) and the first with force sensors (its root and id).
#[derive(Debug, Clone, Default)]
struct Firsts {
    images: Option<(String, Vec<StreamName>)>,
    force: Option<(String, String)>,
}

impl Firsts {
    fn of(views: &[EpisodeView]) -> Self {
        let mut firsts = Firsts::default();
        for view in views {
            firsts.note(view);
        }
        firsts
    }

    fn note(&mut self, view: &EpisodeView) {
        if self.images.is_none() && !view.media.is_empty() {
            let streams = view.media.iter().map(|(stream, _)| stream.clone()).collect();
            self.images = Some((episode_root(view), streams));
        }
        if self.force.is_none() && !view.record.force_sensors.is_empty() {
            self.force = Some((episode_root(view), view.record.id.as_str().to_owned()));
        }
    }
}

/// After the episodes: the figure over whole episodes, the summary, and the blueprint of its
/// views.
pub(crate) fn finish_views(rec: &RecordingStream, logged: Logged) -> Result<RecordingSummary> {
    let Logged {
        mut summary,
        mut entities,
        offsets,
        firsts,
    } = logged;
    log_feasibility_by_offset(rec, &offsets, &mut entities)?;
    summary.entities = entities.into_iter().collect();
    summary.views = specs(&firsts, &summary.entities);
    blueprint(&summary.views).send(rec, BlueprintActivation::default())?;
    Ok(summary)
}

pub(crate) type Entities = std::collections::BTreeSet<String>;

fn add(entities: &mut Entities, path: String) -> String {
    entities.insert(path.clone());
    path
}

/// The first arm's position per frame, where it has a pose.
fn positions(view: &EpisodeView) -> Vec<Option<Vector3<f64>>> {
    view.frames
        .iter()
        .map(|f| {
            f.arms
                .first()
                .and_then(|a| a.base_from_ee)
                .map(|p| p.translation.vector)
        })
        .collect()
}

fn point(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

pub(crate) fn log_episode(
    rec: &RecordingStream,
    view: &EpisodeView,
    summary: &mut RecordingSummary,
    entities: &mut Entities,
) -> Result<()> {
    let root = episode_root(view);
    log_trajectory(rec, view, &root, summary, entities)?;
    log_series(rec, view, &root, summary, entities)?;
    log_media(rec, view, &root, summary, entities)?;
    rec.reset_time();
    log_feasibility_around(rec, view, &root, entities)?;
    Ok(())
}

/// An episode's path as drawn: strips of tracked frames and the points apart from them.
#[derive(Debug, Default, PartialEq)]
struct PathParts {
    strips: Vec<Vec<[f32; 3]>>,
    interpolated: Vec<[f32; 3]>,
    lost: Vec<[f32; 3]>,
    jumps: Vec<[f32; 3]>,
}

fn path_parts(view: &EpisodeView) -> PathParts {
    let mut parts = PathParts {
        strips: vec![Vec::new()],
        ..Default::default()
    };
    for (frame, &jump) in view.frames.iter().zip(&view.jumps) {
        let Some(arm) = frame.arms.first() else { continue };
        let Some(pose) = arm.base_from_ee else { continue };
        let p = point(&pose.translation.vector);
        match arm.tracking {
            TrackingState::Ok => {
                if let Some(strip) = parts.strips.last_mut() {
                    strip.push(p);
                }
            }
            TrackingState::Interpolated => parts.interpolated.push(p),
            TrackingState::Lost => parts.lost.push(p),
        }
        if arm.tracking != TrackingState::Ok && parts.strips.last().is_some_and(|s| !s.is_empty()) {
            parts.strips.push(Vec::new());
        }
        if jump {
            parts.jumps.push(p);
        }
    }
    parts.strips.retain(|s| s.len() > 1);
    parts
}

/// The path as strips of tracked frames (a lost or interpolated stretch breaks the line and
/// is drawn as its own points, so it never reads as measured motion), the jumps, and the
/// gripper's pose per frame with its axes.
fn log_trajectory(
    rec: &RecordingStream,
    view: &EpisodeView,
    root: &str,
    summary: &mut RecordingSummary,
    entities: &mut Entities,
) -> Result<()> {
    let PathParts {
        strips,
        interpolated,
        lost,
        jumps,
    } = path_parts(view);
    let rgb = system_rgb(view.record.system);
    rec.log_static(
        add(entities, format!("{root}/trajectory/path")),
        &LineStrips3D::new(strips)
            .with_colors([color(rgb)])
            .with_radii([0.0015f32]),
    )?;
    summary.interpolated += interpolated.len();
    summary.lost += lost.len();
    summary.jumps += jumps.len();
    for (name, points, rgb, radius) in [
        ("interpolated", interpolated, INTERPOLATED_RGB, 0.003f32),
        ("lost", lost, LOST_RGB, 0.004),
        ("jumps", jumps, JUMP_RGB, 0.007),
    ] {
        if !points.is_empty() {
            rec.log_static(
                add(entities, format!("{root}/trajectory/{name}")),
                &Points3D::new(points).with_colors([color(rgb)]).with_radii([radius]),
            )?;
        }
    }
    let gripper = add(entities, format!("{root}/trajectory/gripper"));
    rec.log_static(gripper.clone(), &TransformAxes3D::new(0.03))?;
    for frame in &view.frames {
        let Some(pose) = frame.arms.first().and_then(|a| a.base_from_ee) else {
            continue;
        };
        set_frame_time(rec, frame.index.0, frame.timestamp_s);
        let q = pose.rotation.quaternion().coords;
        rec.log(
            gripper.clone(),
            &Transform3D::from_translation_rotation(
                point(&pose.translation.vector),
                Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
            ),
        )?;
        summary.poses += 1;
    }
    Ok(())
}

fn set_frame_time(rec: &RecordingStream, frame: u32, seconds: f64) {
    rec.set_time_sequence(FRAME_TIMELINE, i64::from(frame));
    rec.set_duration_secs(TIME_TIMELINE, seconds);
}

/// Gripper width, speed, jerk (finite differences on the frame clock), the jump and tracking
/// flags, the feasibility score against the frame's own observation, and the force fields.
fn log_series(
    rec: &RecordingStream,
    view: &EpisodeView,
    root: &str,
    summary: &mut RecordingSummary,
    entities: &mut Entities,
) -> Result<()> {
    let rgb = system_rgb(view.record.system);
    let plots = format!("{root}/plots");
    let scored = view.scores.as_ref().map(|s| !s.own().is_empty()).unwrap_or(false);
    for (name, rgb) in [
        ("gripper_width_mm", rgb),
        ("speed_m_s", rgb),
        ("jerk_m_s3", rgb),
        ("jump", JUMP_RGB),
        ("tracking", LOST_RGB),
        ("feasibility", rgb),
    ] {
        if name == "feasibility" && !scored {
            continue;
        }
        // Named by system, not by episode: the viewer's legend merges series of one name, so
        // a recording of 45 episodes has one entry per system (the colour's key) instead of
        // 45 entries covering the plot; the episode is the entity path under the cursor.
        rec.log_static(
            add(entities, format!("{plots}/{name}")),
            &SeriesLines::new()
                .with_colors([color(rgb)])
                .with_names([format!("{} {name}", view.record.system)]),
        )?;
    }
    let dt = 1.0 / view.record.fps.max(f64::MIN_POSITIVE);
    let positions = positions(view);
    let at = |i: Option<usize>| i.and_then(|i| positions.get(i).copied().flatten());
    let scores: BTreeMap<u32, f32> = view
        .scores
        .as_ref()
        .map(|s| s.own().into_iter().collect())
        .unwrap_or_default();
    let force_paths: Vec<String> = view
        .record
        .force_sensors
        .iter()
        .map(|sensor| add(entities, format!("{root}/force/{}", slug(sensor))))
        .collect();
    // The grid does not move: its origins once, static; each frame logs only the vectors.
    // The pads lie side by side (as they face each other across the gripper), not on top of
    // each other, and under each lies its strongest contact of the episode, static, so the
    // view shows a field at every time (before the first touch the live field is all zero).
    let grid = force_arrows(&vec![0.0; FORCE_FIELD_ROWS * FORCE_FIELD_COLS * 3]).0;
    for (i, path) in force_paths.iter().enumerate() {
        let place = Transform3D::from_translation([i as f32 * FORCE_PAD_PITCH_M[0], 0.0, 0.0]);
        let origins = Arrows3D::update_fields().with_origins(grid.clone());
        // One static row holds both (two would be two rows of the entity's static chunk).
        let row: [&dyn re_sdk::AsComponents; 2] = [&place, &origins];
        rec.log_static(path.clone(), &row)?;
        if let Some((frame, field)) = strongest_contact(view, i) {
            let strongest = add(entities, format!("{path}/strongest_contact"));
            let place = Transform3D::from_translation([0.0, -FORCE_PAD_PITCH_M[1], 0.0]);
            let arrows = Arrows3D::from_vectors(force_arrows(field).1)
                .with_origins(grid.clone())
                .with_colors([color(STRONGEST_RGB)])
                .with_labels([format!("strongest contact: frame {frame}")]);
            let row: [&dyn re_sdk::AsComponents; 2] = [&place, &arrows];
            rec.log_static(strongest, &row)?;
        }
    }
    for (k, frame) in view.frames.iter().enumerate() {
        set_frame_time(rec, frame.index.0, frame.timestamp_s);
        if let Some(arm) = frame.arms.first() {
            rec.log(
                format!("{plots}/gripper_width_mm"),
                &Scalars::single(f64::from(arm.gripper_width) * 1000.0),
            )?;
            rec.log(
                format!("{plots}/tracking"),
                &Scalars::single(f64::from(arm.tracking.code())),
            )?;
        }
        if let (Some(a), Some(b)) = (at(k.checked_sub(1)), at(Some(k))) {
            rec.log(format!("{plots}/speed_m_s"), &Scalars::single((b - a).norm() / dt))?;
        }
        if let (Some(p0), Some(p1), Some(p2), Some(p3)) = (
            at(k.checked_sub(3)),
            at(k.checked_sub(2)),
            at(k.checked_sub(1)),
            at(Some(k)),
        ) {
            let jerk = (p3 - 3.0 * p2 + 3.0 * p1 - p0).norm() / (dt * dt * dt);
            rec.log(format!("{plots}/jerk_m_s3"), &Scalars::single(jerk))?;
        }
        let jump = view.jumps.get(k).copied().unwrap_or(false);
        rec.log(format!("{plots}/jump"), &Scalars::single(f64::from(u8::from(jump))))?;
        if let Some(score) = scores.get(&frame.index.0) {
            rec.log(format!("{plots}/feasibility"), &Scalars::single(f64::from(*score)))?;
            summary.scores += 1;
        }
        for (path, field) in force_paths.iter().zip(&frame.force_fields) {
            rec.log(path.clone(), &Arrows3D::from_vectors(force_arrows(field.values()).1))?;
            summary.force_fields += 1;
        }
    }
    Ok(())
}

/// The frame of `view` whose field of sensor `sensor` presses hardest (the largest sum of
/// arrow lengths), with that field; `None` where the sensor never touches anything.
fn strongest_contact(view: &EpisodeView, sensor: usize) -> Option<(u32, &[f32])> {
    let strength = |values: &[f32]| -> f32 {
        values
            .chunks_exact(3)
            .map(|f| f.iter().map(|v| v * v).sum::<f32>().sqrt())
            .sum()
    };
    view.frames
        .iter()
        .filter_map(|frame| {
            let values = frame.force_fields.get(sensor)?.values();
            Some((frame.index.0, values, strength(values)))
        })
        .filter(|(_, _, s)| *s > 0.0)
        .max_by(|a, b| a.2.total_cmp(&b.2))
        .map(|(frame, values, _)| (frame, values))
}

/// A 35 x 20 x 3 field as arrows on its grid, in the sensor's own plane (x along the 20
/// columns, y along the 35 rows, z out of the pad).
fn force_arrows(values: &[f32]) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut origins = Vec::with_capacity(FORCE_FIELD_ROWS * FORCE_FIELD_COLS);
    let mut vectors = Vec::with_capacity(FORCE_FIELD_ROWS * FORCE_FIELD_COLS);
    for (i, f) in values.chunks_exact(3).enumerate() {
        let (row, col) = (i / FORCE_FIELD_COLS, i % FORCE_FIELD_COLS);
        origins.push([col as f32 * FORCE_GRID_M, row as f32 * FORCE_GRID_M, 0.0]);
        let v = |j: usize| f.get(j).copied().unwrap_or(0.0) * FORCE_ARROW_SCALE;
        vectors.push([v(0), v(1), v(2)]);
    }
    (origins, vectors)
}

/// Camera and tactile images: the original encoded bytes where Rerun decodes them (JPEG,
/// PNG), else the training-resolution copy as JPEG (a recording of raw copies is 15x larger).
fn log_media(
    rec: &RecordingStream,
    view: &EpisodeView,
    root: &str,
    summary: &mut RecordingSummary,
    entities: &mut Entities,
) -> Result<()> {
    for (stream, rows) in &view.media {
        let path = add(entities, format!("{root}/camera/{}", stream.as_str()));
        for row in rows {
            log_image(rec, &path, &view.record, stream, row, row.original.clone())?;
            summary.images += 1;
        }
    }
    Ok(())
}

/// One image stream of an episode, logged apart from the episode ([`crate::RrdStream::images`]):
/// each row is dropped once logged, and its original bytes move into the recording uncopied.
pub(crate) fn log_stream(
    rec: &RecordingStream,
    record: &EpisodeRecord,
    stream: &StreamName,
    rows: Vec<MediaRecord>,
    summary: &mut RecordingSummary,
    entities: &mut Entities,
) -> Result<()> {
    let path = add(entities, format!("{}/camera/{}", record_root(record), stream.as_str()));
    for mut row in rows {
        let original = row.original.take();
        log_image(rec, &path, record, stream, &row, original)?;
        summary.images += 1;
    }
    Ok(())
}

/// `row` at its frame's time: `original` (the recorded bytes) where Rerun decodes it (JPEG,
/// PNG), else the training-resolution copy as JPEG.
fn log_image(
    rec: &RecordingStream,
    path: &str,
    record: &EpisodeRecord,
    stream: &StreamName,
    row: &MediaRecord,
    original: Option<Vec<u8>>,
) -> Result<()> {
    set_frame_time(rec, row.index.0, row.timestamp_s);
    let bytes = match (row.encoding.as_deref(), original) {
        (Some("jpeg" | "png"), Some(original)) => original,
        _ => jpeg(&row.image).map_err(|reason| VizError::Image {
            episode: record.id.as_str().to_owned(),
            stream: stream.as_str().to_owned(),
            frame: row.index.0,
            reason,
        })?,
    };
    rec.log(path, &EncodedImage::from_file_contents(bytes))?;
    Ok(())
}

fn jpeg(image: &touchline_store::RgbImage) -> std::result::Result<Vec<u8>, String> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode(
            image.pixels(),
            image.width(),
            image.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// The appendix view: for the scored frame in the middle of the episode, its action's score
/// against the observation of each frame around it, on the `observation_offset` timeline.
fn log_feasibility_around(
    rec: &RecordingStream,
    view: &EpisodeView,
    root: &str,
    entities: &mut Entities,
) -> Result<()> {
    let Some(scores) = &view.scores else { return Ok(()) };
    let Some((frame, row)) = scores.rows.get(scores.rows.len() / 2) else {
        return Ok(());
    };
    let path = add(entities, format!("{root}/feasibility_around/frame_{frame}"));
    rec.log_static(
        path.clone(),
        &SeriesLines::new()
            .with_colors([color(system_rgb(view.record.system))])
            .with_names([format!(
                "{} frame {frame}: action vs observation at offset",
                view.record.id.as_str()
            )]),
    )?;
    for (offset, score) in scores.offsets.iter().zip(row) {
        if score.is_finite() {
            rec.set_time_sequence(OFFSET_TIMELINE, i64::from(*offset));
            rec.log(path.clone(), &Scalars::single(f64::from(*score)))?;
        }
    }
    rec.reset_time();
    Ok(())
}

/// The appendix figure over whole episodes: per system, the mean score of the recorded
/// actions against the observation at each offset (the true pairing at 0), on the
/// `observation_offset` timeline in frames of that system's first scored episode.
fn log_feasibility_by_offset(rec: &RecordingStream, scored: &[OffsetMeans], entities: &mut Entities) -> Result<()> {
    let mut curves = Vec::new();
    for system in CollectionSystem::present(scored.iter().map(|s| s.system)) {
        let of_system: Vec<&OffsetMeans> = scored.iter().filter(|s| s.system == system).collect();
        let Some(first) = of_system.first() else { continue };
        // Averaged by the offset's position: each episode's offsets are its own clock's.
        let mut sums = vec![(0.0f64, 0usize); first.offsets.len()];
        for scores in &of_system {
            for (k, (_, mean)) in scores.means.iter().enumerate() {
                if let Some(slot) = sums.get_mut(k) {
                    slot.0 += mean;
                    slot.1 += 1;
                }
            }
        }
        let (offsets, means): (Vec<f64>, Vec<f64>) = first
            .offsets
            .iter()
            .zip(&sums)
            .filter(|(_, (_, n))| *n > 0)
            .map(|(offset, (sum, n))| (f64::from(*offset), sum / *n as f64))
            .unzip();
        curves.push((system, offsets, means));
    }
    // A bar chart, static, rather than a plot over the offset timeline: a time series view
    // draws only the timeline the viewer has selected (the episode clock when it opens), so
    // the curve would be hidden until the user switched. The systems' bars stand side by side
    // around each offset.
    let spacing = curves
        .iter()
        .flat_map(|(_, offsets, _)| {
            offsets
                .windows(2)
                .filter_map(|w| w.get(1).zip(w.first()).map(|(b, a)| b - a))
        })
        .filter(|d| *d > 0.0)
        .fold(f64::INFINITY, f64::min);
    let spacing = if spacing.is_finite() { spacing } else { 1.0 };
    let width = 0.8 * spacing / curves.len().max(1) as f64;
    let centre = (curves.len().max(1) - 1) as f64 / 2.0;
    for (i, (system, offsets, means)) in curves.iter().enumerate() {
        let shift = (i as f64 - centre) * width;
        let abscissa: Vec<f64> = offsets.iter().map(|o| o + shift).collect();
        rec.log_static(
            add(entities, format!("feasibility_by_offset/{}", system.as_str())),
            &BarChart::new(means.as_slice())
                .with_abscissa(abscissa.as_slice())
                .with_widths([width as f32])
                .with_color(color(system_rgb(*system))),
        )?;
    }
    Ok(())
}

/// The paper's comparison, one episode's part: per task, every system's paths in the frame of
/// their own start pose (`start_from_ee = start_from_base * base_from_ee`), so they overlay
/// from one origin. Each path is its own static entity, so it is logged with its episode's
/// frames at hand and needs nothing of the others.
pub(crate) fn log_comparison(rec: &RecordingStream, view: &EpisodeView, entities: &mut Entities) -> Result<()> {
    let poses: Vec<_> = view
        .frames
        .iter()
        .filter_map(|f| f.arms.first().and_then(|a| a.base_from_ee))
        .collect();
    let Some(start_from_base) = poses.first().map(|p| p.inverse()) else {
        return Ok(());
    };
    let path: Vec<[f32; 3]> = poses
        .iter()
        .map(|base_from_ee| point(&(start_from_base * base_from_ee).translation.vector))
        .collect();
    rec.log_static(
        add(
            entities,
            format!(
                "compare/{}/{}/{}",
                slug(&view.record.task),
                view.record.system.as_str(),
                view.record.id.as_str()
            ),
        ),
        &LineStrips3D::new([path])
            .with_colors([color(system_rgb(view.record.system))])
            .with_radii([0.001f32]),
    )?;
    Ok(())
}

/// Each view's contents: the logged entities `keep` selects, each by its exact path (Rerun's
/// entity path filters take `**` only at the end of a path, so `/**/plots/x` matches nothing).
fn contents(entities: &Entities, keep: impl Fn(&str) -> bool) -> Vec<String> {
    entities.iter().filter(|e| keep(e)).map(|e| format!("+ /{e}")).collect()
}

/// What a view of the default blueprint draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViewKind {
    /// Images.
    #[serde(rename = "spatial_2d")]
    Spatial2D,
    /// Paths and force fields.
    #[serde(rename = "spatial_3d")]
    Spatial3D,
    /// Plots over a timeline.
    TimeSeries,
    /// Bars over an axis of their own (not a timeline).
    BarChart,
}

/// Where a view sits in the viewport, as fractions of its width and height (0 at the left and
/// top edges, 1 at the right and bottom): the blueprint's container shares are built from it,
/// so a test can find each view in a screenshot.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ViewArea {
    /// Left edge.
    pub x0: f32,
    /// Top edge.
    pub y0: f32,
    /// Right edge.
    pub x1: f32,
    /// Bottom edge.
    pub y1: f32,
}

/// One view of the default blueprint: where it sits, what it is, its origin and its contents
/// as Rerun entity path filter rules (`+ /path`, `+ /path/**`), every one of which matches a
/// logged entity.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ViewSpec {
    /// Column of the layout: 0 the paths, 1 images and force fields, 2 the recording's
    /// plots, 3 the feasibility plots (where there are scores).
    pub column: usize,
    /// Part of the middle column's row of images (camera and tactile, side by side, so that
    /// every stream is in sight at once rather than behind a tab).
    pub image_row: bool,
    /// Where it sits: columns of equal width, the views of a column (the image row counting
    /// as one) of equal height, the images of the row of equal width.
    pub area: ViewArea,
    /// What it draws.
    pub kind: ViewKind,
    /// Its title.
    pub name: String,
    /// Its space origin.
    pub origin: String,
    /// Its contents.
    pub contents: Vec<String>,
}

/// A view before [`lay_out`] places it.
fn view(
    column: usize,
    image_row: bool,
    kind: ViewKind,
    name: String,
    origin: String,
    contents: Vec<String>,
) -> ViewSpec {
    ViewSpec {
        column,
        image_row,
        area: ViewArea {
            x0: 0.0,
            y0: 0.0,
            x1: 1.0,
            y1: 1.0,
        },
        kind,
        name,
        origin,
        contents,
    }
}

/// The views of the default blueprint for `views` whose logged entities are `entities`:
/// trajectories and the aligned comparison on the left, images and the force field of the
/// first episode that has them next, then the plots of the recording and, where there are
/// scores, the feasibility plots. A view is laid out only where it has something to show.
pub fn view_specs(views: &[EpisodeView], entities: &[String]) -> Vec<ViewSpec> {
    specs(&Firsts::of(views), entities)
}

/// [`view_specs`] from what it needs of the episodes: where the first images and force fields
/// are.
fn specs(firsts: &Firsts, entities: &[String]) -> Vec<ViewSpec> {
    let entities: Entities = entities.iter().cloned().collect();
    let entities = &entities;
    let under = |root: &str| contents(entities, |e| e.starts_with(&format!("{root}/")));
    let mut out = vec![
        view(
            0,
            false,
            ViewKind::Spatial3D,
            "trajectories (robot base frame)".into(),
            "/".into(),
            contents(entities, |e| e.contains("/trajectory/") || e.ends_with("/trajectory")),
        ),
        view(
            0,
            false,
            ViewKind::Spatial3D,
            "same task, aligned at the start pose".into(),
            "/compare".into(),
            under("compare"),
        ),
    ];
    if let Some((root, streams)) = &firsts.images {
        for stream in streams {
            let origin = format!("{root}/camera/{}", stream.as_str());
            out.push(view(
                1,
                true,
                ViewKind::Spatial2D,
                stream.as_str().to_owned(),
                format!("/{origin}"),
                contents(entities, |e| e == origin || e.starts_with(&format!("{origin}/"))),
            ));
        }
    }
    if let Some((root, id)) = &firsts.force {
        let root = format!("{root}/force");
        out.push(view(
            1,
            false,
            ViewKind::Spatial3D,
            format!("force fields: {id}"),
            format!("/{root}"),
            under(&root),
        ));
    }
    let plot = |name: &'static str| move |e: &str| e.ends_with(&format!("/plots/{name}"));
    let plots = [
        (
            "gripper width (mm)",
            ViewKind::TimeSeries,
            contents(entities, plot("gripper_width_mm")),
        ),
        (
            "speed (m/s)",
            ViewKind::TimeSeries,
            contents(entities, plot("speed_m_s")),
        ),
        (
            "jumps and tracking (0 ok, 1 interpolated, 2 lost)",
            ViewKind::TimeSeries,
            contents(entities, |e| plot("jump")(e) || plot("tracking")(e)),
        ),
        (
            "feasibility (score against its own observation)",
            ViewKind::TimeSeries,
            contents(entities, plot("feasibility")),
        ),
        (
            "mean feasibility by observation offset in frames (the true pairing is 0)",
            ViewKind::BarChart,
            contents(entities, |e| e.starts_with("feasibility_by_offset/")),
        ),
    ];
    // The feasibility plots get a column of their own: five plots stacked in one column
    // leave each too short to read on a laptop's screen.
    for (i, (name, kind, rules)) in plots.into_iter().enumerate() {
        out.push(view(
            if i < 3 { 2 } else { 3 },
            false,
            kind,
            name.into(),
            "/".into(),
            rules,
        ));
    }
    // A view without contents would be an empty rectangle: left out.
    out.retain(|v| !v.contents.is_empty());
    lay_out(&mut out);
    out
}

/// The columns that have views, left to right (`view_specs` pushes them in column order).
fn columns(specs: &[ViewSpec]) -> Vec<usize> {
    let mut c: Vec<usize> = specs.iter().map(|s| s.column).collect();
    c.dedup();
    c
}

/// Fills in each view's [`ViewArea`]: the columns that have views share the width equally,
/// the rows of a column (the image row is one) its height, the images of the row its width.
fn lay_out(specs: &mut [ViewSpec]) {
    let columns = columns(specs);
    let width = 1.0 / columns.len().max(1) as f32;
    for (ci, &column) in columns.iter().enumerate() {
        let images = specs.iter().filter(|s| s.column == column && s.image_row).count();
        let singles = specs.iter().filter(|s| s.column == column && !s.image_row).count();
        let rows = singles + usize::from(images > 0);
        let height = 1.0 / rows.max(1) as f32;
        let x0 = ci as f32 * width;
        let (mut row, mut image) = (usize::from(images > 0), 0);
        for spec in specs.iter_mut().filter(|s| s.column == column) {
            spec.area = if spec.image_row {
                let w = width / images as f32;
                image += 1;
                ViewArea {
                    x0: x0 + (image - 1) as f32 * w,
                    y0: 0.0,
                    x1: x0 + image as f32 * w,
                    y1: height,
                }
            } else {
                row += 1;
                ViewArea {
                    x0,
                    y0: (row - 1) as f32 * height,
                    x1: x0 + width,
                    y1: row as f32 * height,
                }
            };
        }
    }
}

/// The default layout of [`view_specs`], with equal shares as [`ViewArea`] states them. The
/// side panels start collapsed, so that the views have the window, and time stands paused on
/// the episode clock, so that the images and force fields hold still where they are drawn.
fn blueprint(specs: &[ViewSpec]) -> Blueprint {
    let make = |spec: &ViewSpec| -> ContainerLike {
        let contents = spec.contents.clone();
        match spec.kind {
            ViewKind::Spatial2D => Spatial2DView::new(spec.name.as_str())
                .with_origin(spec.origin.as_str())
                .with_contents(contents)
                .into(),
            ViewKind::Spatial3D => Spatial3DView::new(spec.name.as_str())
                .with_origin(spec.origin.as_str())
                .with_contents(contents)
                .into(),
            ViewKind::TimeSeries => TimeSeriesView::new(spec.name.as_str())
                .with_origin(spec.origin.as_str())
                .with_contents(contents)
                .into(),
            ViewKind::BarChart => BarChartView::new(spec.name.as_str())
                .with_origin(spec.origin.as_str())
                .with_contents(contents)
                .into(),
        }
    };
    let mut stacks: Vec<ContainerLike> = Vec::new();
    for column in columns(specs) {
        let of: Vec<&ViewSpec> = specs.iter().filter(|s| s.column == column).collect();
        let images: Vec<ContainerLike> = of.iter().filter(|s| s.image_row).map(|s| make(s)).collect();
        let mut items: Vec<ContainerLike> = Vec::new();
        if !images.is_empty() {
            let shares = vec![1.0; images.len()];
            items.push(Horizontal::new(images).with_column_shares(shares).into());
        }
        items.extend(of.iter().filter(|s| !s.image_row).map(|s| make(s)));
        let shares = vec![1.0; items.len()];
        stacks.push(Vertical::new(items).with_row_shares(shares).into());
    }
    let shares = vec![1.0; stacks.len()];
    Blueprint::new(Horizontal::new(stacks).with_column_shares(shares))
        .with_auto_layout(false)
        .with_auto_views(false)
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
        .with_time_panel(
            TimePanel::new()
                .with_state(PanelState::Collapsed)
                .with_timeline(TIME_TIMELINE)
                .with_play_state(PlayState::Paused),
        )
}

/// Writes `views` to an .rrd file.
pub fn save_rrd(path: &Path, views: &[EpisodeView]) -> Result<RecordingSummary> {
    let target = path.display().to_string();
    let rec = re_sdk::RecordingStreamBuilder::new(APPLICATION_ID)
        .save(path)
        .map_err(|e| VizError::rerun(&target, e))?;
    let summary = log_views(&rec, views)?;
    rec.flush_blocking().map_err(|e| VizError::rerun(&target, e))?;
    Ok(summary)
}

/// The .rrd bytes of `views` (what the service sends).
pub fn rrd_bytes(views: &[EpisodeView]) -> Result<(Vec<u8>, RecordingSummary)> {
    let rec = re_sdk::RecordingStreamBuilder::new(APPLICATION_ID)
        .buffered()
        .map_err(|e| VizError::rerun("memory", e))?;
    let storage = rec.binary_stream();
    let summary = log_views(&rec, views)?;
    storage
        .flush(std::time::Duration::MAX)
        .map_err(|e| VizError::rerun("memory", e))?;
    Ok((storage.read().unwrap_or_default(), summary))
}

/// Streams `views` to a running viewer at `url` (`rerun+http://host:9876/proxy`).
pub fn stream_to(url: &str, views: &[EpisodeView]) -> Result<RecordingSummary> {
    let rec = re_sdk::RecordingStreamBuilder::new(APPLICATION_ID)
        .connect_grpc_opts(url)
        .map_err(|e| VizError::rerun(url, e))?;
    let summary = log_views(&rec, views)?;
    rec.flush_blocking().map_err(|e| VizError::rerun(url, e))?;
    Ok(summary)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use touchline_store::{ArmState, EpisodeId, FrameIndex, FrameRecord};

    /// 12 frames along x at 1 cm per frame (0.3 m/s at 30 fps); frames 4 and 5 lost, frame 8
    /// 10 cm off the line (3 m/s in, 3 m/s back out), frame 10 interpolated.
    pub(crate) fn view() -> EpisodeView {
        let state = |k: usize| match k {
            4 | 5 => TrackingState::Lost,
            10 => TrackingState::Interpolated,
            _ => TrackingState::Ok,
        };
        let frames: Vec<FrameRecord> = (0..12)
            .map(|k| {
                let y = if k == 8 { 0.1 } else { 0.0 };
                FrameRecord {
                    episode: EpisodeId::new("tacumi-test-000".to_owned()).unwrap(),
                    index: FrameIndex(k as u32),
                    timestamp_s: k as f64 / 30.0,
                    arms: vec![
                        ArmState::from_parts([0.01 * k as f64, y, 0.2], [0.0, 0.0, 0.0, 1.0], 0.05, state(k)).unwrap(),
                    ],
                    joint_positions: None,
                    force_fields: vec![],
                    wrench: vec![],
                    recorded_state: None,
                    recorded_action: None,
                }
            })
            .collect();
        let arms: Vec<_> = frames.iter().map(|f| f.arms.clone()).collect();
        let jumps = touchline_transforms::jump_frames(&arms, 30.0, &Default::default());
        EpisodeView {
            record: EpisodeRecord {
                id: EpisodeId::new("tacumi-test-000".to_owned()).unwrap(),
                system: CollectionSystem::TacUmi,
                task: "vase wiping".into(),
                operator: None,
                source_sha256: String::new(),
                source_name: "test".into(),
                fps: 30.0,
                frame_count: 12,
                duration_s: 0.4,
                arms: 1,
                valid: true,
                invalid_reason: None,
                success: None,
                joint_names: vec![],
                force_sensors: vec![],
                media_streams: vec![],
                quality: None,
                joint_quality: None,
                robot_type: None,
                recorded_state_names: None,
                recorded_action_names: None,
                tags: Vec::new(),
            },
            frames,
            jumps,
            media: vec![],
            scores: Some(crate::StoredScores {
                offsets: vec![-1, 0, 1],
                rows: (0..12)
                    .map(|k| (k, vec![f32::NAN, 0.5 + k as f32 / 100.0, 0.1]))
                    .collect(),
            }),
        }
    }

    #[test]
    fn lost_and_interpolated_frames_break_the_path_and_jumps_are_flagged() {
        let parts = path_parts(&view());
        // Tracked runs: 0-3, 6-9, 11 (a lone point is no strip).
        assert_eq!(parts.strips.len(), 2, "{:?}", parts.strips);
        assert_eq!(parts.strips[0].len(), 4);
        assert_eq!(parts.strips[1].len(), 4);
        assert_eq!(parts.lost.len(), 2);
        assert_eq!(parts.interpolated.len(), 1);
        // Into frame 8 and back out of it; the 1 cm steps and the lost frames are not jumps.
        assert_eq!(parts.jumps, vec![[0.08, 0.1, 0.2], [0.09, 0.0, 0.2]]);
    }

    /// Whether Rerun's own entity path filter of `rules` (parsed strictly) matches `path`.
    fn rerun_matches(rules: &[String], path: &str) -> std::result::Result<bool, String> {
        let filter = re_sdk::EntityPathFilter::parse_strict(rules.join("\n")).map_err(|e| e.to_string())?;
        Ok(filter
            .resolve_without_substitutions()
            .matches(&re_sdk::EntityPath::from(path)))
    }

    #[test]
    fn every_view_of_the_blueprint_shows_logged_entities_by_rerun_semantics() {
        let views = [view()];
        let (_, summary) = rrd_bytes(&views).unwrap();
        let logged: Vec<String> = summary.entities.iter().map(|e| format!("/{e}")).collect();
        let specs = view_specs(&views, &summary.entities);
        let names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
        for wanted in [
            "trajectories",
            "aligned",
            "gripper",
            "speed",
            "jumps",
            "feasibility (",
            "by observation offset",
        ] {
            assert!(names.iter().any(|n| n.contains(wanted)), "{wanted}: {names:?}");
        }
        for spec in &specs {
            let shown = logged
                .iter()
                .filter(|path| rerun_matches(&spec.contents, path).unwrap())
                .count();
            assert!(
                shown > 0,
                "view {:?} ({:?}) matches no logged entity",
                spec.name,
                spec.contents
            );
        }
        // The filters the blueprint had before: a leading `**` is no Rerun filter at all.
        for old in ["+ /**/trajectory/**", "+ /**/plots/feasibility"] {
            let matched = rerun_matches(
                &[old.to_owned()],
                "/tacumi/vase_wiping/tacumi-test-000/plots/feasibility",
            );
            assert!(!matched.unwrap_or(false), "{old}");
        }
        // Without scores there is no feasibility view to leave empty.
        let mut unscored = view();
        unscored.scores = None;
        let (_, summary) = rrd_bytes(std::slice::from_ref(&unscored)).unwrap();
        let specs = view_specs(&[unscored], &summary.entities);
        assert!(specs.iter().all(|s| !s.name.contains("feasibility")), "{specs:?}");
    }

    #[test]
    fn the_recording_holds_every_pose_score_and_entity() {
        let (bytes, summary) = rrd_bytes(&[view()]).unwrap();
        assert!(bytes.starts_with(b"RRF2"), "{:?}", bytes.get(..4));
        assert_eq!(
            (summary.poses, summary.lost, summary.interpolated, summary.jumps),
            (12, 2, 1, 2)
        );
        assert_eq!(summary.scores, 12);
        let root = "tacumi/vase_wiping/tacumi-test-000";
        for entity in [
            "trajectory/path",
            "trajectory/lost",
            "trajectory/jumps",
            "trajectory/gripper",
            "plots/feasibility",
        ] {
            assert!(
                summary.entities.contains(&format!("{root}/{entity}")),
                "{entity}: {:?}",
                summary.entities
            );
        }
        assert!(summary.entities.contains(&format!("{root}/feasibility_around/frame_6")));
        assert!(
            summary
                .entities
                .contains(&"compare/vase_wiping/tacumi/tacumi-test-000".to_owned())
        );
    }

    #[test]
    fn force_fields_lie_on_their_grid() {
        let mut values = vec![0.0f32; FORCE_FIELD_ROWS * FORCE_FIELD_COLS * 3];
        values[(FORCE_FIELD_COLS + 2) * 3 + 2] = 1.0; // row 1, column 2, normal
        let (origins, vectors) = force_arrows(&values);
        assert_eq!(origins.len(), 700);
        let i = FORCE_FIELD_COLS + 2;
        assert_eq!(origins[i], [0.002, 0.001, 0.0]);
        assert_eq!(vectors[i], [0.0, 0.0, FORCE_ARROW_SCALE]);
        assert_eq!(origins[699], [19.0 * FORCE_GRID_M, 34.0 * FORCE_GRID_M, 0.0]);
    }

    #[test]
    fn the_strongest_contact_is_the_frame_that_presses_hardest_on_that_pad() {
        let field = |k: usize, at: usize, v: f32| {
            let mut values = vec![0.0f32; FORCE_FIELD_ROWS * FORCE_FIELD_COLS * 3];
            values[at * 3 + 2] = v * k as f32;
            touchline_store::ForceField::new(values).unwrap()
        };
        let mut v = view();
        for (k, frame) in v.frames.iter_mut().enumerate() {
            // Left presses hardest at frame 3 (3 x 2 N), right hardest at the last frame.
            let left = if k == 3 {
                field(3, 7, 2.0)
            } else {
                field(k.min(2), 7, 1.0)
            };
            frame.force_fields = vec![left, field(k, 9, 1.0)];
        }
        v.record.force_sensors = vec!["left".into(), "right".into()];
        assert_eq!(
            strongest_contact(&v, 0).map(|(f, values)| (f, values[7 * 3 + 2])),
            Some((3, 6.0))
        );
        assert_eq!(strongest_contact(&v, 1).map(|(f, _)| f), Some(11));
        assert_eq!(strongest_contact(&v, 2), None, "no third pad");
        let (_, summary) = rrd_bytes(std::slice::from_ref(&v)).unwrap();
        for pad in ["left", "right"] {
            let path = format!("tacumi/vase_wiping/tacumi-test-000/force/{pad}/strongest_contact");
            assert!(summary.entities.contains(&path), "{path}");
        }
        // Untouched pads have no strongest contact to draw.
        for frame in &mut v.frames {
            frame.force_fields = vec![field(0, 0, 0.0), field(0, 0, 0.0)];
        }
        assert_eq!(strongest_contact(&v, 0), None);
    }

    #[test]
    fn views_tile_the_viewport_without_overlap() {
        let views = [view()];
        let (_, summary) = rrd_bytes(&views).unwrap();
        let specs = view_specs(&views, &summary.entities);
        let area: f32 = specs
            .iter()
            .map(|s| (s.area.x1 - s.area.x0) * (s.area.y1 - s.area.y0))
            .sum();
        assert!((area - 1.0).abs() < 1e-5, "the views cover the viewport once: {area}");
        for (i, a) in specs.iter().enumerate() {
            for b in &specs[i + 1..] {
                let (a, b) = (a.area, b.area);
                let overlap = (a.x1.min(b.x1) - a.x0.max(b.x0)).max(0.0) * (a.y1.min(b.y1) - a.y0.max(b.y0)).max(0.0);
                assert!(overlap < 1e-6, "{a:?} and {b:?} overlap");
            }
        }
    }

    #[test]
    fn labels_become_path_parts() {
        assert_eq!(slug("vase wiping"), "vase_wiping");
        assert_eq!(slug("a/b\\c"), "a_b_c");
        assert_eq!(slug(""), "_");
    }
}
