//! The PyTorch CPM (`clients/python/touchline_client/cpm.py`, from `touchline export cpm`)
//! against burn's on the same weights and inputs, for each way the burn model can be built:
//! a model of an earlier build (one small CNN shared by every stream, or one projection of
//! frozen embeddings), per-stream encoders (the small CNN, a co-trained ResNet18, pooled and
//! patch-token embeddings) with force fields, and pixels without force. Burn's scores and its
//! hand-written guidance gradient (`CpmGuide::score_and_gradient`) must equal PyTorch's
//! forward pass and autograd to 1e-5 (tests/python/cpm_against_burn.py).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, clippy::too_many_lines)]

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use burn::prelude::*;
use touchline_train::{
    BatchSource, CpmConfig, CpmExportSource, CpmGuide, FORCE_FIELD_VALUES, ImageEncoder, Observation, StreamConfig,
    StreamData, StreamInput, TorchTensor, TrainConfig, write_cpm_export, write_safetensors,
};

const BATCH: usize = 3;

/// An interpreter with torch and safetensors: lerobot's venv (.ci/run installs it), else any
/// Python that imports both.
fn torch_python() -> Option<String> {
    if let Ok(python) = std::env::var("TOUCHLINE_LEROBOT_PYTHON") {
        return Some(python);
    }
    touchline_testkit::python_with("torch, safetensors", "tests/cpm_torch.rs")
}

/// `python` with `args` (a script's path or `-m module`, then its arguments) and
/// clients/python on the path.
fn python_output(python: &str, args: &[&std::ffi::OsStr]) -> std::process::Output {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    Command::new(python)
        .args(args)
        .env("PYTHONPATH", root.join("clients/python"))
        .output()
        .unwrap()
}

/// Its standard output, where it succeeds; else the test fails with both outputs.
fn python_stdout(python: &str, args: &[&std::ffi::OsStr]) -> String {
    let output = python_output(python, args);
    assert!(
        output.status.success(),
        "{:?}: {}\n{}",
        args.first(),
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// Runs `tests/python/<script>` with `args` (the test fails where it fails).
fn run_script(python: &str, script: &str, args: &[&Path]) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/python")
        .join(script);
    let mut all = vec![path.as_os_str()];
    all.extend(args.iter().map(|a| a.as_os_str()));
    python_stdout(python, &all);
}

/// The trainer's model as it stands, exported to `out` (no checkpoint behind it).
fn export_trainer(trainer: &touchline_train::Trainer, out: &Path) {
    write_cpm_export(
        &CpmExportSource {
            model: trainer.model(),
            config: trainer.config(),
            normalizer: trainer.normalizer(),
            checkpoint: None,
        },
        out,
    )
    .unwrap();
}

fn base(streams: Vec<StreamConfig>, use_force: bool) -> CpmConfig {
    CpmConfig {
        image_streams: streams.len(),
        n_obs: 2,
        image_side: 32,
        force_sensors: 2,
        use_force,
        horizon: 6,
        action_dim: 5,
        d_model: 24,
        heads: 3,
        layers: 2,
        mlp_ratio: 2,
        embed_dim: 12,
        cnn_channels: [4, 6, 8],
        action_channels: 10,
        resnet18_width: 4,
        streams,
        ..CpmConfig::default()
    }
}

fn stream(name: &str, input: StreamInput) -> StreamConfig {
    StreamConfig {
        name: name.into(),
        input,
        frozen_encoder: None,
    }
}

fn random<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::random(shape, burn::tensor::Distribution::Normal(0.0, 1.0), device)
}

fn values<const D: usize>(name: &str, tensor: &Tensor<D>) -> TorchTensor {
    (
        name.to_owned(),
        tensor.dims().to_vec(),
        tensor.clone().into_data().try_to_vec::<f32>().unwrap(),
    )
}

/// The observation `config` reads, random, with its tensors as the Python side gets them.
fn observation(config: &CpmConfig, device: &Device) -> (Observation, Vec<TorchTensor>) {
    let (n_obs, side) = (config.n_obs, config.image_side);
    let mut tensors = Vec::new();
    let mut obs = Observation {
        images: None,
        embeddings: None,
        streams: Vec::new(),
        force: None,
        batch: BATCH,
    };
    if config.streams.is_empty() {
        if config.embedding_width == 0 {
            let images = random([BATCH * config.image_streams * n_obs, 3, side, side], device);
            tensors.push(values("images", &images));
            obs.images = Some(images);
        } else {
            let embeddings = random([BATCH, config.image_streams * n_obs, config.embedding_width], device);
            tensors.push(values("embeddings", &embeddings));
            obs.embeddings = Some(embeddings);
        }
    }
    for (k, s) in config.streams.iter().enumerate() {
        let name = format!("stream.{k}");
        match s.input {
            StreamInput::Pixels { .. } => {
                let pixels = random([BATCH * n_obs, 3, side, side], device);
                tensors.push(values(&name, &pixels));
                obs.streams.push(StreamData::Pixels(pixels));
            }
            StreamInput::Embeddings { width, tokens } => {
                let embeddings = random([BATCH, n_obs * tokens, width], device);
                tensors.push(values(&name, &embeddings));
                obs.streams.push(StreamData::Embeddings(embeddings));
            }
        }
    }
    if config.use_force && config.force_sensors > 0 {
        let force = random([BATCH, n_obs * config.force_sensors, FORCE_FIELD_VALUES], device).mul_scalar(0.1);
        tensors.push(values("force", &force));
        obs.force = Some(force);
    }
    (obs, tensors)
}

/// Exports a random model of `config`, runs PyTorch on the same inputs, and returns its report.
fn against_torch(python: &str, label: &str, config: CpmConfig, scratch: &Path) -> serde_json::Value {
    let device = Device::flex();
    let model = config.init(&device).unwrap();
    let (obs, mut inputs) = observation(&config, &device);
    let actions = random([BATCH, config.horizon, config.action_dim], &device);
    let flat = actions.clone().into_data().try_to_vec::<f32>().unwrap();
    let guide = CpmGuide::new(&model, &obs, config.horizon, config.action_dim).unwrap();
    let (scores, gradient) = guide.score_and_gradient(&flat).unwrap();
    inputs.push(values("actions", &actions));
    inputs.push(("expected.scores".into(), vec![BATCH], scores));
    inputs.push(("expected.gradient".into(), vec![gradient.len()], gradient));

    let run = TrainConfig {
        cpm: config,
        ..TrainConfig::cpu_small()
    };
    let export = scratch.join(format!("export-{label}"));
    let source = CpmExportSource {
        model: &model,
        config: &run,
        normalizer: None,
        checkpoint: None,
    };
    let written = write_cpm_export(&source, &export).unwrap();
    assert!(
        written.tensors > 0 && written.checkpoint_sha256.is_none(),
        "{written:?}"
    );
    let inputs_path = scratch.join(format!("inputs-{label}.safetensors"));
    write_safetensors(&inputs_path, &inputs, None).unwrap();
    let report_path = scratch.join(format!("report-{label}.json"));
    run_script(python, "cpm_against_burn.py", &[&export, &inputs_path, &report_path]);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    let parameters: usize = model.num_params();
    assert_eq!(report["parameters"], parameters, "{label}: {report}");
    report
}

#[test]
fn the_pytorch_cpm_scores_and_differentiates_as_burn_does_in_every_configuration() {
    let Some(python) = torch_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let pixels = |encoder| StreamInput::Pixels { encoder };
    let configurations = [
        // An earlier build's: one small CNN for both streams, force fields.
        ("legacy-cnn", base(Vec::new(), true)),
        // An earlier build's over frozen embeddings: one shared projection.
        (
            "legacy-embeddings",
            CpmConfig {
                embedding_width: 20,
                ..base(Vec::new(), true)
            },
        ),
        (
            "per-stream",
            base(
                vec![
                    stream("wrist_cam", pixels(ImageEncoder::SmallCnn)),
                    stream("left_tactile", pixels(ImageEncoder::Resnet18)),
                    stream("scene", StreamInput::Embeddings { width: 20, tokens: 1 }),
                    stream("right_tactile", StreamInput::Embeddings { width: 16, tokens: 5 }),
                ],
                true,
            ),
        ),
        (
            "pixels-without-force",
            base(
                vec![
                    stream("wrist_cam", pixels(ImageEncoder::Resnet18)),
                    stream("left_tactile", pixels(ImageEncoder::SmallCnn)),
                ],
                false,
            ),
        ),
    ];
    for (label, mut config) in configurations {
        if config.streams.is_empty() {
            config.image_streams = 2;
        }
        let report = against_torch(&python, label, config, dir.path());
        let (score, gradient) = (
            report["max_score_diff"].as_f64().unwrap(),
            report["max_gradient_diff"].as_f64().unwrap(),
        );
        assert!(score <= 1e-5 && gradient <= 1e-5, "{label}: {report}");
        // A gradient of zeros would match trivially.
        assert!(report["max_gradient"].as_f64().unwrap() > 1e-3, "{label}: {report}");
        eprintln!("{label}: {report}");
    }
}

#[test]
fn an_export_that_does_not_fit_its_configuration_is_refused_naming_the_file() {
    let Some(python) = torch_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let config = base(Vec::new(), true);
    let model = CpmConfig {
        image_streams: 2,
        ..config.clone()
    }
    .init(&device)
    .unwrap();
    // cpm.json says 4 layers; the tensors are of a model with 2.
    let run = TrainConfig {
        cpm: CpmConfig {
            image_streams: 2,
            layers: 4,
            ..config
        },
        ..TrainConfig::cpu_small()
    };
    let export = dir.path().join("export");
    let source = CpmExportSource {
        model: &model,
        config: &run,
        normalizer: None,
        checkpoint: None,
    };
    write_cpm_export(&source, &export).unwrap();
    let output = python_output(
        &python,
        &[
            "-c".as_ref(),
            "import sys; from touchline_client.cpm import Cpm; Cpm.from_export(sys.argv[1])".as_ref(),
            export.as_os_str(),
        ],
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("CpmExportError") && stderr.contains("model.safetensors") && stderr.contains("blocks.2"),
        "{stderr}"
    );
}

/// TouchGuide on lerobot 0.6.1's own loops (tests/python/guidance_check.py): a random
/// Diffusion Policy (DDPM and DDIM) and a flow model integrated by lerobot's `euler_integrate`,
/// guided by an exported CPM that reads the policy's environment state. `k_tg = 0` is the policy
/// bit for bit (chunks and `select_action`), guidance raises the CPM's score, a linear score
/// moves the chunk along its gradient, the flow loop is never guided at t = 1, and a raw chunk
/// scores the same through the policy's lerobot normaliser and the action map.
#[test]
fn touchguide_steers_lerobots_diffusion_policy_and_flow_loop() {
    let Ok(python) = std::env::var("TOUCHLINE_LEROBOT_PYTHON") else {
        touchline_testkit::skipped(
            "tests/cpm_torch.rs guidance",
            "TOUCHLINE_LEROBOT_PYTHON is not set: a Python 3.12 with lerobot 0.6.1 and diffusers (.ci/run installs both)",
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    // A fixed CPM, so that the figures (and the margins the script checks) are the same each run.
    device.seed(29);
    let config = CpmConfig {
        horizon: 8,
        ..base(
            vec![stream("environment", StreamInput::Embeddings { width: 6, tokens: 1 })],
            false,
        )
    };
    let model = config.init(&device).unwrap();
    let mut run = TrainConfig {
        cpm: config,
        ..TrainConfig::cpu_small()
    };
    run.spec.action_space = touchline_transforms::ActionSpace::EeAbsolute;
    let normalizer = touchline_transforms::FittedNormalizer {
        kind: touchline_transforms::Normalizer::MinMax,
        scale: vec![0.8, 1.2, 0.5, 2.0, 1.0],
        offset: vec![0.1, -0.2, 0.0, 0.3, -0.1],
        modes: Vec::new(),
        stats: Vec::new(),
        source: None,
    };
    let export = dir.path().join("export");
    let source = CpmExportSource {
        model: &model,
        config: &run,
        normalizer: Some(&normalizer),
        checkpoint: None,
    };
    write_cpm_export(&source, &export).unwrap();
    let report_path = dir.path().join("guidance.json");
    run_script(&python, "guidance_check.py", &[&export, &report_path]);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    for scheduler in ["DDPM", "DDIM"] {
        let figures = &report[scheduler];
        assert!(
            figures["guided_score_k3"].as_f64().unwrap() > figures["unguided_score"].as_f64().unwrap(),
            "{report}"
        );
    }
    assert_eq!(report["flow"]["gradient_calls_k10"], 9, "{report}");
    eprintln!("guidance: {report}");
}

/// Training where the GPUs are: an exported CPM trained three steps in PyTorch
/// (tests/python/cpm_train_roundtrip.py, touchline's loss checked against burn's first), saved
/// with `Cpm.save_export`, and brought back by `import_cpm`: the checkpoint's scores equal
/// PyTorch's after its training, its step counts the steps taken, and exporting it again gives
/// PyTorch's tensors bit for bit.
#[test]
fn a_cpm_trained_in_pytorch_comes_back_as_a_checkpoint_with_pytorchs_scores() {
    let Some(python) = torch_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    device.seed(31);
    let config = base(
        vec![
            stream(
                "wrist_cam",
                StreamInput::Pixels {
                    encoder: ImageEncoder::SmallCnn,
                },
            ),
            stream("left_tactile", StreamInput::Embeddings { width: 20, tokens: 1 }),
        ],
        true,
    );
    let model = config.init(&device).unwrap();
    let (obs, mut inputs) = observation(&config, &device);
    let actions = random([BATCH, config.horizon, config.action_dim], &device);
    let loss = touchline_train::info_nce(
        model.observe(&obs),
        model.act(actions.clone()),
        model.logit_scale.val(),
        None,
    )
    .loss;
    inputs.push(values("actions", &actions));
    inputs.push(values("expected.loss", &loss));
    let run = TrainConfig {
        cpm: config.clone(),
        ..TrainConfig::cpu_small()
    };
    let export = dir.path().join("export");
    let source = CpmExportSource {
        model: &model,
        config: &run,
        normalizer: None,
        checkpoint: None,
    };
    write_cpm_export(&source, &export).unwrap();
    let inputs_path = dir.path().join("inputs.safetensors");
    write_safetensors(&inputs_path, &inputs, None).unwrap();
    let trained = dir.path().join("trained");
    let report_path = dir.path().join("report.json");
    run_script(
        &python,
        "cpm_train_roundtrip.py",
        &[&export, &inputs_path, &trained, &report_path],
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    assert!(report["loss_diff"].as_f64().unwrap() <= 1e-5, "{report}");

    let checkpoints = dir.path().join("checkpoints");
    let checkpoint = touchline_train::import_cpm(&trained, &checkpoints).unwrap();
    assert!(checkpoint.ends_with("step-00000003"), "{}", checkpoint.display());
    let (imported_config, imported) = touchline_train::load_checkpoint(&checkpoint, &device).unwrap();
    assert_eq!(imported_config.cpm, config);
    let flat = actions.into_data().try_to_vec::<f32>().unwrap();
    let guide = CpmGuide::new(&imported, &obs, config.horizon, config.action_dim).unwrap();
    let (scores, _) = guide.score_and_gradient(&flat).unwrap();
    let theirs: Vec<f64> = report["scores"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let worst = scores
        .iter()
        .zip(&theirs)
        .map(|(a, b)| (f64::from(*a) - b).abs())
        .fold(0.0, f64::max);
    assert!(worst <= 1e-5, "scores {scores:?} against PyTorch's {theirs:?}");
    // The model changed in PyTorch (the scores are not the exported model's).
    let before = CpmGuide::new(&model, &obs, config.horizon, config.action_dim)
        .unwrap()
        .score_and_gradient(&flat)
        .unwrap()
        .0;
    assert_ne!(before, scores);
    let again = dir.path().join("again");
    touchline_train::export_cpm(&checkpoint, &again).unwrap();
    let (ours, pytorch) = (
        touchline_train::WeightFile::open(&again.join("model.safetensors")).unwrap(),
        touchline_train::WeightFile::open(&trained.join("model.safetensors")).unwrap(),
    );
    let mut names: Vec<&str> = ours.names().collect();
    names.sort_unstable();
    let mut theirs_names: Vec<&str> = pytorch.names().collect();
    theirs_names.sort_unstable();
    assert_eq!(names, theirs_names);
    for name in names {
        assert_eq!(ours.get(name), pytorch.get(name), "{name}");
    }
    // A second import into the same folder is refused, naming the checkpoint.
    let err = touchline_train::import_cpm(&trained, &checkpoints).unwrap_err();
    assert!(err.to_string().contains("step-00000003"), "{err}");
}

/// The rows of `table` for `frames` of `episode`, flat.
fn table_rows(
    runtime: &tokio::runtime::Runtime,
    store: &touchline_store::Store,
    table: &touchline_store::TableName,
    requests: &[(touchline_store::EpisodeId, touchline_store::FrameIndex)],
) -> Vec<f32> {
    use touchline_store::arrow::array::AsArray;
    use touchline_store::arrow::datatypes::Float32Type;
    let rows = runtime
        .block_on(async {
            store
                .snapshot(None)
                .await
                .unwrap()
                .take_columns(table, requests, &["embedding"])
                .await
        })
        .unwrap();
    rows.iter()
        .flat_map(|row| {
            let list = row
                .as_ref()
                .unwrap()
                .column_by_name("embedding")
                .unwrap()
                .as_list::<i32>()
                .value(0);
            list.as_primitive::<Float32Type>().values().to_vec()
        })
        .collect()
}

fn pixels_tensor(name: &str, shape: Vec<usize>, bytes: &[u8]) -> TorchTensor {
    (name.to_owned(), shape, bytes.iter().map(|&b| f32::from(b)).collect())
}

/// A CPM trained on frozen DINOv2 and ResNet18 embeddings records which weights made them;
/// in PyTorch (`touchline_client.encoders`), a sensor's image goes through the training copy's
/// resize, `touchline embed`'s resize and the same encoder to the vector the store holds, and
/// the observation encoded from images is the one encoded from the stored embeddings.
#[test]
fn frozen_encoders_in_pytorch_embed_sensor_images_as_the_store_did() {
    use touchline_store::arrow::array::AsArray;
    use touchline_store::arrow::datatypes::UInt32Type;
    use touchline_store::{EpisodeId, FrameIndex, StreamName, TableName};
    let Some(python) = torch_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let runtime = touchline_testkit::runtime(2);
    let store = runtime.block_on(support::lerobot_store(&dir.path().join("store")));
    // torchvision's ResNet18 (random weights, a fixed seed), saved as a lab saves a state dict.
    let resnet = dir.path().join("resnet18.safetensors");
    run_script(&python, "frozen_encoders.py", &[Path::new("resnet"), &resnet]);
    let dinov2 = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("train/fixtures/dinov2_tiny");
    let device = Device::flex();
    let tiny = touchline_train::FrozenEncoder::open(&format!("dinov2:{}", dinov2.display()), 56, &device)
        .unwrap()
        .with_patch_grid(2)
        .unwrap();
    let rn = touchline_train::FrozenEncoder::open(&format!("resnet18:{}", resnet.display()), 64, &device)
        .unwrap()
        .with_patch_grid(2)
        .unwrap();
    let snapshot = runtime.block_on(store.snapshot(None)).unwrap();
    let streams = snapshot.media_streams();
    assert_eq!(streams.len(), 2, "{streams:?}");
    let names = [StreamName::new("tiny").unwrap(), StreamName::new("rn").unwrap()];
    for ((encoder, name), stream) in [&tiny, &rn].into_iter().zip(&names).zip(&streams) {
        runtime
            .block_on(touchline_train::embed_store(
                &store,
                encoder,
                name,
                std::slice::from_ref(stream),
                8,
                &device,
            ))
            .unwrap();
    }

    // A run on those embeddings: its configuration names each stream's encoder.
    let mut config = TrainConfig::cpu_small();
    config.spec.embeddings = Some(touchline_transforms::EmbeddingChoice::PerStream(
        streams.iter().cloned().zip(names.iter().cloned()).collect(),
    ));
    config.spec.image_side = None;
    config.spec.batch_size = 6;
    config.spec.group_size = 3;
    config.spec.chunk.n_obs_steps = 2;
    config.cpm.d_model = 24;
    config.cpm.heads = 2;
    config.cpm.embed_dim = 12;
    let mut source = touchline_train::LocalSource::new(&store, None, config.spec.clone()).unwrap();
    let batch = source.epoch(0, 0).unwrap().next().unwrap().unwrap();
    let trainer = touchline_train::Trainer::new(config, &mut source, device.clone()).unwrap();
    let recorded: Vec<_> = trainer
        .config()
        .cpm
        .streams
        .iter()
        .map(|s| s.frozen_encoder.clone())
        .collect();
    assert_eq!(recorded.len(), 2);
    for (info, encoder) in recorded.iter().zip([&tiny, &rn]) {
        let info = info.as_ref().expect("the stream's encoder is recorded");
        assert_eq!(
            (&info.kind, &info.weights_sha256, info.side, info.grid, info.input_side),
            (
                &encoder.kind,
                &encoder.weights_sha256,
                encoder.side,
                encoder.grid,
                Some(224)
            ),
        );
    }
    let export = dir.path().join("export");
    export_trainer(&trainer, &export);

    let mut inputs: Vec<TorchTensor> = Vec::new();
    // Sensor images of sizes ingest meets (a portrait tactile image, a camera frame, one
    // already at the store's side): the training copy as ingest makes it, and each encoder's
    // embedding of that copy as `touchline embed` makes it.
    for (k, (w, h)) in [(40u32, 70u32), (320, 240), (224, 224)].into_iter().enumerate() {
        let raw = touchline_testkit::noise(100 + k as u64, (w * h * 3) as usize);
        let raw: Vec<u8> = raw
            .iter()
            .enumerate()
            .map(|(i, v)| (v / 4).wrapping_add(((i / 3) as u32 % w * 255 / w) as u8 / 2))
            .collect();
        inputs.push(pixels_tensor(
            &format!("raw.{k}"),
            vec![h as usize, w as usize, 3],
            &raw,
        ));
        let copy = touchline_video::resize_rgb(&mut touchline_video::Resizer::new(), w, h, &raw, 224, 224).unwrap();
        inputs.push(pixels_tensor(&format!("raw.{k}.copy"), vec![224, 224, 3], &copy));
        let image = touchline_store::RgbImage::new(224, 224, copy).unwrap();
        for (encoder, stream) in [&tiny, &rn].into_iter().zip(&streams) {
            let values = encoder.embed(&[&image], &device).unwrap();
            inputs.push((
                format!("raw.{k}.{stream}"),
                vec![encoder.tokens(), encoder.width()],
                values,
            ));
        }
    }
    // The first batch: per sample and step, the stored image of each stream and the row of
    // its embeddings table (what the batch serves).
    let episodes = batch.column_by_name("episode_id").unwrap().as_string::<i32>();
    let obs_frames = batch
        .column_by_name("observation.frame_index")
        .unwrap()
        .as_fixed_size_list();
    let requests: Vec<(EpisodeId, FrameIndex)> = (0..batch.num_rows())
        .flat_map(|row| {
            let frames = obs_frames.value(row);
            let frames: Vec<u32> = frames.as_primitive::<UInt32Type>().values().to_vec();
            let id = EpisodeId::new(episodes.value(row)).unwrap();
            frames.into_iter().map(move |f| (id.clone(), FrameIndex(f)))
        })
        .collect();
    for ((stream, name), encoder) in streams.iter().zip(&names).zip([&tiny, &rn]) {
        let mut pixels = Vec::new();
        for (id, frame) in &requests {
            let media = runtime.block_on(snapshot.media(stream, id)).unwrap();
            let record = media.iter().find(|m| m.index == *frame).unwrap();
            pixels.extend_from_slice(record.image.pixels());
        }
        let n = requests.len();
        inputs.push(pixels_tensor(
            &format!("stored.{stream}"),
            vec![n, 224, 224, 3],
            &pixels,
        ));
        let table = TableName::Embeddings {
            stream: stream.clone(),
            encoder: name.clone(),
        };
        inputs.push((
            format!("table.{stream}"),
            vec![n, encoder.tokens(), encoder.width()],
            table_rows(&runtime, &store, &table, &requests),
        ));
    }
    if let Some(force) = batch.column_by_name("observation.force_fields") {
        use touchline_store::arrow::array::Array;
        let force = force.as_fixed_size_list();
        let values = force
            .values()
            .as_primitive::<touchline_store::arrow::datatypes::Float32Type>();
        let per_row = force.value_length() as usize;
        inputs.push((
            "force".into(),
            vec![force.len(), per_row / FORCE_FIELD_VALUES, FORCE_FIELD_VALUES],
            values.values()[..force.len() * per_row].to_vec(),
        ));
    }
    let inputs_path = dir.path().join("inputs.safetensors");
    write_safetensors(&inputs_path, &inputs, None).unwrap();
    let report = dir.path().join("report.json");
    run_script(
        &python,
        "frozen_encoders.py",
        &[Path::new("check"), &export, &inputs_path, &dinov2, &resnet, &report],
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    eprintln!("frozen encoders in PyTorch against the store: {report}");
    assert_eq!(report["copies_equal"], 3, "{report}");
    for key in ["raw_embeddings", "stored_embeddings", "observation"] {
        let worst = report[key].as_f64().unwrap();
        assert!(worst <= 1e-4, "{key}: {worst} ({report})");
    }
    let refused = report["wrong_weights"].as_str().unwrap();
    assert!(
        refused.contains(&rn.weights_sha256) && refused.contains(streams[1].as_str()),
        "{refused}"
    );
}

/// `python -m touchline_client.training` over a live server's batch stream takes the burn
/// trainer's steps: the same batches (the export's spec: its training split, its normaliser,
/// the noise tied to the run), the same loss, AdamW, warm-up and cosine, per-parameter
/// clipping and temperature clamp; its losses and learning rates are burn's step by step,
/// and its validation is burn's.
#[test]
fn pytorch_training_over_the_batch_stream_takes_the_burn_trainers_steps() {
    let Some(python) = torch_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let runtime = touchline_testkit::runtime(2);
    let store = runtime.block_on(support::lerobot_store(&dir.path().join("store")));
    let mut config = TrainConfig {
        epochs: 3,
        steps_per_epoch: Some(3),
        warmup_ratio: 0.34,
        grad_clip_norm: Some(0.05),
        weight_decay: 0.01,
        ..TrainConfig::cpu_small()
    };
    config.spec.batch_size = 8;
    config.spec.group_size = 2;
    config.spec.episodes.holdout = Some(touchline_transforms::Holdout {
        fraction: 0.5,
        part: touchline_transforms::SplitPart::Train,
    });
    config.cpm.d_model = 24;
    config.cpm.heads = 2;
    config.cpm.embed_dim = 12;
    config.cpm.cnn_channels = [4, 6, 8];
    // As `train_cpm` does before it opens the source: the noise ramps over this run's epochs.
    config.tie_noise_to_run();
    let device = Device::flex().autodiff();
    let mut source = touchline_train::LocalSource::new(&store, None, config.spec.clone()).unwrap();
    let mut trainer = touchline_train::Trainer::new(config, &mut source, device).unwrap();
    let export = dir.path().join("init");
    export_trainer(&trainer, &export);
    let per_epoch = trainer.state().steps_per_epoch as usize;
    assert!(per_epoch >= 2, "{per_epoch} steps per epoch");
    let mut burn_steps = Vec::new();
    for epoch in 0..3 {
        let batches: Vec<_> = source.epoch(epoch, 0).unwrap().take(per_epoch).collect();
        for batch in batches {
            burn_steps.push(trainer.step(&batch.unwrap()).unwrap());
        }
    }
    let mut validation_spec = trainer.config().spec.clone();
    validation_spec.episodes.holdout = Some(touchline_transforms::Holdout {
        fraction: 0.5,
        part: touchline_transforms::SplitPart::Validation,
    });
    validation_spec.noise.max_fraction = 0.0;
    let mut validation = touchline_train::LocalSource::new(&store, None, validation_spec).unwrap();
    let burn_validation = trainer.validate(&mut validation).unwrap();

    let (_, server) = runtime.block_on(support::serve_fresh(&store, dir.path(), "sqlite", Default::default()));
    let trained = dir.path().join("trained");
    let metrics = dir.path().join("metrics.jsonl");
    python_stdout(
        &python,
        &[
            "-m".as_ref(),
            "touchline_client.training".as_ref(),
            "--url".as_ref(),
            server.base.as_ref(),
            "--token".as_ref(),
            server.tokens.reader.as_ref(),
            "--export".as_ref(),
            export.as_os_str(),
            "--out".as_ref(),
            trained.as_os_str(),
            "--metrics".as_ref(),
            metrics.as_os_str(),
            "--device".as_ref(),
            "cpu".as_ref(),
        ],
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&metrics)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let torch_steps: Vec<&serde_json::Value> = lines.iter().filter(|m| m["kind"] == "train").collect();
    assert_eq!(torch_steps.len(), burn_steps.len(), "{lines:?}");
    let worst = burn_steps
        .iter()
        .zip(&torch_steps)
        .map(|(ours, theirs)| (ours.loss - theirs["loss"].as_f64().unwrap()).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "PyTorch training against burn's: largest loss difference {worst:.2e} over {} steps",
        burn_steps.len()
    );
    for (ours, theirs) in burn_steps.iter().zip(&torch_steps) {
        let (loss, lr) = (theirs["loss"].as_f64().unwrap(), theirs["lr"].as_f64().unwrap());
        assert!(
            (ours.loss - loss).abs() <= 1e-4,
            "step {}: burn {} PyTorch {loss}",
            ours.step,
            ours.loss
        );
        assert!(
            (ours.lr.unwrap() - lr).abs() <= 1e-12,
            "step {}: lr {:?} against {lr}",
            ours.step,
            ours.lr
        );
    }
    // The schedule warmed up and decayed; the clipping and the steps moved the loss.
    let lrs: Vec<f64> = burn_steps.iter().map(|m| m.lr.unwrap()).collect();
    assert!(lrs[0] == 0.0 && lrs[1] > 0.0 && lrs[lrs.len() - 1] < lrs[2], "{lrs:?}");
    assert_ne!(burn_steps[0].loss, burn_steps[burn_steps.len() - 1].loss);
    let validations: Vec<&serde_json::Value> = lines.iter().filter(|m| m["kind"] == "validation").collect();
    assert_eq!(validations.len(), 3, "one validation per epoch: {lines:?}");
    let last = validations[2]["loss"].as_f64().unwrap();
    eprintln!("validation loss: burn {} PyTorch {last}", burn_validation.loss);
    assert!(
        (last - burn_validation.loss).abs() <= 1e-4,
        "validation loss: burn {} PyTorch {last}",
        burn_validation.loss
    );
    // The trained model comes back as a checkpoint of the run's step count.
    let checkpoint = touchline_train::import_cpm(&trained, &dir.path().join("checkpoints")).unwrap();
    assert!(
        checkpoint.ends_with(format!("step-{:08}", burn_steps.len())),
        "{}",
        checkpoint.display()
    );
}

/// An interpreter with lerobot (its datasets and Diffusion Policy): lerobot's venv.
fn lerobot_python(test: &str) -> Option<String> {
    if let Ok(python) = std::env::var("TOUCHLINE_LEROBOT_PYTHON") {
        return Some(python);
    }
    touchline_testkit::python_with("lerobot, safetensors", test)
}

/// Issue 29's task-level check: contact that only one of two visually identical motions
/// makes (tests/python/contact_choice.py writes the demonstrations with lerobot). The
/// demonstrations go +y or -y from the same still start, half each way; only the tactile
/// force field says which way the object is. A Diffusion Policy trained briefly on the
/// exported demonstrations (camera and state, no touch) cannot tell; guided by a CPM trained
/// by touchline on the same store (in the policy's normalised action space, reading the force
/// field), it chooses chunks nearer the recorded motion on held-out episodes.
#[test]
fn guidance_chooses_the_motion_whose_contact_the_policy_cannot_see() {
    let test = "guidance_chooses_the_motion_whose_contact_the_policy_cannot_see";
    let Some(python) = lerobot_python(test) else { return };
    let dir = tempfile::tempdir().unwrap();
    let (train, held_out) = (dir.path().join("train"), dir.path().join("held_out"));
    run_script(
        &python,
        "contact_choice.py",
        &[Path::new("dataset"), &train, Path::new("16"), Path::new("1")],
    );
    run_script(
        &python,
        "contact_choice.py",
        &[Path::new("dataset"), &held_out, Path::new("6"), Path::new("2")],
    );
    let runtime = touchline_testkit::runtime(2);
    let store = runtime.block_on(async {
        let store = support::new_store(&dir.path().join("store")).await;
        support::ingest(&store, &train).await;
        store
    });
    let exported = dir.path().join("export");
    let snapshot = runtime.block_on(store.snapshot(None)).unwrap();
    let options = touchline_export::ExportOptions {
        out: exported.clone(),
        ..Default::default()
    };
    runtime
        .block_on(touchline_export::export_lerobot(&snapshot, &options, &|_, _| {}))
        .unwrap();

    // The CPM: the camera through the small CNN, the force field, 8-step chunks of the absolute
    // TCP pose in the policy's MIN_MAX space (the export's own statistics).
    let mut config = TrainConfig {
        epochs: 30,
        steps_per_epoch: None,
        validation_fraction: 0.0,
        lr: 1e-3,
        policy_normalizer: Some(touchline_train::PolicyNormalizer {
            format: touchline_train::PolicyStatsFormat::Lerobot,
            path: exported.join("meta/stats.json"),
            feature: Some("action".into()),
            mode: touchline_transforms::LerobotMode::MinMax,
            gripper_unit_m: Some(touchline_ingest::XENSE_FLARE_FULL_OPENING_M),
        }),
        ..TrainConfig::cpu_small()
    };
    config.spec.action_space = touchline_transforms::ActionSpace::EeAbsolute;
    config.spec.chunk.n_obs_steps = 2;
    config.spec.chunk.horizon = 8;
    config.spec.batch_size = 16;
    config.spec.group_size = 2;
    let run = dir.path().join("run");
    touchline_train::train_cpm(
        &touchline_train::Batches::Store(store.clone()),
        config,
        touchline_train::RunPlan {
            out: &run,
            resume: None,
            max_steps: None,
        },
        &mut |_| {},
    )
    .unwrap();
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    let cpm = dir.path().join("cpm");
    touchline_train::export_cpm(&run.join("checkpoints").join(latest.trim()), &cpm).unwrap();

    let report = dir.path().join("report.json");
    run_script(
        &python,
        "contact_choice.py",
        &[Path::new("evaluate"), &exported, &held_out, &cpm, &report],
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let figure = |key: &str| report[key].as_f64().unwrap();
    eprintln!(
        "contact choice over {} held-out episodes: CPM prefers the recorded chunk to its mirror {:.2} \
         (margin {:.3}); mean |y - recorded| unguided {:.4} m, guided {:.4} m; right side unguided {:.2}, \
         guided {:.2}; CPM score unguided {:.3}, guided {:.3}",
        report["episodes"].as_array().unwrap().len(),
        figure("cpm_prefers_recorded"),
        figure("cpm_margin"),
        figure("unguided_distance_m"),
        figure("guided_distance_m"),
        figure("unguided_right_side"),
        figure("guided_right_side"),
        figure("unguided_score"),
        figure("guided_score"),
    );
    // The CPM tells the sides apart on every held-out episode (the recorded chunk scores above
    // its mirror image), and the guided chunks are nearer the recorded motion. Which side a
    // chunk ends on is reported, not asserted: guiding the last 5 of 10 steps refines a chunk
    // more than it turns it (the side is settled in the early, unguided steps).
    assert_eq!(figure("cpm_prefers_recorded"), 1.0, "{report}");
    assert!(figure("guided_distance_m") < figure("unguided_distance_m"), "{report}");

    // The example a lab runs on its own exported dataset and CPM (briefly: the check above is
    // the measurement): one line per predicted chunk, then the means.
    let example = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("clients/python/examples/touchguide_episode.py");
    let mut args = vec![
        example.as_os_str(),
        "--dataset".as_ref(),
        exported.as_os_str(),
        "--cpm".as_ref(),
    ];
    args.push(cpm.as_os_str());
    for arg in ["--episode", "1", "--train-steps", "10", "--draws", "2"] {
        args.push(arg.as_ref());
    }
    let stdout = python_stdout(&python, &args);
    let lines: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let summary = lines.last().unwrap();
    // 24 frames, a chunk every 8 from frame 1: frames 1, 9 and 17.
    assert_eq!(summary["chunks"], 3, "{stdout}");
    assert_eq!(lines.len(), 4, "{stdout}");
    for key in [
        "mean_unguided_score",
        "mean_guided_score",
        "mean_unguided_distance",
        "mean_guided_distance",
    ] {
        assert!(summary[key].as_f64().unwrap().is_finite(), "{key}: {stdout}");
    }
}
