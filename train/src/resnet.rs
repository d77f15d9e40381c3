//! ResNet18 with the weights of a torchvision `resnet18().state_dict()` saved as safetensors
//! (the ablation's co-trained encoder in the paper's appendix), without the classifier: the
//! `layer4` feature map as tokens and its global average as the pooled embedding.
//!
//! torchvision's layout: `conv1` 7x7/2, `bn1`, ReLU, 3x3/2 max pool, four stages of two basic
//! blocks (64, 128, 256, 512 channels; the first block of stages 2-4 strided with a 1x1
//! `downsample.0` convolution and `downsample.1` batch norm), batch norms with eps 1e-5.
//! Batch norm uses its running statistics where the device does not train it (inference,
//! or a frozen encoder), and batch statistics where it is co-trained.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d, Relu};
use burn::prelude::*;

use crate::error::Result;
use crate::weights::{Naming, WeightFile};

/// torchvision's batch-norm epsilon.
const BN_EPS: f64 = 1e-5;

fn conv(input: usize, output: usize, kernel: usize, stride: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([input, output], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(
            kernel / 2,
            kernel / 2,
            kernel / 2,
            kernel / 2,
        ))
        .with_bias(false)
        .init(device)
}

fn batch_norm(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels).with_epsilon(BN_EPS).init(device)
}

/// The 1x1 strided projection of a stage's first block (`downsample.0`, `downsample.1`).
#[derive(Module, Debug)]
pub struct Downsample {
    /// `downsample.0`.
    pub conv: Conv2d,
    /// `downsample.1`.
    pub bn: BatchNorm,
}

/// torchvision's `BasicBlock`: two 3x3 convolutions with a residual connection.
#[derive(Module, Debug)]
pub struct BasicBlock {
    /// First 3x3 convolution (strided in a stage's first block).
    pub conv1: Conv2d,
    /// Its batch norm.
    pub bn1: BatchNorm,
    /// Second 3x3 convolution.
    pub conv2: Conv2d,
    /// Its batch norm.
    pub bn2: BatchNorm,
    /// The residual's projection where the shape changes.
    pub downsample: Option<Downsample>,
    relu: Relu,
}

impl BasicBlock {
    fn new(input: usize, output: usize, stride: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || input != output).then(|| Downsample {
            conv: Conv2dConfig::new([input, output], [1, 1])
                .with_stride([stride, stride])
                .with_bias(false)
                .init(device),
            bn: batch_norm(output, device),
        });
        BasicBlock {
            conv1: conv(input, output, 3, stride, device),
            bn1: batch_norm(output, device),
            conv2: conv(output, output, 3, 1, device),
            bn2: batch_norm(output, device),
            downsample,
            relu: Relu::new(),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.bn.forward(d.conv.forward(x.clone())),
            None => x.clone(),
        };
        let y = self.relu.forward(self.bn1.forward(self.conv1.forward(x)));
        let y = self.bn2.forward(self.conv2.forward(y));
        self.relu.forward(y + identity)
    }
}

/// ResNet18's trunk (no `fc`).
#[derive(Module, Debug)]
pub struct ResNet18 {
    /// The 7x7/2 stem convolution.
    pub conv1: Conv2d,
    /// Its batch norm.
    pub bn1: BatchNorm,
    /// 64 channels.
    pub layer1: Vec<BasicBlock>,
    /// 128 channels, stride 2.
    pub layer2: Vec<BasicBlock>,
    /// 256 channels, stride 2.
    pub layer3: Vec<BasicBlock>,
    /// 512 channels, stride 2.
    pub layer4: Vec<BasicBlock>,
    maxpool: MaxPool2d,
    relu: Relu,
}

/// The encoder's outputs.
#[derive(Debug, Clone)]
pub struct ResNetOutput {
    /// `layer4`'s feature map as tokens, `[batch, h/32 * w/32, 512]` (row-major positions).
    pub tokens: Tensor<3>,
    /// Its global average (torchvision's `avgpool` output), `[batch, 512]`.
    pub pooled: Tensor<2>,
}

/// torchvision's names for the burn paths of [`ResNet18`] (its `downsample` is a Sequential).
#[derive(Debug, Clone, Copy, Default)]
pub struct TorchvisionNaming;

impl Naming for TorchvisionNaming {
    fn name(&self, path: &str) -> String {
        path.replace(".downsample.conv.", ".downsample.0.")
            .replace(".downsample.bn.", ".downsample.1.")
    }
}

impl ResNet18 {
    /// Output width of torchvision's trunk.
    pub const WIDTH: usize = 512;

    /// torchvision's stem width (`layer1`'s channels; the stages double it).
    pub const BASE_WIDTH: usize = 64;

    /// A randomly initialised trunk of torchvision's widths.
    pub fn new(device: &Device) -> Self {
        Self::with_base_width(Self::BASE_WIDTH, device)
    }

    /// A randomly initialised trunk whose stem has `base` channels (torchvision: 64), the
    /// stages `base`, `2 base`, `4 base` and `8 base`: the same layers, narrower, for tests
    /// and small machines. Only `base = 64` takes torchvision's weights.
    pub fn with_base_width(base: usize, device: &Device) -> Self {
        let stage = |input: usize, output: usize, stride: usize| {
            vec![
                BasicBlock::new(input, output, stride, device),
                BasicBlock::new(output, output, 1, device),
            ]
        };
        ResNet18 {
            conv1: conv(3, base, 7, 2, device),
            bn1: batch_norm(base, device),
            layer1: stage(base, base, 1),
            layer2: stage(base, 2 * base, 2),
            layer3: stage(2 * base, 4 * base, 2),
            layer4: stage(4 * base, 8 * base, 2),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            relu: Relu::new(),
        }
    }

    /// Loads a torchvision `resnet18` state dict saved as safetensors (`fc.*` and
    /// `num_batches_tracked` are not read).
    pub fn from_torchvision(weights: &WeightFile, device: &Device) -> Result<Self> {
        weights.load(ResNet18::new(device), &TorchvisionNaming)
    }

    /// `pixels`: normalised `[batch, 3, h, w]` (ImageNet mean and std, as torchvision's
    /// weights expect).
    pub fn forward(&self, pixels: Tensor<4>) -> ResNetOutput {
        let x = self.relu.forward(self.bn1.forward(self.conv1.forward(pixels)));
        let mut x = self.maxpool.forward(x);
        for block in self
            .layer1
            .iter()
            .chain(&self.layer2)
            .chain(&self.layer3)
            .chain(&self.layer4)
        {
            x = block.forward(x);
        }
        let [b, c, h, w] = x.dims();
        let tokens = x.reshape([b, c, h * w]).swap_dims(1, 2);
        let pooled = tokens.clone().mean_dim(1).reshape([b, c]);
        ResNetOutput { tokens, pooled }
    }
}
