//! Contrastive pair batches read from a real store: contents, determinism whatever the
//! threads, sharding byte for byte, and the Arrow IPC wire format.

#![allow(
    clippy::too_many_lines,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::field_reassign_with_default
)] // tests may fail loudly

mod support;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use futures::TryStreamExt;
use touchline_ingest::{IngestConfig, NoProgress, ingest_path};
use touchline_store::arrow::array::{Array, AsArray, FixedSizeListArray, RecordBatch};
use touchline_store::arrow::datatypes::{Float32Type, Float64Type, Int32Type, UInt8Type, UInt32Type, UInt64Type};
use touchline_store::arrow::ipc::reader::StreamReader;
use touchline_store::arrow::ipc::writer::StreamWriter;
use touchline_store::{CollectionSystem, EpisodeId, Snapshot, Store, StreamName};
use touchline_transforms::{
    ActionSpace, ChunkSpec, DdpmSchedule, EpisodeFilter, FittedNormalizer, NoiseMode, NoiseSpec, Normalizer,
    PairSampler, PairSpec, TransformError, relative_chunk,
};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("ingest/tests/fixtures")
        .join(rel)
}

/// A store with the TacUMI LeRobot v3 fixture (wrist camera, tactile images, force fields)
/// and the SLAM-UMI replay buffer (two arms).
fn store(dir: &Path) -> Store {
    let store = touchline_testkit::local_store(dir);
    touchline_testkit::runtime(2).block_on(ingest_into(&store, &["lerobot/v30", "slam_umi/dataset.zarr.zip"]));
    store
}

fn tacumi_spec() -> PairSpec {
    PairSpec {
        seed: 5,
        chunk: ChunkSpec {
            horizon: 4,
            n_obs_steps: 2,
            obs_stride: 2,
            ..ChunkSpec::default()
        },
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..EpisodeFilter::default()
        },
        batch_size: 6,
        group_size: 3,
        min_dt: 2,
        max_dt: 4,
        noise: NoiseSpec {
            max_fraction: 0.6,
            epochs: 0,
            ..NoiseSpec::default()
        },
        ..PairSpec::default()
    }
}

/// Initialises `store` and ingests the fixtures (paths under ingest/tests/fixtures) into it.
async fn ingest_into(store: &Store, fixtures: &[&str]) {
    store.init().await.unwrap();
    for source in fixtures {
        ingest_path(store, &fixture(source), None, &IngestConfig::default(), &NoProgress)
            .await
            .unwrap();
    }
}

fn ipc_bytes(batches: &[RecordBatch]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut writer = StreamWriter::try_new(&mut out, &batches[0].schema()).unwrap();
    for batch in batches {
        writer.write(batch).unwrap();
    }
    writer.finish().unwrap();
    drop(writer);
    out
}

async fn epoch_batches(
    snapshot: Snapshot,
    spec: PairSpec,
    epoch: u32,
    rank: usize,
    world: usize,
    concurrency: usize,
) -> Vec<RecordBatch> {
    let sampler = Arc::new(PairSampler::new(snapshot, spec).await.unwrap());
    draw_epoch(&sampler, epoch, rank, world, concurrency).await
}

async fn draw_epoch(
    sampler: &Arc<PairSampler>,
    epoch: u32,
    rank: usize,
    world: usize,
    concurrency: usize,
) -> Vec<RecordBatch> {
    let plan = Arc::new(sampler.plan(epoch).unwrap());
    let batches = sampler.shard(&plan, rank, world).unwrap();
    sampler.stream(plan, batches, concurrency).try_collect().await.unwrap()
}

fn list_values<'a>(batch: &'a RecordBatch, name: &str) -> &'a FixedSizeListArray {
    batch
        .column_by_name(name)
        .unwrap_or_else(|| panic!("no {name}"))
        .as_fixed_size_list()
}

/// The frame cache changes where a batch's images and force fields come from, never its
/// bytes: two epochs with it (a budget for everything, and one too small for a frame) equal
/// the epochs without it, and the second epoch reads nothing the first read.
#[test]
fn the_frame_cache_serves_the_same_bytes_and_reads_each_frame_once() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    let rt = touchline_testkit::runtime(2);
    rt.block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        let spec = tacumi_spec();
        let mut expected = Vec::new();
        for epoch in 0..2 {
            expected.push(ipc_bytes(
                &epoch_batches(snapshot.clone(), spec.clone(), epoch, 0, 1, 2).await,
            ));
        }
        for budget in [1usize << 30, 1] {
            let sampler = Arc::new(PairSampler::new(snapshot.clone(), spec.clone()).await.unwrap());
            sampler.set_frame_cache(budget);
            let mut stats = Vec::new();
            for (epoch, expected) in expected.iter().enumerate() {
                let drawn = draw_epoch(&sampler, epoch as u32, 0, 1, 2).await;
                assert!(ipc_bytes(&drawn) == *expected, "epoch {epoch}, budget {budget}");
                stats.push(sampler.frame_cache_stats());
            }
            let [first, second] = [stats[0], stats[1]];
            if budget == 1 {
                assert_eq!((second.bytes, second.hits), (0, 0), "{second:?}");
            } else {
                // Every observed frame of the first epoch (each frame is a positive once).
                assert!(first.misses > 0 && first.bytes > 0, "{first:?}");
                assert_eq!(second.misses, first.misses, "{second:?}");
                assert_eq!(second.hits - first.hits, first.hits + first.misses, "{second:?}");
            }
        }
    });
}

#[test]
fn a_batch_holds_what_the_spec_asks_for() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    let rt = touchline_testkit::runtime(2);
    rt.block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        let spec = tacumi_spec();
        let batches = epoch_batches(snapshot.clone(), spec.clone(), 0, 0, 1, 2).await;
        let rows: usize = batches.iter().map(RecordBatch::num_rows).sum();
        assert_eq!(rows, 35, "every TacUMI frame is a positive once per epoch");
        assert!(batches.iter().all(|b| b.num_rows() <= 6));

        let schema = batches[0].schema();
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        for expected in [
            "sample_index",
            "observation.state",
            "observation.images.wrist_cam",
            "observation.images.left_tactile",
            "observation.force_fields",
            "action",
            "action_is_pad",
            "noised_action",
            "noise",
            "noise_step",
            "negative_action",
        ] {
            assert!(names.contains(&expected), "{expected} in {names:?}");
        }
        let shape = schema
            .field_with_name("observation.images.wrist_cam")
            .unwrap()
            .metadata()
            .get("shape")
            .unwrap();
        assert_eq!(shape, "[2,224,224,3]");
        let described: serde_json::Value = serde_json::from_str(&schema.metadata()["touchline.pairs"]).unwrap();
        assert_eq!(described["layout"]["action_dim"], 10);
        assert_eq!(described["store_version"], snapshot.version());

        // Actions come in the normaliser's space (min/max to [-1, 1] by default); its
        // parameters travel in the schema so a trainer can invert them.
        let normalizer: FittedNormalizer = serde_json::from_str(&schema.metadata()["touchline.normalizer"]).unwrap();
        assert_eq!(normalizer.kind, Normalizer::MinMax);
        assert_eq!(normalizer.scale.len(), 10);
        let schedule = DdpmSchedule::squaredcos_cap_v2(100).unwrap();
        let wrist = StreamName::new("wrist_cam").unwrap();
        let mut noised_count = 0;
        let mut noises = std::collections::HashSet::new();
        let mut group_episode = std::collections::HashMap::new();
        for batch in &batches {
            let episode = batch.column_by_name("episode_id").unwrap().as_string::<i32>();
            let frame = batch
                .column_by_name("frame_index")
                .unwrap()
                .as_primitive::<UInt32Type>();
            let group = batch
                .column_by_name("group_index")
                .unwrap()
                .as_primitive::<UInt32Type>();
            let steps = batch.column_by_name("noise_step").unwrap().as_primitive::<Int32Type>();
            let dts = batch.column_by_name("negative_dt").unwrap().as_primitive::<Int32Type>();
            for row in 0..batch.num_rows() {
                let id = EpisodeId::new(episode.value(row)).unwrap();
                let t = frame.value(row) as usize;
                assert_eq!(
                    group_episode.entry(group.value(row)).or_insert_with(|| id.clone()),
                    &id,
                    "a group holds one episode"
                );
                let frames = snapshot.frames(&id).await.unwrap();
                let tracks: Vec<_> = frames.iter().map(|f| f.arms.clone()).collect();
                let chunk = relative_chunk(&tracks, t, &spec.chunk).unwrap();
                let action = list_values(batch, "action").value(row);
                let action = action.as_primitive::<Float32Type>().values().to_vec();
                assert!(
                    action.iter().all(|v| (-1.0 - 1e-5..=1.0 + 1e-5).contains(v)),
                    "{action:?}"
                );
                let mut raw = action.clone();
                normalizer.invert(&mut raw);
                for (a, b) in raw.iter().zip(&chunk.values) {
                    assert!((a - b).abs() < 1e-5, "inverted {a} vs raw {b}");
                }
                let times = batch
                    .column_by_name("timestamp_s")
                    .unwrap()
                    .as_primitive::<Float64Type>();
                // t / fps on the frame clock; LeRobot stores float32 times.
                assert!((times.value(row) - frames[t].timestamp_s).abs() < 1e-6);

                let dt = dts.value(row);
                assert!((2..=4).contains(&dt.unsigned_abs()), "|dt| = {dt}");
                let shifted = relative_chunk(&tracks, (t as i64 + i64::from(dt)) as usize, &spec.chunk).unwrap();
                let negative = list_values(batch, "negative_action").value(row);
                let mut negative = negative.as_primitive::<Float32Type>().values().to_vec();
                normalizer.invert(&mut negative);
                for (a, b) in negative.iter().zip(&shifted.values) {
                    assert!((a - b).abs() < 1e-5);
                }

                // Observation window: frames t-2 and t (clamped to 0, padded), images of those frames.
                let obs = list_values(batch, "observation.frame_index").value(row);
                let obs = obs.as_primitive::<UInt32Type>();
                assert_eq!(obs.value(1) as usize, t);
                assert_eq!(obs.value(0) as usize, t.saturating_sub(2));
                let media = snapshot.media(&wrist, &id).await.unwrap();
                let pixels = list_values(batch, "observation.images.wrist_cam").value(row);
                let pixels = pixels.as_primitive::<UInt8Type>().values();
                assert_eq!(&pixels[224 * 224 * 3..], media[t].image.pixels());
                let fields = list_values(batch, "observation.force_fields").value(row);
                assert_eq!(
                    &fields.as_primitive::<Float32Type>().values()[2100..],
                    frames[t].force_fields[0].values()
                );

                let noised = list_values(batch, "noised_action").value(row);
                let noised = noised.as_primitive::<Float32Type>().values();
                if steps.is_valid(row) {
                    noised_count += 1;
                    let k = steps.value(row) as usize;
                    assert!(k < 100);
                    let noise = list_values(batch, "noise").value(row);
                    let bits: Vec<u32> = noise
                        .as_primitive::<Float32Type>()
                        .values()
                        .iter()
                        .map(|v| v.to_bits())
                        .collect();
                    assert!(noises.insert(bits), "every sample draws its own noise");
                    let expected = schedule
                        .add_noise(&action, noise.as_primitive::<Float32Type>().values(), k)
                        .unwrap();
                    for (a, b) in noised.iter().zip(&expected) {
                        assert!((a - b).abs() <= 1e-6, "{a} vs {b}");
                    }
                } else {
                    assert!(list_values(batch, "noise").is_null(row));
                    assert_eq!(noised, &action[..]);
                }
            }
        }
        assert!(
            (10..=32).contains(&noised_count),
            "about 60% of 35 noised, got {noised_count}"
        );

        // Flow matching on DynaGuide's geometric grid: x_t = (1 - t) A + t eps with t = (k + 1) / T
        // (the default, pi0's Beta time distribution, is tests/action_space.rs').
        let flow = PairSpec {
            noise: NoiseSpec {
                mode: NoiseMode::Flow,
                max_fraction: 1.0,
                epochs: 0,
                flow_time: touchline_transforms::FlowTime::Geometric,
                ..NoiseSpec::default()
            },
            ..tacumi_spec()
        };
        let batch = &epoch_batches(snapshot.clone(), flow, 0, 0, 1, 1).await[0];
        let t = batch.column_by_name("flow_t").unwrap().as_primitive::<Float32Type>();
        let k = batch.column_by_name("noise_step").unwrap().as_primitive::<Int32Type>();
        for row in 0..batch.num_rows() {
            assert!((t.value(row) - (k.value(row) + 1) as f32 / 100.0).abs() < 1e-7);
            let a = list_values(batch, "action").value(row);
            let e = list_values(batch, "noise").value(row);
            let x = list_values(batch, "noised_action").value(row);
            let (a, e, x) = (
                a.as_primitive::<Float32Type>(),
                e.as_primitive::<Float32Type>(),
                x.as_primitive::<Float32Type>(),
            );
            for i in 0..a.len() {
                let expected = (1.0 - t.value(row)) * a.value(i) + t.value(row) * e.value(i);
                assert!((x.value(i) - expected).abs() < 1e-6);
            }
        }
    });
}

#[test]
fn the_same_request_gives_the_same_bytes_whatever_the_threads() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    let spec = tacumi_spec();
    let one = touchline_testkit::current_thread_runtime().block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        ipc_bytes(&epoch_batches(snapshot, spec.clone(), 2, 0, 1, 1).await)
    });
    let two = touchline_testkit::runtime(2).block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        ipc_bytes(&epoch_batches(snapshot, spec.clone(), 2, 0, 1, 8).await)
    });
    assert_eq!(one, two);
    let other_epoch = touchline_testkit::runtime(2).block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        ipc_bytes(&epoch_batches(snapshot, spec.clone(), 3, 0, 1, 8).await)
    });
    assert_ne!(one, other_epoch, "another epoch is another draw");

    // The wire format reads back as it was written.
    let reader = StreamReader::try_new(std::io::Cursor::new(&one), None).unwrap();
    let read: Vec<RecordBatch> = reader.map(Result::unwrap).collect();
    assert_eq!(ipc_bytes(&read), one);
}

#[test]
fn shards_of_every_world_size_are_the_epoch_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    let rt = touchline_testkit::runtime(2);
    rt.block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        let spec = PairSpec {
            batch_size: 4,
            ..tacumi_spec()
        };
        let whole = epoch_batches(snapshot.clone(), spec.clone(), 1, 0, 1, 2).await;
        for world in 2..=3 {
            let mut by_batch = Vec::new();
            for rank in 0..world {
                for (i, batch) in epoch_batches(snapshot.clone(), spec.clone(), 1, rank, world, 2)
                    .await
                    .into_iter()
                    .enumerate()
                {
                    by_batch.push((rank + i * world, batch));
                }
            }
            by_batch.sort_by_key(|(b, _)| *b);
            assert_eq!(by_batch.len(), whole.len(), "world {world}");
            for ((b, batch), expected) in by_batch.iter().zip(&whole) {
                assert_eq!(
                    ipc_bytes(std::slice::from_ref(batch)),
                    ipc_bytes(std::slice::from_ref(expected)),
                    "batch {b}"
                );
            }
            let indices: Vec<u64> = by_batch
                .iter()
                .flat_map(|(_, b)| {
                    b.column_by_name("sample_index")
                        .unwrap()
                        .as_primitive::<UInt64Type>()
                        .values()
                        .to_vec()
                })
                .collect();
            assert_eq!(indices, (0..35).collect::<Vec<u64>>());
        }
        // drop_last: only full batches, the same count on every rank.
        let even = PairSpec {
            drop_last: true,
            ..spec.clone()
        };
        let counts: Vec<usize> =
            futures::future::join_all((0..3).map(|rank| epoch_batches(snapshot.clone(), even.clone(), 1, rank, 3, 1)))
                .await
                .iter()
                .map(|b| {
                    assert!(b.iter().all(|b| b.num_rows() == 4));
                    b.len()
                })
                .collect();
        assert_eq!(
            counts,
            vec![2, 2, 2],
            "35 samples / 4 = 8 full batches, 6 of them even over 3 ranks"
        );
    });
}

#[test]
fn episodes_that_do_not_share_a_layout_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let store = store(dir.path());
    touchline_testkit::runtime(2).block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        let mixed = PairSpec {
            episodes: EpisodeFilter::default(),
            streams: vec![],
            force_fields: false,
            ..tacumi_spec()
        };
        let err = PairSampler::new(snapshot.clone(), mixed).await.unwrap_err();
        match &err {
            TransformError::EpisodeMismatch {
                field: "arms", episode, ..
            } => assert!(!episode.is_empty()),
            other => panic!("{other:?}"),
        }
        let missing = PairSpec {
            streams: vec![StreamName::new("right_tactile").unwrap()],
            ..tacumi_spec()
        };
        let err = PairSampler::new(snapshot.clone(), missing).await.unwrap_err();
        assert!(
            matches!(
                &err,
                TransformError::EpisodeMismatch {
                    field: "media_streams",
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(touchline_store::error_line(&err).contains("right_tactile"), "{err}");
        let none = PairSpec {
            episodes: EpisodeFilter {
                tasks: vec!["no such task".into()],
                ..EpisodeFilter::default()
            },
            ..tacumi_spec()
        };
        let err = PairSampler::new(snapshot.clone(), none).await.unwrap_err();
        assert!(
            matches!(err, TransformError::InvalidInput { field: "episodes", .. }),
            "{err:?}"
        );

        // Two-armed SLAM-UMI alone works: 20-value actions, two arms' state.
        let slam = PairSpec {
            episodes: EpisodeFilter {
                systems: vec![CollectionSystem::SlamUmi],
                ..EpisodeFilter::default()
            },
            ..tacumi_spec()
        };
        let sampler = PairSampler::new(snapshot.clone(), slam).await.unwrap();
        assert_eq!(sampler.layout().action_dim, 20);
        let plan = sampler.plan(0).unwrap();
        let batch = sampler.batch(&plan, 0..plan.samples.len().min(3)).await.unwrap();
        assert_eq!(batch.num_rows(), plan.samples.len().min(3));
    });
}

#[test]
fn the_spec_example_in_the_format_doc_parses_to_the_defaults() {
    let doc = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/FORMAT.md")).unwrap();
    let section = &doc[doc.find("The spec (`PairSpec`").unwrap()..];
    let start = section.find("```json").unwrap() + "```json".len();
    let end = start + section[start..].find("```").unwrap();
    let parsed: PairSpec = serde_json::from_str(&section[start..end]).unwrap();
    let mut expected = PairSpec::default();
    expected.episodes.systems = vec![CollectionSystem::TacUmi];
    assert_eq!(parsed, expected);
    let typo = serde_json::from_str::<PairSpec>(r#"{"batchsize": 3}"#).unwrap_err();
    assert!(typo.to_string().contains("batchsize"), "{typo}");
}

#[test]
fn the_pairs_command_writes_an_arrow_stream_and_reports_throughput() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    store(&store_dir);
    let spec_path = dir.path().join("spec.json");
    std::fs::write(&spec_path, serde_json::to_string(&tacumi_spec()).unwrap()).unwrap();
    let out_path = dir.path().join("epoch.arrows");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_touchline"))
            .arg("--store")
            .arg(&store_dir)
            .args(["--json", "pairs", "--spec"])
            .arg(&spec_path)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = run(&[
        "--threads",
        "2",
        "--rank",
        "1",
        "--world-size",
        "2",
        "--out",
        out_path.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["epoch_samples"], 35);
    assert_eq!(report["batches"], 3, "6 batches of 6, every other one");
    assert_eq!(report["threads"], 2);
    assert!(report["samples_per_s"].as_f64().unwrap() > 0.0);
    let reader = StreamReader::try_new(std::fs::File::open(&out_path).unwrap(), None).unwrap();
    let batches: Vec<RecordBatch> = reader.map(Result::unwrap).collect();
    let rows: usize = batches.iter().map(RecordBatch::num_rows).sum();
    assert_eq!(rows as u64, report["samples"].as_u64().unwrap());
    let first = batches[0]
        .column_by_name("sample_index")
        .unwrap()
        .as_primitive::<UInt64Type>();
    assert_eq!(first.value(0), 6, "rank 1 starts with batch 1");

    let bad = run(&["--rank", "2", "--world-size", "2"]);
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("rank 2, world_size 2"), "{stderr}");
}

mod determinism {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 8, ..ProptestConfig::default() })]

        /// Whatever the spec and the world size: one thread or several, any concurrency, and
        /// the ranks' shards put together give the same bytes as the whole epoch.
        #[test]
        fn batches_are_a_pure_function_of_the_request(
            seed in 0u64..(1 << 53),
            batch_size in 1usize..12,
            group_size in 1usize..6,
            epoch in 0u32..100,
            world in 1usize..4,
            flow in any::<bool>(),
        ) {
            let dir = SHARED.get_or_init(|| {
                let dir = tempfile::tempdir().unwrap();
                store(dir.path());
                dir
            });
            let store = touchline_testkit::local_store(dir.path());
            let spec = PairSpec {
                seed,
                batch_size,
                group_size,
                noise: NoiseSpec {
                    mode: if flow { NoiseMode::Flow } else { NoiseMode::Diffusion },
                    ..NoiseSpec::default()
                },
                force_fields: false,
                streams: vec![StreamName::new("left_tactile").unwrap()],
                ..tacumi_spec()
            };
            let whole = touchline_testkit::current_thread_runtime().block_on(async {
                let snapshot = store.snapshot(None).await.unwrap();
                ipc_bytes(&epoch_batches(snapshot, spec.clone(), epoch, 0, 1, 1).await)
            });
            let sharded = touchline_testkit::runtime(2).block_on(async {
                let snapshot = store.snapshot(None).await.unwrap();
                let mut by_batch = Vec::new();
                for rank in 0..world {
                    let batches = epoch_batches(snapshot.clone(), spec.clone(), epoch, rank, world, 3).await;
                    by_batch.extend(batches.into_iter().enumerate().map(|(i, b)| (rank + i * world, b)));
                }
                by_batch.sort_by_key(|(b, _)| *b);
                ipc_bytes(&by_batch.into_iter().map(|(_, b)| b).collect::<Vec<_>>())
            });
            prop_assert!(whole == sharded, "bytes differ");
        }
    }

    static SHARED: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
}

/// A frame's joints with each arm's gripper after that arm's joints: the sampler's (and the
/// fork's `bi_arx5`) order.
fn joints_with_grippers(frame: &touchline_store::FrameRecord) -> Vec<f32> {
    let joints = frame.joint_positions.clone().unwrap();
    let per_arm = joints.len() / frame.arms.len();
    joints
        .chunks(per_arm)
        .zip(&frame.arms)
        .flat_map(|(q, arm)| q.iter().copied().chain([arm.gripper_width]))
        .collect()
}

#[test]
fn joint_space_actions_come_with_the_joints() {
    let dir = tempfile::tempdir().unwrap();
    let store = touchline_testkit::local_store(dir.path());
    touchline_testkit::runtime(2).block_on(async {
        ingest_into(&store, &["vr_teleop/clean", "lerobot/v30"]).await;
        let snapshot = store.snapshot(None).await.unwrap();
        let spec = PairSpec {
            episodes: EpisodeFilter {
                systems: vec![CollectionSystem::VrTeleop],
                ..EpisodeFilter::default()
            },
            joints: true,
            ..tacumi_spec()
        };
        let sampler = PairSampler::new(snapshot.clone(), spec.clone()).await.unwrap();
        let joints = sampler.layout().joint_names.len();
        assert!(joints > 0);
        let plan = sampler.plan(0).unwrap();
        let batch = sampler.batch(&plan, 0..plan.samples.len().min(10)).await.unwrap();
        let shape = batch.schema().field_with_name("action.joints").unwrap().metadata()["shape"].clone();
        assert_eq!(shape, format!("[4,{joints}]"));
        let episode = batch.column_by_name("episode_id").unwrap().as_string::<i32>();
        let frame = batch
            .column_by_name("frame_index")
            .unwrap()
            .as_primitive::<UInt32Type>();
        for row in 0..batch.num_rows() {
            let frames = snapshot
                .frames(&EpisodeId::new(episode.value(row)).unwrap())
                .await
                .unwrap();
            let positions: Vec<Vec<f32>> = frames.iter().map(joints_with_grippers).collect();
            let t = frame.value(row) as usize;
            let expected = touchline_transforms::joint_chunk(&positions, t, &spec.chunk).unwrap();
            let got = list_values(&batch, "action.joints").value(row);
            assert_eq!(got.as_primitive::<Float32Type>().values(), &expected.values[..]);
            let observed = list_values(&batch, "observation.joints").value(row);
            assert_eq!(
                &observed.as_primitive::<Float32Type>().values()[joints..],
                &positions[t][..]
            );
        }
        // Joint space as the action representation itself (the paper's dual-arm tasks):
        // normalised, noised and negated like pose actions.
        for space in [ActionSpace::Joints, ActionSpace::JointsRelative] {
            let spec = PairSpec {
                action_space: space,
                noise: NoiseSpec {
                    max_fraction: 1.0,
                    epochs: 0,
                    ..NoiseSpec::default()
                },
                ..spec.clone()
            };
            let sampler = PairSampler::new(snapshot.clone(), spec.clone()).await.unwrap();
            assert_eq!(sampler.layout().action_dim, joints);
            let plan = sampler.plan(0).unwrap();
            let batch = sampler.batch(&plan, 0..plan.samples.len().min(10)).await.unwrap();
            let normalizer: FittedNormalizer =
                serde_json::from_str(&batch.schema().metadata()["touchline.normalizer"]).unwrap();
            assert_eq!(normalizer.scale.len(), joints);
            let episode = batch.column_by_name("episode_id").unwrap().as_string::<i32>();
            let frame = batch
                .column_by_name("frame_index")
                .unwrap()
                .as_primitive::<UInt32Type>();
            for row in 0..batch.num_rows() {
                let frames = snapshot
                    .frames(&EpisodeId::new(episode.value(row)).unwrap())
                    .await
                    .unwrap();
                let positions: Vec<Vec<f32>> = frames.iter().map(joints_with_grippers).collect();
                let t = frame.value(row) as usize;
                let mut expected = touchline_transforms::joint_chunk(&positions, t, &spec.chunk)
                    .unwrap()
                    .values;
                if space == ActionSpace::JointsRelative {
                    for (i, v) in expected.iter_mut().enumerate() {
                        *v -= positions[t][i % joints];
                    }
                }
                let action = list_values(&batch, "action").value(row);
                let action = action.as_primitive::<Float32Type>().values().to_vec();
                let mut raw = action.clone();
                normalizer.invert(&mut raw);
                for (a, b) in raw.iter().zip(&expected) {
                    assert!((a - b).abs() < 1e-5, "{space:?}: {a} vs {b}");
                }
                let noised = list_values(&batch, "noised_action").value(row);
                assert_ne!(noised.as_primitive::<Float32Type>().values(), &action[..]);
            }
        }

        // TacUMI recordings have no joints: asking for them names the episode.
        let tacumi = PairSpec {
            joints: true,
            ..tacumi_spec()
        };
        let err = PairSampler::new(snapshot, tacumi).await.unwrap_err();
        assert!(
            matches!(
                &err,
                TransformError::EpisodeMismatch {
                    field: "joint_names",
                    ..
                }
            ),
            "{err:?}"
        );
    });
}

#[test]
fn pyarrow_reads_the_wire_format() {
    let Some(python) = support::python_with("pyarrow, numpy", "pyarrow_reads_the_wire_format") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = store(&dir.path().join("store"));
    let path = dir.path().join("epoch.arrows");
    let batches = touchline_testkit::runtime(2).block_on(async {
        let snapshot = store.snapshot(None).await.unwrap();
        epoch_batches(snapshot, tacumi_spec(), 0, 0, 1, 2).await
    });
    std::fs::write(&path, ipc_bytes(&batches)).unwrap();
    let out = std::process::Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_pairs.py"))
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let seen: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    assert_eq!(seen["rows"], 35);
    let wrist = &seen["observation.images.wrist_cam"];
    assert_eq!(wrist["shape"], serde_json::json!([35, 2, 224, 224, 3]));
    let pixel_sum: u64 = batches
        .iter()
        .flat_map(|b| {
            list_values(b, "observation.images.wrist_cam")
                .values()
                .as_primitive::<UInt8Type>()
                .values()
                .to_vec()
        })
        .map(u64::from)
        .sum();
    assert_eq!(wrist["sum"].as_u64(), Some(pixel_sum));
    assert_eq!(seen["action"]["shape"], serde_json::json!([35, 4, 10]));
    let action_sum: f64 = batches
        .iter()
        .flat_map(|b| {
            list_values(b, "action")
                .values()
                .as_primitive::<Float32Type>()
                .values()
                .to_vec()
        })
        .map(f64::from)
        .sum();
    assert!((seen["action"]["sum"].as_f64().unwrap() - action_sum).abs() < 1e-6 * (1.0 + action_sum.abs()));
    let steps: Vec<serde_json::Value> = batches
        .iter()
        .flat_map(|b| {
            let k = b.column_by_name("noise_step").unwrap().as_primitive::<Int32Type>();
            (0..k.len())
                .map(|i| {
                    if k.is_valid(i) {
                        serde_json::json!(k.value(i))
                    } else {
                        serde_json::Value::Null
                    }
                })
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(seen["noise_steps"], serde_json::Value::Array(steps.clone()));
    assert_eq!(
        seen["noised_rows"].as_u64(),
        Some(steps.iter().filter(|s| !s.is_null()).count() as u64)
    );
    assert_eq!(seen["sample_index"], serde_json::json!((0..35).collect::<Vec<u64>>()));
}

#[test]
fn short_episodes_are_left_out_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let store = touchline_testkit::local_store(dir.path());
    touchline_testkit::runtime(2).block_on(async {
        ingest_into(&store, &["lerobot/v30"]).await;
        let snapshot = store.snapshot(None).await.unwrap();
        // The fixture's episodes have 20 and 15 frames.
        let spec = PairSpec {
            min_dt: 16,
            max_dt: 18,
            ..tacumi_spec()
        };
        let sampler = PairSampler::new(snapshot.clone(), spec.clone()).await.unwrap();
        // 15 frames: no frame has another 16 away, so the episode is left out and reported.
        assert_eq!(sampler.excluded().len(), 1, "{:?}", sampler.excluded());
        assert!(
            sampler.excluded()[0].1.contains("min_dt = 16"),
            "{:?}",
            sampler.excluded()
        );
        let plan = sampler.plan(0).unwrap();
        // 20 frames: only t <= 3 and t >= 16 have a partner 16 away.
        assert_eq!(plan.samples.len(), 8);
        let batch = sampler.batch(&plan, 0..plan.samples.len()).await.unwrap();
        let dts = batch.column_by_name("negative_dt").unwrap().as_primitive::<Int32Type>();
        assert!(
            dts.values().iter().all(|d| d.unsigned_abs() >= 16),
            "{:?}",
            dts.values()
        );
        // Too short for everything: a clear error.
        let none = PairSpec {
            min_dt: 40,
            max_dt: 40,
            ..tacumi_spec()
        };
        let err = PairSampler::new(snapshot, none)
            .await
            .map(|_| ())
            .map_err(|e| touchline_store::error_line(&e))
            .unwrap_err();
        assert!(err.contains("min_dt = 40"), "{err}");
    });
}

#[test]
fn a_joint_space_only_dataset_trains_in_joint_space_and_has_no_pose_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = touchline_testkit::local_store(&store_dir);
    touchline_testkit::runtime(2).block_on(async {
        ingest_into(&store, &["lerobot_bi_arx5"]).await;
        let snapshot = store.snapshot(None).await.unwrap();
        // The fork's hand-guided bi_arx5 recordings are kinesthetic demonstrations.
        let episodes = EpisodeFilter {
            systems: vec![CollectionSystem::Kinesthetic],
            ..EpisodeFilter::default()
        };
        // Relative end-effector actions need poses: refused by name.
        let pose_spec = PairSpec {
            episodes: episodes.clone(),
            force_fields: false,
            min_dt: 2,
            max_dt: 3,
            ..PairSpec::default()
        };
        let err = PairSampler::new(snapshot.clone(), pose_spec.clone()).await.unwrap_err();
        assert!(
            matches!(
                &err,
                TransformError::EpisodeMismatch {
                    field: "end-effector pose",
                    ..
                }
            ),
            "{err:?}"
        );
        // Joint space: the 12 joints and 2 grippers (the paper's 14 values), state and actions.
        let spec = PairSpec {
            action_space: ActionSpace::Joints,
            ..pose_spec
        };
        let sampler = PairSampler::new(snapshot, spec).await.unwrap();
        assert_eq!(sampler.layout().action_dim, 14);
        assert_eq!(sampler.layout().state_dim, 14);
        let plan = sampler.plan(0).unwrap();
        let batch = sampler.batch(&plan, 0..plan.samples.len().min(8)).await.unwrap();
        assert_eq!(
            batch.schema().field_with_name("action").unwrap().metadata()["shape"],
            "[16,14]"
        );
    });
    // The trajectory metrics are of an end-effector path: not available, not invented.
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_touchline"))
        .arg("--store")
        .arg(&store_dir)
        .args(["--json", "quality", "--by", "system"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let group = &report["groups"][0];
    assert_eq!(group["system"], "kinesthetic");
    assert_eq!(group["attempts"], 2);
    assert!(
        group["jerk_rms"].is_null() || group["jerk_rms"].as_f64().is_some_and(f64::is_nan),
        "{group}"
    );
    // Joint-space metrics stand in: the 12 joints' path is there to measure.
    let jerk = group["joint_jerk_rms"].as_f64().unwrap_or(f64::NAN);
    assert!(jerk.is_finite() && jerk > 0.0, "{group}");
    assert!(group["joint_sparc"].as_f64().is_some_and(|s| s < 0.0), "{group}");
    let idle = group["joint_idle_fraction"].as_f64().unwrap_or(f64::NAN);
    assert!((0.0..=1.0).contains(&idle), "{group}");
}

/// The row checksums of every data file (episodes, frames, each media table) recomputed in
/// Python from docs/FORMAT.md's byte encoding with pyarrow and zlib: the format is what the
/// docs say, so other readers can check it.
#[test]
fn pyarrow_recomputes_the_row_checksums_from_the_documented_encoding() {
    let Some(python) = support::python_with(
        "pyarrow, numpy",
        "pyarrow_recomputes_the_row_checksums_from_the_documented_encoding",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let store = store(&root);
    let manifest = touchline_testkit::runtime(2)
        .block_on(store.snapshot(None))
        .unwrap()
        .manifest()
        .clone();
    let files: Vec<(String, u64)> = manifest
        .all_files()
        .map(|(_, f)| (root.join(&f.path).display().to_string(), f.rows))
        .collect();
    assert!(files.len() >= 5, "episodes, frames and media tables: {files:?}");
    let out = std::process::Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/row_checksums.py"))
        .args(files.iter().map(|(path, _)| path))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let seen: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (path, rows) in &files {
        assert_eq!(seen[path]["rows"], *rows, "{path}");
        assert_eq!(seen[path]["mismatches"], 0, "{path}");
        assert_eq!(seen[path]["value_checked"], true, "{path}");
        assert_eq!(seen[path]["value_mismatches"], 0, "{path}");
    }
}
