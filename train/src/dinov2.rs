//! DINOv2 (ViT-S/14, ViT-B/14, or any `Dinov2Config`) with the weights of a Hugging Face
//! `Dinov2Model` folder (`config.json` + `model.safetensors`, as `save_pretrained` writes it),
//! matching transformers' forward pass: patch embedding, CLS token, position embeddings
//! interpolated bicubically to the input's grid (PyTorch's `interpolate(mode="bicubic",
//! align_corners=False)`), pre-norm blocks with layer scale, final LayerNorm; the pooled
//! output is the CLS token.

use std::path::Path;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError, invalid};
use crate::nn::{Block, BlockShape};
use crate::weights::{Naming, WeightFile};

/// The fields of a transformers `Dinov2Config` this encoder reads (others are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dinov2Config {
    /// Token width.
    pub hidden_size: usize,
    /// Transformer blocks.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// MLP width over `hidden_size`.
    pub mlp_ratio: usize,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// Pixels per patch side.
    pub patch_size: usize,
    /// The training image side (its grid is the position embeddings').
    pub image_size: usize,
    /// Layer scale's initial value.
    #[serde(default = "one")]
    pub layerscale_value: f32,
    /// Must be false: the SwiGLU MLP of the giant model is not implemented.
    #[serde(default)]
    pub use_swiglu_ffn: bool,
}

fn one() -> f32 {
    1.0
}

impl Dinov2Config {
    /// `facebook/dinov2-small`: ViT-S/14.
    pub fn vit_s14() -> Self {
        Dinov2Config {
            hidden_size: 384,
            num_hidden_layers: 12,
            num_attention_heads: 6,
            mlp_ratio: 4,
            layer_norm_eps: 1e-6,
            patch_size: 14,
            image_size: 518,
            layerscale_value: 1.0,
            use_swiglu_ffn: false,
        }
    }

    /// `facebook/dinov2-base`: ViT-B/14.
    pub fn vit_b14() -> Self {
        Dinov2Config {
            hidden_size: 768,
            num_attention_heads: 12,
            ..Self::vit_s14()
        }
    }

    /// Reads a `config.json` written by transformers.
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| TrainError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let config: Dinov2Config = serde_json::from_slice(&bytes).map_err(|e| TrainError::WeightsFile {
            path: path.to_path_buf(),
            reason: format!("not a Dinov2Config: {e}"),
        })?;
        if config.use_swiglu_ffn {
            return Err(invalid(
                "use_swiglu_ffn",
                "false (the SwiGLU MLP is not implemented)",
                true,
            ));
        }
        if !config.hidden_size.is_multiple_of(config.num_attention_heads.max(1)) || config.patch_size == 0 {
            return Err(invalid(
                "hidden_size",
                "a multiple of num_attention_heads, and a patch size",
                config.hidden_size,
            ));
        }
        Ok(config)
    }

    fn grid(&self) -> usize {
        self.image_size / self.patch_size.max(1)
    }

    /// A randomly initialised model of this shape.
    pub fn init(&self, device: &Device) -> Dinov2 {
        let h = self.hidden_size;
        let shape = BlockShape {
            d_model: h,
            heads: self.num_attention_heads,
            mlp_hidden: h * self.mlp_ratio,
            layer_norm_eps: self.layer_norm_eps,
            layer_scale: Some(self.layerscale_value),
        };
        let positions = self.grid() * self.grid() + 1;
        Dinov2 {
            embeddings: Embeddings {
                cls_token: Param::from_tensor(Tensor::zeros([1, 1, h], device)),
                position_embeddings: Param::from_tensor(Tensor::zeros([1, positions, h], device)),
                patch_embeddings: PatchEmbeddings {
                    projection: Conv2dConfig::new([3, h], [self.patch_size, self.patch_size])
                        .with_stride([self.patch_size, self.patch_size])
                        .init(device),
                },
            },
            encoder: Encoder {
                layer: (0..self.num_hidden_layers).map(|_| Block::new(shape, device)).collect(),
            },
            layernorm: LayerNormConfig::new(h).with_epsilon(self.layer_norm_eps).init(device),
            patch_size: self.patch_size,
            grid: self.grid(),
        }
    }
}

/// The patch projection.
#[derive(Module, Debug)]
pub struct PatchEmbeddings {
    /// `Conv2d(3, hidden, patch, stride patch)`.
    pub projection: Conv2d,
}

/// CLS token, position embeddings and the patch projection.
#[derive(Module, Debug)]
pub struct Embeddings {
    /// `[1, 1, hidden]`.
    pub cls_token: Param<Tensor<3>>,
    /// `[1, 1 + grid^2, hidden]`.
    pub position_embeddings: Param<Tensor<3>>,
    /// The patch projection.
    pub patch_embeddings: PatchEmbeddings,
}

/// The blocks.
#[derive(Module, Debug)]
pub struct Encoder {
    /// Pre-norm blocks with layer scale.
    pub layer: Vec<Block>,
}

/// A DINOv2 vision transformer.
#[derive(Module, Debug)]
pub struct Dinov2 {
    /// Patch and position embeddings.
    pub embeddings: Embeddings,
    /// The blocks.
    pub encoder: Encoder,
    /// Final LayerNorm.
    pub layernorm: LayerNorm,
    patch_size: usize,
    grid: usize,
}

/// What the encoder gives.
#[derive(Debug, Clone)]
pub struct Dinov2Output {
    /// Every token after the final LayerNorm, `[batch, 1 + patches, hidden]`.
    pub last_hidden_state: Tensor<3>,
    /// The CLS token of that (transformers' `pooler_output`), `[batch, hidden]`.
    pub pooled: Tensor<2>,
}

/// transformers' names for the burn paths of [`Dinov2`].
#[derive(Debug, Clone, Copy, Default)]
pub struct HfDinov2Naming;

impl Naming for HfDinov2Naming {
    fn name(&self, path: &str) -> String {
        path.replace(".attn.proj.", ".attention.output.dense.")
            .replace(".attn.", ".attention.attention.")
    }
}

impl Dinov2 {
    /// Pixels per patch side.
    pub fn patch_size(&self) -> usize {
        self.patch_size
    }

    /// Token width (the pooled embedding's).
    pub fn width(&self) -> usize {
        let [_, _, d] = self.embeddings.cls_token.val().dims();
        d
    }

    /// Loads a transformers `Dinov2Model` folder (`config.json`, `model.safetensors`).
    pub fn from_pretrained(dir: &Path, device: &Device) -> Result<(Self, WeightFile)> {
        let config = Dinov2Config::from_json_file(&dir.join("config.json"))?;
        let weights = WeightFile::open(&dir.join("model.safetensors"))?;
        let model = weights.load(config.init(device), &HfDinov2Naming)?;
        Ok((model, weights))
    }

    /// `pixels`: normalised `[batch, 3, h, w]`, both multiples of the patch size (the rest
    /// is cut off, as the strided convolution does).
    pub fn forward(&self, pixels: Tensor<4>) -> Dinov2Output {
        let [b, _, h, w] = pixels.dims();
        let patches = self.embeddings.patch_embeddings.projection.forward(pixels);
        let [_, d, gh, gw] = patches.dims();
        let tokens = patches.reshape([b, d, gh * gw]).swap_dims(1, 2);
        let cls = self.embeddings.cls_token.val().expand([b, 1, d]);
        let x = Tensor::cat(vec![cls, tokens], 1);
        let mut x = x + self.position_embeddings(h / self.patch_size, w / self.patch_size);
        for block in &self.encoder.layer {
            x = block.forward(x);
        }
        let last_hidden_state = self.layernorm.forward(x);
        let pooled = last_hidden_state.clone().narrow(1, 0, 1).reshape([b, d]);
        Dinov2Output {
            last_hidden_state,
            pooled,
        }
    }

    /// The position embeddings for a `gh x gw` grid: the stored ones where the grid is the
    /// training grid and square (as transformers), else bicubically interpolated.
    fn position_embeddings(&self, gh: usize, gw: usize) -> Tensor<3> {
        let pos = self.embeddings.position_embeddings.val();
        if gh == self.grid && gw == self.grid {
            return pos;
        }
        let [_, _, d] = pos.dims();
        let device = pos.device();
        let values = pos.clone().into_data().try_to_vec::<f32>().unwrap_or_default();
        let (cls, grid) = values.split_at(d.min(values.len()));
        let side = self.grid;
        // [side * side, d] token-major -> per channel [side, side] planes, resampled.
        let mut out = vec![0f32; gh * gw * d];
        let wy = bicubic_weights(side, gh);
        let wx = bicubic_weights(side, gw);
        for c in 0..d {
            let at = |y: usize, x: usize| grid.get((y * side + x) * d + c).copied().unwrap_or(0.0);
            for (oy, ys) in wy.iter().enumerate() {
                for (ox, xs) in wx.iter().enumerate() {
                    let mut v = 0f64;
                    for &(iy, wyv) in ys {
                        for &(ix, wxv) in xs {
                            v += f64::from(at(iy, ix)) * wyv * wxv;
                        }
                    }
                    if let Some(slot) = out.get_mut((oy * gw + ox) * d + c) {
                        *slot = v as f32;
                    }
                }
            }
        }
        let mut all = cls.to_vec();
        all.extend(out);
        Tensor::from_data(TensorData::new(all, [1, 1 + gh * gw, d]), &device)
    }
}

/// PyTorch's bicubic resampling weights (`upsample_bicubic2d`, `align_corners=False`,
/// A = -0.75, indices clamped to the border) from `input` to `output` samples: per output
/// sample, four (input index, weight) pairs.
fn bicubic_weights(input: usize, output: usize) -> Vec<[(usize, f64); 4]> {
    const A: f64 = -0.75;
    let cc1 = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let cc2 = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    // PyTorch computes the scale in f32 from the sizes (`area_pixel_compute_scale`).
    let scale = f64::from(input as f32 / output as f32);
    let last = input.saturating_sub(1) as i64;
    (0..output)
        .map(|o| {
            let real = scale * (o as f64 + 0.5) - 0.5;
            let base = real.floor();
            let t = real - base;
            let weights = [cc2(t + 1.0), cc1(t), cc1(1.0 - t), cc2(2.0 - t)];
            let mut taps = [(0usize, 0f64); 4];
            for (k, (tap, w)) in taps.iter_mut().zip(weights).enumerate() {
                let index = (base as i64 - 1 + k as i64).clamp(0, last) as usize;
                *tap = (index, w);
            }
            taps
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_weights_sum_to_one_and_identity_is_exact() {
        for (i, o) in [(4, 5), (4, 6), (37, 16), (4, 4)] {
            for taps in bicubic_weights(i, o) {
                let sum: f64 = taps.iter().map(|t| t.1).sum();
                assert!((sum - 1.0).abs() < 1e-12, "{i} -> {o}: {sum}");
            }
        }
        // Same size: the weight of the sample itself is 1.
        for (o, taps) in bicubic_weights(4, 4).iter().enumerate() {
            assert!(taps.iter().any(|&(i, w)| i == o && (w - 1.0).abs() < 1e-12));
        }
    }
}
