//! The Contact Physical Model (the paper's Sec. "Contact Physical Model", Fig. 3a).
//!
//! Observation tokens (per camera or tactile stream and observation step: one token from the
//! stream's own trainable encoder, a small CNN or a co-trained ResNet18, or the stream's frozen
//! embeddings projected, one pooled token or a patch grid's; one per force-field sensor and
//! step, from an MLP) are concatenated after a CLS token, given learned position embeddings, fused by `layers` pre-norm transformer blocks,
//! and the CLS output, normalised and projected, is L2-normalised: `O_t`. The action chunk goes
//! through a 1-D CNN over time and an MLP, L2-normalised: `a_t`. The feasibility score is
//! `s = O_t . a_t`; training minimises the symmetric InfoNCE loss with CLIP's temperature
//! (`logit_scale = ln(1 / tau)`, initialised to `ln(1 / 0.07)`, kept in `[0, ln 100]`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use burn::module::Param;
use burn::nn::conv::{Conv1d, Conv1dConfig, Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig1d, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::{gelu, log_softmax, relu};
use serde::{Deserialize, Serialize};

use crate::error::{Result, invalid};
use crate::nn::{Block, BlockShape, l2_normalize};
use crate::resnet::ResNet18;
use crate::weights::WeightFile;

/// Values in one force field: 35 x 20 taxels, 3-D force each.
pub const FORCE_FIELD_VALUES: usize = 35 * 20 * 3;

/// The trainable encoder of an image stream served as pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoder {
    /// Three stride-2 convolutions, average pooling, a projection ([`SmallCnn`]).
    #[default]
    SmallCnn,
    /// torchvision's ResNet18 trunk co-trained with the CPM (batch norm in training mode),
    /// its pooled `layer4` projected; from random initialisation or `resnet18_weights` (the
    /// paper's encoder ablation).
    Resnet18,
}

/// How one image stream enters the CPM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StreamInput {
    /// Pixels through the stream's own trainable encoder.
    Pixels {
        /// That encoder.
        encoder: ImageEncoder,
    },
    /// A frozen encoder's stored embeddings, each token projected to `d_model`.
    Embeddings {
        /// Values per token.
        width: usize,
        /// Tokens per image (1: pooled; 1 + grid x grid: with patch tokens).
        tokens: usize,
    },
}

impl StreamInput {
    /// Tokens per image.
    pub fn tokens(&self) -> usize {
        match self {
            StreamInput::Pixels { .. } => 1,
            StreamInput::Embeddings { tokens, .. } => *tokens,
        }
    }
}

/// One image stream of the observation, in the batches' order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamConfig {
    /// The stream (`observation.images.<name>` or `observation.embeddings.<name>`).
    pub name: String,
    /// How it enters.
    pub input: StreamInput,
    /// For embeddings: the frozen encoder that made them (its weights' sha256, its input
    /// sides), from the batches' column metadata; `touchline export cpm` passes it on so that
    /// PyTorch embeds a sensor's images with the same weights (none: pixels, or checkpoints
    /// of earlier builds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frozen_encoder: Option<crate::embed::EmbeddingsInfo>,
}

/// The shape of a CPM: what it reads and how wide it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CpmConfig {
    /// Camera and tactile image streams of the observation (each a token per step).
    pub image_streams: usize,
    /// Observation steps per sample.
    pub n_obs: usize,
    /// Square image side the encoder is fed.
    pub image_side: usize,
    /// Force-field sensors (0: none); their fields are tokens of their own.
    pub force_sensors: usize,
    /// Read the force fields (the modality ablation switch; off: no force tokens).
    pub use_force: bool,
    /// Action chunk length.
    pub horizon: usize,
    /// Action dimensions per step.
    pub action_dim: usize,
    /// Token width of the fusion transformer.
    pub d_model: usize,
    /// Attention heads.
    pub heads: usize,
    /// Fusion transformer blocks (the paper's N).
    pub layers: usize,
    /// MLP hidden width over `d_model`.
    pub mlp_ratio: usize,
    /// Width of `O_t` and `a_t`.
    pub embed_dim: usize,
    /// Channels of the small image encoder's three stride-2 convolutions.
    pub cnn_channels: [usize; 3],
    /// Width of precomputed frozen-encoder embeddings the image tokens are projected from
    /// (`touchline embed`; the pair spec's `embeddings`); 0: pixels through the small CNN.
    pub embedding_width: usize,
    /// Channels of the action encoder's 1-D convolutions.
    pub action_channels: usize,
    /// Initial temperature `tau` (CLIP: 0.07).
    pub init_temperature: f64,
    /// Ceiling of `1 / tau` (CLIP: 100).
    pub max_logit_scale: f64,
    /// The trainable encoder of the streams served as pixels (`stream_encoders` overrides it
    /// per stream).
    pub image_encoder: ImageEncoder,
    /// Per stream name, another trainable encoder than `image_encoder` (e.g. ResNet18 for the
    /// tactile streams, the small CNN for the wrist camera).
    pub stream_encoders: BTreeMap<String, ImageEncoder>,
    /// torchvision `resnet18` weights (safetensors) a co-trained ResNet18 starts from; none:
    /// random initialisation.
    pub resnet18_weights: Option<PathBuf>,
    /// Channels of a co-trained ResNet18's stem (torchvision: 64; its stages 1, 2, 4 and 8
    /// times that). Narrower trunks keep ResNet18's layers for tests and small machines;
    /// torchvision's weights need 64.
    pub resnet18_width: usize,
    /// The image streams as the batches give them, each with its own encoder (filled from the
    /// first batch). Empty in checkpoints of earlier builds: `image_streams` streams through
    /// one shared small CNN (or one shared projection of `embedding_width`-wide embeddings).
    pub streams: Vec<StreamConfig>,
}

impl Default for CpmConfig {
    fn default() -> Self {
        CpmConfig {
            image_streams: 3,
            n_obs: 2,
            image_side: 64,
            force_sensors: 2,
            use_force: true,
            horizon: 16,
            action_dim: 10,
            d_model: 128,
            heads: 4,
            layers: 2,
            mlp_ratio: 4,
            embed_dim: 64,
            cnn_channels: [16, 32, 64],
            embedding_width: 0,
            action_channels: 64,
            init_temperature: 0.07,
            max_logit_scale: 100.0,
            image_encoder: ImageEncoder::SmallCnn,
            stream_encoders: BTreeMap::new(),
            resnet18_weights: None,
            resnet18_width: ResNet18::BASE_WIDTH,
            streams: Vec::new(),
        }
    }
}

impl CpmConfig {
    /// The paper's model size (118 M trainable parameters over frozen DINOv2 embeddings):
    /// 16 fusion blocks of width 768 with 12 heads, a 256-channel action encoder, `O_t` and
    /// `a_t` of width 512. The input shape (streams, steps, horizon, action and embedding
    /// widths) still comes from the batches.
    pub fn paper() -> Self {
        CpmConfig {
            d_model: 768,
            heads: 12,
            layers: 16,
            mlp_ratio: 4,
            embed_dim: 512,
            action_channels: 256,
            ..CpmConfig::default()
        }
    }

    /// Refuses shapes the model cannot be built with.
    pub fn check(&self) -> Result<()> {
        let positive = [
            ("n_obs", self.n_obs),
            ("horizon", self.horizon),
            ("action_dim", self.action_dim),
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("mlp_ratio", self.mlp_ratio),
            ("embed_dim", self.embed_dim),
            ("action_channels", self.action_channels),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(invalid("cpm", "every size at least 1", format!("{name} = 0")));
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(invalid(
                "cpm.heads",
                format!("a divisor of d_model {}", self.d_model),
                self.heads,
            ));
        }
        let pixels = if self.streams.is_empty() {
            self.image_streams > 0 && self.embedding_width == 0
        } else {
            self.streams
                .iter()
                .any(|s| matches!(s.input, StreamInput::Pixels { .. }))
        };
        if let Some(bad) = self.streams.iter().find(|s| match s.input {
            StreamInput::Embeddings { width, tokens } => width == 0 || tokens == 0,
            StreamInput::Pixels { .. } => false,
        }) {
            return Err(invalid(
                "cpm.streams",
                "embeddings of at least one value and one token",
                format!("{}: {:?}", bad.name, bad.input),
            ));
        }
        if pixels && (self.image_side < 8 || self.cnn_channels.contains(&0)) {
            return Err(invalid(
                "cpm.image_side",
                "at least 8 pixels and non-zero channels",
                format!("{} / {:?}", self.image_side, self.cnn_channels),
            ));
        }
        let resnet = self.streams.iter().any(|s| {
            s.input
                == StreamInput::Pixels {
                    encoder: ImageEncoder::Resnet18,
                }
        });
        if resnet && self.resnet18_width == 0 {
            return Err(invalid("cpm.resnet18_width", "at least 1 channel", 0));
        }
        if resnet && self.resnet18_weights.is_some() && self.resnet18_width != ResNet18::BASE_WIDTH {
            return Err(invalid(
                "cpm.resnet18_width",
                format!(
                    "{} (torchvision's, as cpm.resnet18_weights holds)",
                    ResNet18::BASE_WIDTH
                ),
                self.resnet18_width,
            ));
        }
        if self.tokens() == 0 {
            return Err(invalid("cpm", "at least one image stream or force sensor", "none"));
        }
        if !(self.init_temperature > 0.0 && self.max_logit_scale >= 1.0 / self.init_temperature) {
            return Err(invalid(
                "cpm.init_temperature",
                "tau > 0 with 1 / tau <= max_logit_scale",
                self.init_temperature,
            ));
        }
        Ok(())
    }

    fn force_tokens(&self) -> usize {
        if self.use_force {
            self.force_sensors * self.n_obs
        } else {
            0
        }
    }

    /// Observation tokens per sample (without the CLS token).
    pub fn tokens(&self) -> usize {
        let per_step: usize = if self.streams.is_empty() {
            self.image_streams
        } else {
            self.streams.iter().map(|s| s.input.tokens()).sum()
        };
        per_step * self.n_obs + self.force_tokens()
    }

    /// The trainable encoder of the pixel stream `name`.
    pub fn encoder_of(&self, name: &str) -> ImageEncoder {
        self.stream_encoders.get(name).copied().unwrap_or(self.image_encoder)
    }

    /// Builds a randomly initialised model.
    pub fn init(&self, device: &Device) -> Result<Cpm> {
        self.check()?;
        let d = self.d_model;
        let [c1, c2, c3] = self.cnn_channels;
        let conv = |cin: usize, cout: usize| {
            Conv2dConfig::new([cin, cout], [3, 3])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        let small_cnn = || SmallCnn {
            conv1: conv(3, c1),
            conv2: conv(c1, c2),
            conv3: conv(c2, c3),
            proj: LinearConfig::new(c3, d).init(device),
        };
        let legacy = self.streams.is_empty();
        let embedding = (legacy && self.image_streams > 0 && self.embedding_width > 0)
            .then(|| LinearConfig::new(self.embedding_width, d).init(device));
        let image = (legacy && self.image_streams > 0 && self.embedding_width == 0).then(small_cnn);
        let encoders = self
            .streams
            .iter()
            .map(|stream| match stream.input {
                StreamInput::Pixels {
                    encoder: ImageEncoder::SmallCnn,
                } => StreamEncoder {
                    cnn: Some(small_cnn()),
                    resnet: None,
                    projection: None,
                },
                StreamInput::Pixels {
                    encoder: ImageEncoder::Resnet18,
                } => StreamEncoder {
                    cnn: None,
                    resnet: Some(ResNet18::with_base_width(self.resnet18_width, device)),
                    projection: Some(LinearConfig::new(8 * self.resnet18_width, d).init(device)),
                },
                StreamInput::Embeddings { width, .. } => StreamEncoder {
                    cnn: None,
                    resnet: None,
                    projection: Some(LinearConfig::new(width, d).init(device)),
                },
            })
            .collect();
        let force = (self.force_tokens() > 0).then(|| ForceEncoder {
            fc1: LinearConfig::new(FORCE_FIELD_VALUES, d).init(device),
            fc2: LinearConfig::new(d, d).init(device),
        });
        let shape = BlockShape {
            d_model: d,
            heads: self.heads,
            mlp_hidden: d * self.mlp_ratio,
            layer_norm_eps: 1e-5,
            layer_scale: None,
        };
        let conv1d = |cin: usize| {
            Conv1dConfig::new(cin, self.action_channels, 3)
                .with_padding(PaddingConfig1d::Explicit(1, 1))
                .init(device)
        };
        let normal = |shape: [usize; 3]| {
            Param::from_tensor(Tensor::random(
                shape,
                burn::tensor::Distribution::Normal(0.0, 0.02),
                device,
            ))
        };
        Ok(Cpm {
            image,
            embedding,
            encoders,
            force,
            cls: normal([1, 1, d]),
            pos: normal([1, self.tokens() + 1, d]),
            blocks: (0..self.layers).map(|_| Block::new(shape, device)).collect(),
            norm: LayerNormConfig::new(d).init(device),
            obs_proj: LinearConfig::new(d, self.embed_dim).init(device),
            action: ActionEncoder {
                conv1: conv1d(self.action_dim),
                conv2: conv1d(self.action_channels),
                fc1: LinearConfig::new(self.action_channels * self.horizon, d).init(device),
                fc2: LinearConfig::new(d, self.embed_dim).init(device),
            },
            logit_scale: Param::from_tensor(Tensor::from_data(
                TensorData::new(vec![(1.0 / self.init_temperature).ln() as f32], [1]),
                device,
            )),
            max_logit_scale: self.max_logit_scale,
        })
    }
}

/// The small image encoder trained from scratch (the default when no pretrained weights are
/// given): three 3 x 3 stride-2 convolutions with ReLU, global average pooling, a projection.
#[derive(Module, Debug)]
pub struct SmallCnn {
    /// `3 -> c1`.
    pub conv1: Conv2d,
    /// `c1 -> c2`.
    pub conv2: Conv2d,
    /// `c2 -> c3`.
    pub conv3: Conv2d,
    /// `c3 -> d_model`.
    pub proj: Linear,
}

impl SmallCnn {
    /// `x`: normalised `[n, 3, s, s]`; out `[n, d_model]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let x = relu(self.conv1.forward(x));
        let x = relu(self.conv2.forward(x));
        let x = relu(self.conv3.forward(x));
        let [n, c, h, w] = x.dims();
        self.proj.forward(x.reshape([n, c, h * w]).mean_dim(2).reshape([n, c]))
    }
}

/// One image stream's own encoder: a small CNN, a co-trained ResNet18 and its projection, or
/// the projection of a frozen encoder's embeddings.
#[derive(Module, Debug)]
pub struct StreamEncoder {
    /// The small CNN (with its projection).
    pub cnn: Option<SmallCnn>,
    /// The co-trained ResNet18 trunk.
    pub resnet: Option<ResNet18>,
    /// ResNet18's pooled 512 values, or each embedding token, to `d_model`.
    pub projection: Option<Linear>,
}

/// One image stream of a batch as the model reads it.
#[derive(Debug, Clone)]
pub enum StreamData {
    /// Normalised images `[batch * n_obs, 3, side, side]` (sample, then step).
    Pixels(Tensor<4>),
    /// Embedding tokens `[batch, n_obs * tokens, width]` (step, then token).
    Embeddings(Tensor<3>),
}

impl StreamEncoder {
    /// The stream's tokens, `[batch, n_obs * tokens, d_model]`; `None` where the data is not
    /// what the encoder reads (pixels for a projection of embeddings, or the reverse).
    pub fn forward(&self, data: &StreamData, batch: usize) -> Option<Tensor<3>> {
        let tokens = match (data, &self.cnn, &self.resnet, &self.projection) {
            (StreamData::Pixels(images), Some(cnn), _, _) => cnn.forward(images.clone()),
            (StreamData::Pixels(images), None, Some(resnet), Some(projection)) => {
                projection.forward(resnet.forward(images.clone()).pooled)
            }
            (StreamData::Embeddings(embeddings), None, None, Some(projection)) => {
                return Some(projection.forward(embeddings.clone()));
            }
            _ => return None,
        };
        let [n, d] = tokens.dims();
        Some(tokens.reshape([batch, n / batch.max(1), d]))
    }
}

/// One force field (35 x 20 x 3) to a token: Linear, GELU, Linear.
#[derive(Module, Debug)]
pub struct ForceEncoder {
    /// `2100 -> d_model`.
    pub fc1: Linear,
    /// `d_model -> d_model`.
    pub fc2: Linear,
}

/// The action encoder: two 1-D convolutions over the chunk's steps, then an MLP.
#[derive(Module, Debug)]
pub struct ActionEncoder {
    /// `action_dim -> channels`, kernel 3, same padding.
    pub conv1: Conv1d,
    /// `channels -> channels`.
    pub conv2: Conv1d,
    /// `channels * horizon -> d_model`.
    pub fc1: Linear,
    /// `d_model -> embed_dim`.
    pub fc2: Linear,
}

impl ActionEncoder {
    /// `actions`: `[b, horizon, action_dim]`; out (not normalised) `[b, embed_dim]`.
    pub fn forward(&self, actions: Tensor<3>) -> Tensor<2> {
        let x = gelu(self.conv1.forward(actions.swap_dims(1, 2)));
        let x = gelu(self.conv2.forward(x));
        let [b, c, h] = x.dims();
        self.fc2.forward(gelu(self.fc1.forward(x.reshape([b, c * h]))))
    }
}

/// The CPM.
#[derive(Module, Debug)]
pub struct Cpm {
    /// Image encoder shared by every camera and tactile stream (checkpoints of earlier
    /// builds; `encoders` otherwise).
    pub image: Option<SmallCnn>,
    /// Projection of frozen-encoder embeddings to tokens, shared by every stream (earlier
    /// builds).
    pub embedding: Option<Linear>,
    /// Each image stream's own encoder, in the batches' stream order.
    pub encoders: Vec<StreamEncoder>,
    /// Force-field encoder.
    pub force: Option<ForceEncoder>,
    /// The CLS token, `[1, 1, d_model]`.
    pub cls: Param<Tensor<3>>,
    /// Position (token type and step) embeddings, `[1, 1 + tokens, d_model]`.
    pub pos: Param<Tensor<3>>,
    /// The fusion transformer.
    pub blocks: Vec<Block>,
    /// Final LayerNorm.
    pub norm: LayerNorm,
    /// CLS output to `O_t`.
    pub obs_proj: Linear,
    /// Action chunk to `a_t`.
    pub action: ActionEncoder,
    /// `ln(1 / tau)`, `[1]`.
    pub logit_scale: Param<Tensor<1>>,
    max_logit_scale: f64,
}

/// One batch of observations as the model reads them.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Normalised images `[batch * streams * n_obs, 3, side, side]`, ordered by sample, then
    /// stream, then step; `None` without image streams.
    pub images: Option<Tensor<4>>,
    /// Frozen-encoder embeddings `[batch, streams * n_obs, width]` (stream, then step)
    /// instead of `images`; `None` otherwise.
    pub embeddings: Option<Tensor<3>>,
    /// Each image stream (the model's `encoders`, in order); empty for a model of an earlier
    /// build, which reads `images` or `embeddings`.
    pub streams: Vec<StreamData>,
    /// Force fields `[batch, n_obs * sensors, 2100]` (step-major); `None` without.
    pub force: Option<Tensor<3>>,
    /// Samples in the batch.
    pub batch: usize,
}

impl Observation {
    /// Samples `start..start + len` of the batch (`per_sample` images per sample in `images`:
    /// a legacy model's streams x steps).
    pub fn samples(&self, start: usize, len: usize, per_sample: usize) -> Observation {
        let per_image_row = |t: &Tensor<4>| {
            let [n, _, _, _] = t.dims();
            n / self.batch.max(1)
        };
        Observation {
            images: self
                .images
                .as_ref()
                .map(|i| i.clone().narrow(0, start * per_sample, len * per_sample)),
            embeddings: self.embeddings.as_ref().map(|e| e.clone().narrow(0, start, len)),
            streams: self
                .streams
                .iter()
                .map(|data| match data {
                    StreamData::Pixels(t) => {
                        let rows = per_image_row(t);
                        StreamData::Pixels(t.clone().narrow(0, start * rows, len * rows))
                    }
                    StreamData::Embeddings(t) => StreamData::Embeddings(t.clone().narrow(0, start, len)),
                })
                .collect(),
            force: self.force.as_ref().map(|f| f.clone().narrow(0, start, len)),
            batch: len,
        }
    }
}

impl Cpm {
    /// `O_t`, L2-normalised, `[batch, embed_dim]`.
    pub fn observe(&self, obs: &Observation) -> Tensor<2> {
        let b = obs.batch;
        let cls = self.cls.val();
        let [_, _, d] = cls.dims();
        let mut tokens = vec![cls.expand([b, 1, d])];
        if let (Some(encoder), Some(images)) = (&self.image, &obs.images) {
            let [n, _, _, _] = images.dims();
            tokens.push(encoder.forward(images.clone()).reshape([b, n / b.max(1), d]));
        }
        if let (Some(projection), Some(embeddings)) = (&self.embedding, &obs.embeddings) {
            tokens.push(projection.forward(embeddings.clone()));
        }
        tokens.extend(
            self.encoders
                .iter()
                .zip(&obs.streams)
                .filter_map(|(encoder, data)| encoder.forward(data, b)),
        );
        if let (Some(encoder), Some(force)) = (&self.force, &obs.force) {
            tokens.push(encoder.fc2.forward(gelu(encoder.fc1.forward(force.clone()))));
        }
        let mut x = Tensor::cat(tokens, 1) + self.pos.val();
        for block in &self.blocks {
            x = block.forward(x);
        }
        let cls_out = self.norm.forward(x).narrow(1, 0, 1).reshape([b, d]);
        l2_normalize(self.obs_proj.forward(cls_out))
    }

    /// Starts every co-trained ResNet18 from torchvision's weights (`fc.*` not read).
    pub fn with_resnet18_weights(mut self, weights: &WeightFile) -> Result<Self> {
        for encoder in &mut self.encoders {
            if let Some(resnet) = encoder.resnet.take() {
                encoder.resnet = Some(weights.load(resnet, &crate::resnet::TorchvisionNaming)?);
            }
        }
        Ok(self)
    }

    /// `a_t`, L2-normalised, `[batch, embed_dim]`.
    pub fn act(&self, actions: Tensor<3>) -> Tensor<2> {
        l2_normalize(self.action.forward(actions))
    }

    /// Each sample's feasibility score `O_i . a_i`, `[batch]`.
    pub fn score(&self, obs: &Observation, actions: Tensor<3>) -> Tensor<1> {
        let o = self.observe(obs);
        let a = self.act(actions);
        let [b, _] = o.dims();
        (o * a).sum_dim(1).reshape([b])
    }

    /// Keeps `logit_scale` in `[0, ln(max_logit_scale)]` (OpenCLIP clamps it after every
    /// optimiser step).
    pub fn clamp_temperature(mut self) -> Self {
        let max = self.max_logit_scale.ln();
        // On the detached value, kept a leaf: a recorded clamp would be a graph node that
        // every later step's backward runs through (and consumes).
        self.logit_scale = self.logit_scale.map(|t| t.clamp(0.0, max).detach().require_grad());
        self
    }

    /// `1 / tau`.
    pub fn logit_scale(&self) -> f32 {
        self.logit_scale.val().into_scalar::<f32>()
    }
}

/// The losses of one batch.
#[derive(Debug, Clone)]
pub struct ContrastiveOutput {
    /// `(L_{O->a} + L_{a->O}) / 2`, `[1]`.
    pub loss: Tensor<1>,
    /// The cosine similarities `O a^T`, `[batch, batch]`.
    pub similarity: Tensor<2>,
}

/// Symmetric InfoNCE over a batch: `logits = exp(logit_scale) O a^T`, entries `(i, j)` where
/// `mask` is true left out of both softmaxes (same episode, nearer than `min_dt`: not a true
/// negative); the diagonal is never masked.
pub fn info_nce(
    o: Tensor<2>,
    a: Tensor<2>,
    logit_scale: Tensor<1>,
    mask: Option<Tensor<2, Bool>>,
) -> ContrastiveOutput {
    let [b, _] = o.dims();
    let device = o.device();
    let similarity = o.matmul(a.transpose());
    let mut logits = similarity.clone() * logit_scale.exp().reshape([1, 1]);
    if let Some(mask) = mask {
        let off_diagonal = mask.bool_and(Tensor::<2, Bool>::diag_mask([b, b], 0, &device));
        logits = logits.mask_fill(off_diagonal, -1e9);
    }
    let eye = Tensor::<2>::eye(b, &device);
    let forward = log_softmax(logits.clone(), 1) * eye.clone();
    let backward = log_softmax(logits.transpose(), 1) * eye;
    let l_oa = forward.sum().neg().div_scalar(b as f64);
    let l_ao = backward.sum().neg().div_scalar(b as f64);
    ContrastiveOutput {
        loss: (l_oa + l_ao).div_scalar(2.0),
        similarity,
    }
}

/// Top-1 retrieval accuracy in both directions from a similarity matrix: the fraction of
/// rows whose largest entry is the diagonal (`O -> a`), and of columns (`a -> O`).
pub fn retrieval_accuracy(similarity: &[f32], batch: usize) -> (f64, f64) {
    if batch == 0 {
        return (0.0, 0.0);
    }
    let at = |i: usize, j: usize| similarity.get(i * batch + j).copied().unwrap_or(f32::NAN);
    let best = |values: &mut dyn Iterator<Item = (usize, f32)>| {
        values
            .fold(
                (usize::MAX, f32::NEG_INFINITY),
                |best, (j, v)| if v > best.1 { (j, v) } else { best },
            )
            .0
    };
    let rows = (0..batch)
        .filter(|&i| best(&mut (0..batch).map(|j| (j, at(i, j)))) == i)
        .count();
    let cols = (0..batch)
        .filter(|&j| best(&mut (0..batch).map(|i| (i, at(i, j)))) == j)
        .count();
    (rows as f64 / batch as f64, cols as f64 / batch as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retrieval_counts_diagonal_maxima() {
        // Row 1's maximum is off the diagonal; column 0's too (row 1 beats row 0 there).
        let sim = [0.9, 0.1, 0.95, 0.2];
        assert_eq!(retrieval_accuracy(&sim, 2), (0.5, 0.5));
        assert_eq!(retrieval_accuracy(&[1.0, 0.0, 0.0, 1.0], 2), (1.0, 1.0));
    }

    #[test]
    fn the_paper_preset_has_the_papers_trainable_parameter_count() {
        // The paper's setting: wrist camera and two tactile images as frozen DINOv2-S/14
        // embeddings (width 384), two force sensors, two observation steps, one TacUMI arm's
        // 16 x 10 chunk. The paper: 118 M trainable parameters (its encoder ablation table).
        // Each stream has its own projection of the pooled embedding.
        let streams = ["wrist_cam", "left_tactile", "right_tactile"]
            .map(|name| StreamConfig {
                name: name.into(),
                input: StreamInput::Embeddings { width: 384, tokens: 1 },
                frozen_encoder: None,
            })
            .to_vec();
        let config = CpmConfig {
            image_streams: 3,
            streams,
            force_sensors: 2,
            n_obs: 2,
            horizon: 16,
            action_dim: 10,
            ..CpmConfig::paper()
        };
        let model = config.init(&Device::flex()).unwrap();
        let params = model.num_params() as f64;
        eprintln!("the paper preset: {params} trainable parameters");
        assert!((params / 118e6 - 1.0).abs() < 0.10, "{params} trainable parameters");
        assert!(model.image.is_none() && model.encoders.len() == 3);
        assert!(
            model.encoders.iter().all(|e| e.cnn.is_none() && e.resnet.is_none()),
            "frozen embeddings, no image encoder trained"
        );
    }

    #[test]
    fn a_co_trained_resnet18_trains_its_batch_norm() {
        use burn::optim::{AdamWConfig, GradientsParams};
        let config = CpmConfig {
            streams: vec![StreamConfig {
                name: "left_tactile".into(),
                input: StreamInput::Pixels {
                    encoder: ImageEncoder::Resnet18,
                },
                frozen_encoder: None,
            }],
            image_streams: 1,
            n_obs: 1,
            image_side: 16,
            force_sensors: 0,
            horizon: 4,
            action_dim: 2,
            d_model: 16,
            heads: 2,
            layers: 1,
            embed_dim: 8,
            action_channels: 8,
            ..CpmConfig::default()
        };
        let device = Device::flex().autodiff();
        let model = config.init(&device).unwrap();
        let resnet = |m: &Cpm| m.encoders[0].resnet.clone().unwrap();
        let values = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        let before = resnet(&model);
        // Read now: a clone shares the running state with the model it came from.
        let (weight_before, mean_before) = (
            values(before.conv1.weight.val()),
            before.bn1.running_mean.value().into_data().try_to_vec::<f32>().unwrap(),
        );
        let b = 4;
        let images = Tensor::<4>::random([b, 3, 16, 16], burn::tensor::Distribution::Normal(0.5, 1.0), &device);
        let obs = Observation {
            images: None,
            embeddings: None,
            streams: vec![StreamData::Pixels(images)],
            force: None,
            batch: b,
        };
        let actions = Tensor::<3>::random([b, 4, 2], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        // Inference (no autodiff): the batch norms read their running statistics, so one
        // image's score does not depend on the others in its batch.
        let valid = model.valid();
        let inner = |t: Tensor<4>| Tensor::<4>::from_data(t.into_data(), &Device::flex());
        let alone = StreamData::Pixels(match &obs.streams[0] {
            StreamData::Pixels(t) => inner(t.clone().narrow(0, 0, 1)),
            StreamData::Embeddings(_) => unreachable!(),
        });
        let all = StreamData::Pixels(match &obs.streams[0] {
            StreamData::Pixels(t) => inner(t.clone()),
            StreamData::Embeddings(_) => unreachable!(),
        });
        let observe = |data: StreamData, n: usize| {
            let o = valid.observe(&Observation {
                images: None,
                embeddings: None,
                streams: vec![data],
                force: None,
                batch: n,
            });
            o.narrow(0, 0, 1).into_data().try_to_vec::<f32>().unwrap()
        };
        let (one, first_of_four) = (observe(alone, 1), observe(all, b));
        for (x, y) in one.iter().zip(&first_of_four) {
            assert!((x - y).abs() < 1e-5, "{one:?} vs {first_of_four:?}");
        }
        // Training: gradients reach the trunk, and its batch norms update their running mean.
        let out = info_nce(model.observe(&obs), model.act(actions), model.logit_scale.val(), None);
        let grads = GradientsParams::from_grads(out.loss.backward(), &model);
        let mut optim = AdamWConfig::new().init();
        let model = optim.step(1e-3, model, grads);
        let after = resnet(&model);
        assert_ne!(weight_before, values(after.conv1.weight.val()));
        // `value_sync`: the update is per thread until synchronised.
        let mean_after = after
            .bn1
            .running_mean
            .value_sync()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_ne!(mean_before, mean_after, "running statistics updated in training mode");
    }

    #[test]
    fn configs_that_cannot_build_are_refused() {
        let bad_heads = CpmConfig {
            heads: 3,
            ..CpmConfig::default()
        };
        assert!(
            bad_heads
                .check()
                .unwrap_err()
                .to_string()
                .contains("divisor of d_model 128")
        );
        let nothing = CpmConfig {
            image_streams: 0,
            force_sensors: 0,
            ..CpmConfig::default()
        };
        assert!(
            nothing
                .check()
                .unwrap_err()
                .to_string()
                .contains("at least one image stream")
        );
    }
}
