//! The Contact Physical Model of TouchGuide in burn, and the guidance of the paper's Alg. 1.
//!
//! [`Cpm`] scores how well an action chunk fits the visuo-tactile observation around it
//! (`s = O_t . a_t`); it is trained with the symmetric InfoNCE loss ([`info_nce`]) on the pair
//! batches of `touchline_transforms::PairSampler`. At inference the gradient of the score with
//! respect to the noisy action steers a diffusion or flow-matching policy
//! ([`guide_epsilon`], [`guide_velocity`], on the steps [`guided_steps`] selects).
//! Everything runs on burn's pure-Rust CPU backend (`Device::flex()`).
//!
//! ```
//! use burn::prelude::*;
//! use touchline_train::{CpmConfig, Observation};
//!
//! let device = Device::flex();
//! let config = CpmConfig { image_streams: 0, force_sensors: 1, horizon: 4, action_dim: 2,
//!     d_model: 16, embed_dim: 8, action_channels: 8, ..CpmConfig::default() };
//! let cpm = config.init(&device).unwrap();
//! let obs = Observation { images: None, embeddings: None, streams: Vec::new(), force: Some(Tensor::zeros([3, 2, 2100], &device)), batch: 3 };
//! let scores = cpm.score(&obs, Tensor::zeros([3, 4, 2], &device));
//! assert_eq!(scores.dims(), [3]);
//! // Scores are cosine similarities.
//! assert!(scores.into_data().try_to_vec::<f32>().unwrap().iter().all(|s| s.abs() <= 1.0 + 1e-6));
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod action_grad;
mod batch;
mod cpm;
mod cpm_export;
mod cpm_import;
mod dinov2;
mod embed;
mod error;
mod guidance;
mod http_source;
mod lineage;
mod nn;
mod resnet;
mod run;
mod sampling;
mod scores;
mod source;
mod trainer;
mod weights;

pub use batch::{ActionColumn, TrainBatch, embedding_columns, image_columns, near_frame_mask};
pub use cpm::{
    ActionEncoder, ContrastiveOutput, Cpm, CpmConfig, FORCE_FIELD_VALUES, ForceEncoder, ImageEncoder, Observation,
    SmallCnn, StreamConfig, StreamData, StreamEncoder, StreamInput, info_nce, retrieval_accuracy,
};
pub use cpm_export::{
    CPM_CONFIG_FILE, CPM_EXPORT_VERSION, CPM_WEIGHTS_FILE, CheckpointIdentity, CpmExport, CpmExportSource, export_cpm,
    write_cpm_export,
};
pub use cpm_import::{import_cpm, load_checkpoint};
pub use dinov2::{Dinov2, Dinov2Config, Dinov2Output, Embeddings, Encoder, HfDinov2Naming, PatchEmbeddings};
pub use embed::{EMBEDDINGS_ATTACHMENT, EmbedReport, EmbeddingsInfo, FrozenEncoder, embed_store};
pub use error::{Result, TrainError};
pub use guidance::{GuidanceError, GuidanceSteps, Sampler, SamplingStep, guide_epsilon, guide_velocity, guided_steps};
pub use http_source::HttpSource;
pub use lineage::{ArtifactLineage, artifact_lineage};
pub use nn::{
    Attention, Block, BlockShape, IMAGENET_MEAN, IMAGENET_STD, LayerScale, Mlp, images_to_tensor, l2_normalize,
};
pub use resnet::{BasicBlock, Downsample, ResNet18, ResNetOutput, TorchvisionNaming};
pub use run::{Batches, RunEvent, RunPlan, score_checkpoint, score_checkpoint_in_memory, train_cpm};
pub use sampling::{
    BasePolicy, CpmGuide, FeasibilityGradient, Guidance, PolicyChunk, SampleShape, ToyGmmPolicy, ddpm_step, sample,
};
pub use scores::{EpisodeScores, ScoreReport, ScoreWindow, episode_scores, score_store, window_offsets};
pub use source::{FRAME_CACHE_BYTES, LocalSource};
pub use trainer::{
    BatchSource, CheckpointMeta, Metrics, PolicyNormalizer, PolicyStatsFormat, TrainConfig, TrainState, Trainer,
    fit_to_batch, learning_rate,
};
pub use weights::{Naming, SamePaths, TorchTensor, WeightFile, torch_tensors, write_safetensors};

#[cfg(test)]
mod tests {
    use std::path::Path;

    use burn::prelude::*;

    use super::*;

    fn fixture() -> WeightFile {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/cpm_reference.safetensors");
        WeightFile::open(&path).unwrap()
    }

    fn values(file: &WeightFile, name: &str) -> (Vec<usize>, Vec<f32>) {
        let (shape, values) = file.get(name).unwrap_or_else(|| panic!("fixture lacks {name}"));
        (shape.to_vec(), values.to_vec())
    }

    fn assert_close(name: &str, got: &[f32], expected: &[f32], tolerance: f32) {
        assert_eq!(got.len(), expected.len(), "{name}: length");
        let worst = got
            .iter()
            .zip(expected)
            .map(|(g, e)| (g - e).abs())
            .fold(0f32, f32::max);
        assert!(worst <= tolerance, "{name}: max abs difference {worst} > {tolerance}");
    }

    /// The configuration `fixtures/cpm_reference.py` builds.
    fn reference_config() -> CpmConfig {
        CpmConfig {
            image_streams: 2,
            n_obs: 2,
            image_side: 16,
            force_sensors: 1,
            use_force: true,
            horizon: 8,
            action_dim: 4,
            d_model: 32,
            heads: 4,
            layers: 2,
            mlp_ratio: 4,
            embed_dim: 16,
            cnn_channels: [8, 16, 32],
            embedding_width: 0,
            action_channels: 16,
            init_temperature: 0.07,
            max_logit_scale: 100.0,
            // The reference's layout: one small CNN shared by both streams.
            ..CpmConfig::default()
        }
    }

    fn reference_inputs(file: &WeightFile, device: &Device) -> (Observation, Tensor<3>, Tensor<2, Bool>) {
        let (shape, pixels) = values(file, "input.images");
        let pixels: Vec<u8> = pixels.iter().map(|&v| v as u8).collect();
        let [b, streams, n_obs, side] = [shape[0], shape[1], shape[2], shape[3]];
        let images = images_to_tensor(&pixels, b * streams * n_obs, side, side, device);
        let (_, force) = values(file, "input.force");
        let force = Tensor::from_data(TensorData::new(force, [b, 2, FORCE_FIELD_VALUES]), device);
        let (ashape, actions) = values(file, "input.actions");
        let actions = Tensor::from_data(TensorData::new(actions, [ashape[0], ashape[1], ashape[2]]), device);
        let (_, mask) = values(file, "input.mask");
        let mask = Tensor::<2>::from_data(TensorData::new(mask, [b, b]), device).greater_elem(0.5);
        let obs = Observation {
            images: Some(images),
            embeddings: None,
            streams: Vec::new(),
            force: Some(force),
            batch: b,
        };
        (obs, actions, mask)
    }

    #[test]
    fn a_model_written_as_a_torch_state_dict_is_pytorchs_own_and_loads_back() {
        let file = fixture();
        let device = Device::flex();
        let naming = SamePaths {
            prefix: "weight.".into(),
        };
        let model = file.load(reference_config().init(&device).unwrap(), &naming).unwrap();
        let tensors = torch_tensors(&model, &naming).unwrap();
        // Every parameter, under PyTorch's name and in its layout, with PyTorch's values.
        let mut names: Vec<&str> = tensors.iter().map(|(n, _, _)| n.as_str()).collect();
        let mut torch: Vec<&str> = file.names().filter(|n| n.starts_with("weight.")).collect();
        names.sort_unstable();
        torch.sort_unstable();
        assert_eq!(names, torch);
        for (name, shape, got) in &tensors {
            let (want_shape, want) = values(&file, name);
            assert_eq!((shape, got), (&want_shape, &want), "{name}");
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let meta = std::collections::HashMap::from([("format".to_owned(), "pt".to_owned())]);
        write_safetensors(&path, &tensors, Some(meta)).unwrap();
        let written = WeightFile::open(&path).unwrap();
        let again = written
            .load(reference_config().init(&device).unwrap(), &naming)
            .unwrap();
        assert_eq!(torch_tensors(&again, &naming).unwrap(), tensors);
    }

    #[test]
    fn the_cpm_matches_pytorch_on_the_same_weights_and_inputs() {
        let file = fixture();
        let device = Device::flex().autodiff();
        let model = reference_config().init(&device).unwrap();
        let naming = SamePaths {
            prefix: "weight.".into(),
        };
        let model = file.load(model, &naming).unwrap();
        let (obs, actions, mask) = reference_inputs(&file, &device);
        let actions = actions.require_grad();

        let o = model.observe(&obs);
        let a = model.act(actions.clone());
        let out = info_nce(o.clone(), a.clone(), model.logit_scale.val(), Some(mask));
        let check = |name: &str, tensor: Tensor<2>| {
            let got = tensor.into_data().try_to_vec::<f32>().unwrap();
            assert_close(name, &got, &values(&file, name).1, 1e-5);
        };
        check("expected.observation", o);
        check("expected.action", a);
        check("expected.scores", out.similarity.clone());
        let loss = out.loss.clone().into_data().try_to_vec::<f32>().unwrap();
        assert_close("expected.loss", &loss, &values(&file, "expected.loss").1, 1e-5);

        let grads = out.loss.backward();
        let grad_actions = actions.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert_close(
            "expected.grad_actions_loss",
            &grad_actions,
            &values(&file, "expected.grad_actions_loss").1,
            1e-5,
        );
        let params = burn::optim::GradientsParams::from_grads(grads, &model);
        fn grad<const D: usize>(
            params: &burn::optim::GradientsParams,
            p: &burn::module::Param<Tensor<D>>,
        ) -> Tensor<D> {
            params.get::<D>(p.id).unwrap()
        }
        let vec = |t: Tensor<1>| t.into_data().try_to_vec::<f32>().unwrap();
        let image = model.image.as_ref().unwrap();
        let force = model.force.as_ref().unwrap();
        let param_grads: [(&str, Vec<f32>); 7] = [
            ("logit_scale", vec(grad(&params, &model.logit_scale))),
            // burn holds Linear weights [in, out]; PyTorch [out, in].
            (
                "blocks.0.attn.query.weight",
                vec(grad(&params, &model.blocks[0].attn.query.weight)
                    .transpose()
                    .flatten(0, 1)),
            ),
            (
                "blocks.1.norm2.weight",
                vec(grad(&params, &model.blocks[1].norm2.gamma)),
            ),
            (
                "action.conv1.weight",
                vec(grad(&params, &model.action.conv1.weight).flatten(0, 2)),
            ),
            (
                "image.conv1.weight",
                vec(grad(&params, &image.conv1.weight).flatten(0, 3)),
            ),
            ("force.fc1.bias", vec(grad(&params, force.fc1.bias.as_ref().unwrap()))),
            ("pos", vec(grad(&params, &model.pos).flatten(0, 2))),
        ];
        for (name, got) in param_grads {
            let key = format!("expected.grad.{name}");
            assert_close(&key, &got, &values(&file, &key).1, 1e-5);
        }
    }

    #[test]
    fn the_guidance_gradient_matches_pytorch() {
        let file = fixture();
        let device = Device::flex().autodiff();
        let model = reference_config().init(&device).unwrap();
        let model = file
            .load(
                model,
                &SamePaths {
                    prefix: "weight.".into(),
                },
            )
            .unwrap();
        let (obs, _, _) = reference_inputs(&file, &device);
        let (_, actions) = values(&file, "input.actions");
        let guide = CpmGuide::new(&model, &obs, 8, 4).unwrap();
        let (_, expected_scores) = values(&file, "expected.scores");
        let diagonal: Vec<f32> = (0..6).map(|i| expected_scores[i * 6 + i]).collect();
        // The hand-written gradient and burn's autodiff of it, both against PyTorch.
        for (path, (scores, gradient)) in [
            ("by hand", guide.score_and_gradient(&actions).unwrap()),
            ("autodiff", guide.score_and_gradient_autodiff(&actions).unwrap()),
        ] {
            assert_close(&format!("diagonal scores ({path})"), &scores, &diagonal, 1e-5);
            assert_close(
                &format!("expected.grad_actions_score ({path})"),
                &gradient,
                &values(&file, "expected.grad_actions_score").1,
                1e-5,
            );
        }
        // Away from the fixture's inputs too: the two paths agree on other chunks.
        let shifted: Vec<f32> = actions
            .iter()
            .enumerate()
            .map(|(i, a)| a * 1.7 + (i as f32 * 0.31).sin())
            .collect();
        let (hand, auto) = (
            guide.score_and_gradient(&shifted).unwrap(),
            guide.score_and_gradient_autodiff(&shifted).unwrap(),
        );
        assert_close("scores, shifted", &hand.0, &auto.0, 1e-5);
        assert_close("gradient, shifted", &hand.1, &auto.1, 1e-5);
        // A chunk count the observation does not have is refused, not guessed.
        assert!(guide.score_and_gradient(&actions[..32]).is_err());

        // Diffusion Policy with n_obs_steps = 2 and a 10-step chunk: the CPM's 8 steps are the
        // policy's steps 1..9, the current frame's onwards; steps 0 and 9 get no gradient.
        let policy = crate::PolicyChunk::diffusion_policy(10, 2);
        let aligned = CpmGuide::new(&model, &obs, 8, 4).unwrap().aligned_to(policy).unwrap();
        let chunks: Vec<f32> = actions
            .chunks_exact(32)
            .flat_map(|c| {
                let mut out = vec![9.0; 4];
                out.extend_from_slice(c);
                out.extend([-9.0; 4]);
                out
            })
            .collect();
        let (plain_scores, plain_gradient) = guide.score_and_gradient(&actions).unwrap();
        for (path, (scores, gradient)) in [
            ("by hand", aligned.score_and_gradient(&chunks).unwrap()),
            ("autodiff", aligned.score_and_gradient_autodiff(&chunks).unwrap()),
        ] {
            assert_close(&format!("aligned scores ({path})"), &scores, &plain_scores, 1e-6);
            assert_eq!(gradient.len(), chunks.len());
            for (i, g) in gradient.chunks_exact(40).enumerate() {
                assert!(
                    g[..4].iter().chain(&g[36..]).all(|&v| v == 0.0),
                    "{path}: steps 0 and 9 of chunk {i}"
                );
                assert_close(
                    &format!("aligned gradient of chunk {i} ({path})"),
                    &g[4..36],
                    &plain_gradient[i * 32..(i + 1) * 32],
                    1e-5,
                );
            }
        }
        let short = CpmGuide::new(&model, &obs, 8, 4)
            .unwrap()
            .aligned_to(crate::PolicyChunk::diffusion_policy(8, 2));
        assert!(short.unwrap_err().to_string().contains("start + 8 steps"));
    }

    #[test]
    fn dinov2_matches_transformers_at_the_training_size_and_interpolated() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/dinov2_tiny");
        let device = Device::flex();
        let (model, weights) = Dinov2::from_pretrained(&dir, &device).unwrap();
        assert_eq!(weights.sha256().len(), 64);
        let io = WeightFile::open(&dir.join("io.safetensors")).unwrap();
        for case in ["square", "wide"] {
            let (shape, pixels) = values(&io, &format!("input.{case}"));
            let pixels = Tensor::<4>::from_data(
                TensorData::new(pixels, [shape[0], shape[1], shape[2], shape[3]]),
                &device,
            );
            let out = model.forward(pixels);
            let hidden = out.last_hidden_state.into_data().try_to_vec::<f32>().unwrap();
            let key = format!("expected.{case}.last_hidden_state");
            assert_close(&key, &hidden, &values(&io, &key).1, 1e-4);
            let pooled = out.pooled.into_data().try_to_vec::<f32>().unwrap();
            let key = format!("expected.{case}.pooler_output");
            assert_close(&key, &pooled, &values(&io, &key).1, 1e-4);
        }
    }

    /// `fixtures/resnet18_reference.py`'s closed-form weights (the same formula).
    fn resnet_value(name: &str, shape: &[usize]) -> Vec<f32> {
        let n: usize = shape.iter().product();
        let phase = f64::from(name.bytes().map(u32::from).sum::<u32>() % 628) / 100.0;
        let is_bn = name.contains("bn") || name.contains("downsample.1");
        (0..n)
            .map(|i| {
                let s = (i as f64 * 0.37 + phase).sin();
                let v = if name.ends_with("running_var") {
                    1.0 + 0.25 * (s + 1.0)
                } else if name.ends_with("running_mean") {
                    0.1 * s
                } else if name.starts_with("fc.") {
                    0.01 * s
                } else if is_bn && name.ends_with("weight") {
                    1.0 + 0.2 * s
                } else if name.ends_with("bias") {
                    0.1 * s
                } else {
                    (2.0 / (n / shape[0]) as f64).sqrt() * s
                };
                v as f32
            })
            .collect()
    }

    #[test]
    fn resnet18_matches_torchvision() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/resnet18");
        let layout: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("layout.json")).unwrap()).unwrap();
        // The safetensors file torchvision's state dict makes, in its layout (names, shapes,
        // dtypes: `num_batches_tracked` is int64).
        let mut tensors: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for t in layout["tensors"].as_array().unwrap() {
            let name = t["name"].as_str().unwrap().to_owned();
            let shape: Vec<usize> = t["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            match t["dtype"].as_str().unwrap() {
                "float32" => {
                    let bytes = resnet_value(&name, &shape)
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect();
                    tensors.push((name, safetensors::Dtype::F32, shape, bytes));
                }
                "int64" => tensors.push((name, safetensors::Dtype::I64, shape, 0i64.to_le_bytes().to_vec())),
                other => panic!("{name}: {other}"),
            }
        }
        assert_eq!(tensors.len(), 122);
        // The file of `tensors` less the one named `without` (none: all of them).
        let file_of = |without: &str| -> Vec<u8> {
            let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
                .iter()
                .filter(|(n, ..)| n != without)
                .map(|(n, d, s, b)| {
                    (
                        n.clone(),
                        safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
                    )
                })
                .collect();
            safetensors::tensor::serialize(views, None).unwrap()
        };
        let bytes = file_of("");
        let weights = WeightFile::from_bytes(Path::new("resnet18.safetensors"), &bytes).unwrap();
        let device = Device::flex();
        let model = ResNet18::from_torchvision(&weights, &device).unwrap();
        let io = WeightFile::open(&dir.join("io.safetensors")).unwrap();
        for case in ["square", "wide"] {
            let (shape, pixels) = values(&io, &format!("input.{case}"));
            let pixels = Tensor::<4>::from_data(
                TensorData::new(pixels, [shape[0], shape[1], shape[2], shape[3]]),
                &device,
            );
            let out = model.forward(pixels);
            let key = format!("expected.{case}.tokens");
            let expected = values(&io, &key);
            assert_eq!(out.tokens.dims().to_vec(), expected.0, "{key}");
            assert_close(
                &key,
                &out.tokens.into_data().try_to_vec::<f32>().unwrap(),
                &expected.1,
                1e-4,
            );
            let key = format!("expected.{case}.pooled");
            assert_close(
                &key,
                &out.pooled.into_data().try_to_vec::<f32>().unwrap(),
                &values(&io, &key).1,
                1e-4,
            );
        }
        // A file missing a tensor is refused naming it and the parameter.
        let bytes = file_of("layer3.1.bn2.running_var");
        let weights = WeightFile::from_bytes(Path::new("short.safetensors"), &bytes).unwrap();
        let error = ResNet18::from_torchvision(&weights, &device).unwrap_err().to_string();
        assert!(error.contains("layer3.1.bn2.running_var"), "{error}");
    }
}
