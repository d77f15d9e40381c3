//! The PyTorch CPM (`clients/python/touchline_client/cpm.py`, from `touchline export cpm`)
//! against burn's on the same weights and inputs, for each way the burn model can be built:
//! a model of an earlier build (one small CNN shared by every stream, or one projection of
//! frozen embeddings), per-stream encoders (the small CNN, a co-trained ResNet18, pooled and
//! patch-token embeddings) with force fields, and pixels without force. Burn's scores and its
//! hand-written guidance gradient (`CpmGuide::score_and_gradient`) must equal PyTorch's
//! forward pass and autograd to 1e-5 (tests/python/cpm_against_burn.py).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;

use burn::prelude::*;
use touchline_train::{
    CpmConfig, CpmExportSource, CpmGuide, FORCE_FIELD_VALUES, ImageEncoder, Observation, StreamConfig, StreamData,
    StreamInput, TorchTensor, TrainConfig, write_cpm_export, write_safetensors,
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

/// Runs `tests/python/<script>` with `args` and clients/python on the path; fails the test
/// with its output where it fails.
fn run_script(python: &str, script: &str, args: &[&Path]) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let output = Command::new(python)
        .arg(root.join("tests/python").join(script))
        .args(args)
        .env("PYTHONPATH", root.join("clients/python"))
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{script}: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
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
    let output = Command::new(&python)
        .args([
            "-c",
            "import sys; from touchline_client.cpm import Cpm; Cpm.from_export(sys.argv[1])",
        ])
        .arg(&export)
        .env(
            "PYTHONPATH",
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("clients/python"),
        )
        .output()
        .unwrap();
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
