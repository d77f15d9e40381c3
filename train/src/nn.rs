//! Building blocks shared by the CPM's fusion transformer and the DINOv2 encoder: pre-norm
//! transformer blocks (multi-head self-attention with separate query/key/value projections,
//! a GELU MLP, optional layer scale), and the tensor helpers the models use.

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{gelu, softmax};

/// Multi-head self-attention, `softmax(q k^T / sqrt(d_head)) v`, then an output projection.
#[derive(Module, Debug)]
pub struct Attention {
    /// Query projection.
    pub query: Linear,
    /// Key projection.
    pub key: Linear,
    /// Value projection.
    pub value: Linear,
    /// Output projection.
    pub proj: Linear,
    heads: usize,
}

impl Attention {
    /// Random initialisation.
    pub fn new(d_model: usize, heads: usize, device: &Device) -> Self {
        let linear = || LinearConfig::new(d_model, d_model).init(device);
        Attention {
            query: linear(),
            key: linear(),
            value: linear(),
            proj: linear(),
            heads,
        }
    }

    /// `x`: `[batch, tokens, d_model]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = x.dims();
        let dh = d / self.heads;
        let split = |y: Tensor<3>| y.reshape([b, t, self.heads, dh]).swap_dims(1, 2);
        let q = split(self.query.forward(x.clone()));
        let k = split(self.key.forward(x.clone()));
        let v = split(self.value.forward(x));
        let weights = softmax(q.matmul(k.swap_dims(2, 3)).div_scalar((dh as f64).sqrt()), 3);
        self.proj.forward(weights.matmul(v).swap_dims(1, 2).reshape([b, t, d]))
    }
}

/// Two linear layers with an exact (erf) GELU between them.
#[derive(Module, Debug)]
pub struct Mlp {
    /// `d_model -> hidden`.
    pub fc1: Linear,
    /// `hidden -> d_model`.
    pub fc2: Linear,
}

impl Mlp {
    /// Random initialisation.
    pub fn new(d_model: usize, hidden: usize, device: &Device) -> Self {
        Mlp {
            fc1: LinearConfig::new(d_model, hidden).init(device),
            fc2: LinearConfig::new(hidden, d_model).init(device),
        }
    }

    /// Applies the MLP on the last dimension.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.fc2.forward(gelu(self.fc1.forward(x)))
    }
}

/// DINOv2's per-channel residual scale.
#[derive(Module, Debug)]
pub struct LayerScale {
    /// `[d_model]`, initialised to a small value (DINOv2: 1.0 in the config, 1e-5 in training).
    pub lambda1: Param<Tensor<1>>,
}

/// A pre-norm transformer block: `x + ls1(attn(norm1(x)))`, then `x + ls2(mlp(norm2(x)))`.
#[derive(Module, Debug)]
pub struct Block {
    /// Before attention.
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn: Attention,
    /// Layer scale after attention (DINOv2), or none (the CPM's fusion).
    pub layer_scale1: Option<LayerScale>,
    /// Before the MLP.
    pub norm2: LayerNorm,
    /// The MLP.
    pub mlp: Mlp,
    /// Layer scale after the MLP.
    pub layer_scale2: Option<LayerScale>,
}

/// The shape of a [`Block`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockShape {
    /// Token width.
    pub d_model: usize,
    /// Attention heads (dividing `d_model`).
    pub heads: usize,
    /// MLP hidden width.
    pub mlp_hidden: usize,
    /// LayerNorm epsilon (PyTorch's default 1e-5; DINOv2 1e-6).
    pub layer_norm_eps: f64,
    /// With DINOv2's layer scale, initialised to this value.
    pub layer_scale: Option<f32>,
}

impl Block {
    /// Random initialisation.
    pub fn new(shape: BlockShape, device: &Device) -> Self {
        let norm = || {
            LayerNormConfig::new(shape.d_model)
                .with_epsilon(shape.layer_norm_eps)
                .init(device)
        };
        let scale = || {
            shape.layer_scale.map(|value| LayerScale {
                lambda1: Param::from_tensor(Tensor::full([shape.d_model], value, device)),
            })
        };
        Block {
            norm1: norm(),
            attn: Attention::new(shape.d_model, shape.heads, device),
            layer_scale1: scale(),
            norm2: norm(),
            mlp: Mlp::new(shape.d_model, shape.mlp_hidden, device),
            layer_scale2: scale(),
        }
    }

    /// `x`: `[batch, tokens, d_model]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.attn.forward(self.norm1.forward(x.clone()));
        let x = x + scaled(h, self.layer_scale1.as_ref());
        let h = self.mlp.forward(self.norm2.forward(x.clone()));
        x + scaled(h, self.layer_scale2.as_ref())
    }
}

fn scaled(h: Tensor<3>, scale: Option<&LayerScale>) -> Tensor<3> {
    match scale {
        Some(scale) => {
            let [d] = scale.lambda1.val().dims();
            h * scale.lambda1.val().reshape([1, 1, d])
        }
        None => h,
    }
}

/// `x / max(||x||, 1e-12)` over the last dimension (PyTorch's `F.normalize`).
pub fn l2_normalize(x: Tensor<2>) -> Tensor<2> {
    let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(L2_EPS);
    x / norm
}

/// The floor of the norm [`l2_normalize`] divides by.
pub(crate) const L2_EPS: f32 = 1e-12;

/// A tensor's values as f32, or an error naming what was read (instead of an empty vector
/// that a caller would take for data).
pub(crate) fn values_of<const D: usize>(tensor: Tensor<D>, what: &'static str) -> crate::error::Result<Vec<f32>> {
    tensor
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| crate::error::invalid(what, "f32 values", format!("{e:?}")))
}

/// ImageNet's per-channel mean and standard deviation (what DINOv2, torchvision's ResNet18
/// and the small encoder are fed).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// RGB `u8` images, `[n, side_h, side_w, 3]` row-major, to a normalised `[n, 3, h, w]` tensor.
pub fn images_to_tensor(pixels: &[u8], n: usize, height: usize, width: usize, device: &Device) -> Tensor<4> {
    let plane = height * width;
    let mut values = vec![0f32; n * 3 * plane];
    for (i, pixel) in pixels.chunks_exact(3).take(n * plane).enumerate() {
        let (image, offset) = (i / plane, i % plane);
        for (c, &v) in pixel.iter().enumerate() {
            let at = (image * 3 + c) * plane + offset;
            if let (Some(slot), Some(mean), Some(std)) = (values.get_mut(at), IMAGENET_MEAN.get(c), IMAGENET_STD.get(c))
            {
                *slot = (f32::from(v) / 255.0 - mean) / std;
            }
        }
    }
    Tensor::from_data(TensorData::new(values, [n, 3, height, width]), device)
}
