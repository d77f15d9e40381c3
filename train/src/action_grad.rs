//! The guidance gradient `grad_A (O . a(A))` of the action encoder written out by hand, for
//! the robot's control loop: one chunk per call, where burn's autodiff spends its time on
//! building and walking a graph of a few dozen tiny tensors (0.7 ms a call on this machine's
//! CPU) and the arithmetic is about 0.1 MFLOP. Same function as [`crate::ActionEncoder`]
//! followed by L2 normalisation; checked against the autodiff gradient (which is checked
//! against PyTorch) in the tests.

// Every index below is into a buffer this module sized from the same dimensions.
#![cfg_attr(
    not(test),
    expect(
        clippy::indexing_slicing,
        reason = "buffers sized from the layer dimensions they are indexed by"
    )
)]

use crate::cpm::ActionEncoder;
use crate::error::{Result, invalid};
use crate::nn::values_of;

/// One 1-D convolution, kernel 3, padding 1: weight `[out][in][3]`, bias `[out]`.
#[derive(Debug, Clone)]
struct Conv {
    inputs: usize,
    outputs: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// A Linear layer: weight `[in][out]` (burn's layout), bias `[out]`.
#[derive(Debug, Clone)]
struct Dense {
    inputs: usize,
    outputs: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// The action encoder's weights as plain arrays.
#[derive(Debug, Clone)]
pub(crate) struct ActionGrad {
    horizon: usize,
    conv1: Conv,
    conv2: Conv,
    fc1: Dense,
    fc2: Dense,
}

fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2))
}

fn gelu_grad(x: f32) -> f32 {
    let pdf = (-0.5 * x * x).exp() * (0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2);
    0.5 * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2)) + x * pdf
}

impl Conv {
    fn read(conv: &burn::nn::conv::Conv1d, what: &'static str) -> Result<Self> {
        let [outputs, inputs, kernel] = conv.weight.val().dims();
        if kernel != 3 {
            return Err(invalid(what, "kernel 3", kernel));
        }
        let bias = match &conv.bias {
            Some(b) => values_of(b.val(), what)?,
            None => vec![0.0; outputs],
        };
        Ok(Conv {
            inputs,
            outputs,
            weight: values_of(conv.weight.val(), what)?,
            bias,
        })
    }

    /// `x`: `[inputs][len]`; out `[outputs][len]`.
    fn forward(&self, x: &[f32], len: usize) -> Vec<f32> {
        let mut y = vec![0f32; self.outputs * len];
        for o in 0..self.outputs {
            for t in 0..len {
                let mut sum = self.bias[o];
                for i in 0..self.inputs {
                    let w = &self.weight[(o * self.inputs + i) * 3..(o * self.inputs + i) * 3 + 3];
                    for (k, wk) in w.iter().enumerate() {
                        // Input position t + k - 1, zero outside.
                        if let Some(p) = (t + k).checked_sub(1).filter(|p| *p < len) {
                            sum += wk * x[i * len + p];
                        }
                    }
                }
                y[o * len + t] = sum;
            }
        }
        y
    }

    /// The gradient with respect to the input given `dy` `[outputs][len]`.
    fn backward(&self, dy: &[f32], len: usize) -> Vec<f32> {
        let mut dx = vec![0f32; self.inputs * len];
        for o in 0..self.outputs {
            for t in 0..len {
                let g = dy[o * len + t];
                for i in 0..self.inputs {
                    let w = &self.weight[(o * self.inputs + i) * 3..(o * self.inputs + i) * 3 + 3];
                    for (k, wk) in w.iter().enumerate() {
                        if let Some(p) = (t + k).checked_sub(1).filter(|p| *p < len) {
                            dx[i * len + p] += wk * g;
                        }
                    }
                }
            }
        }
        dx
    }
}

impl Dense {
    fn read(linear: &burn::nn::Linear, what: &'static str) -> Result<Self> {
        let [inputs, outputs] = linear.weight.val().dims();
        let bias = match &linear.bias {
            Some(b) => values_of(b.val(), what)?,
            None => vec![0.0; outputs],
        };
        Ok(Dense {
            inputs,
            outputs,
            weight: values_of(linear.weight.val(), what)?,
            bias,
        })
    }

    fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = self.bias.clone();
        for (i, xi) in x.iter().enumerate() {
            let row = &self.weight[i * self.outputs..(i + 1) * self.outputs];
            for (yj, wij) in y.iter_mut().zip(row) {
                *yj += xi * wij;
            }
        }
        y
    }

    fn backward(&self, dy: &[f32]) -> Vec<f32> {
        (0..self.inputs)
            .map(|i| {
                let row = &self.weight[i * self.outputs..(i + 1) * self.outputs];
                row.iter().zip(dy).map(|(w, g)| w * g).sum()
            })
            .collect()
    }
}

impl ActionGrad {
    /// The weights of `encoder` for chunks of `horizon` steps.
    pub(crate) fn new(encoder: &ActionEncoder, horizon: usize) -> Result<Self> {
        let grad = ActionGrad {
            horizon,
            conv1: Conv::read(&encoder.conv1, "action conv1")?,
            conv2: Conv::read(&encoder.conv2, "action conv2")?,
            fc1: Dense::read(&encoder.fc1, "action fc1")?,
            fc2: Dense::read(&encoder.fc2, "action fc2")?,
        };
        if grad.fc1.inputs != grad.conv2.outputs * horizon || grad.conv2.inputs != grad.conv1.outputs {
            return Err(invalid(
                "action encoder",
                format!("layers that chain over a horizon of {horizon}"),
                format!(
                    "conv {} -> {}, fc1 from {}",
                    grad.conv1.outputs, grad.conv2.inputs, grad.fc1.inputs
                ),
            ));
        }
        Ok(grad)
    }

    /// Values per chunk (`horizon * action_dim`).
    pub(crate) fn chunk_len(&self) -> usize {
        self.horizon * self.conv1.inputs
    }

    /// `O . a(x)` and its gradient with respect to `x` (`[horizon][action_dim]`, row-major),
    /// for the L2-normalised observation embedding `o`.
    pub(crate) fn score_and_gradient(&self, o: &[f32], x: &[f32]) -> (f32, Vec<f32>) {
        let (h, a) = (self.horizon, self.conv1.inputs);
        // [horizon][action_dim] -> [action_dim][horizon], as the encoder's swap_dims.
        let mut xin = vec![0f32; a * h];
        for t in 0..h {
            for i in 0..a {
                xin[i * h + t] = x[t * a + i];
            }
        }
        let y1 = self.conv1.forward(&xin, h);
        let h1: Vec<f32> = y1.iter().map(|v| gelu(*v)).collect();
        let y2 = self.conv2.forward(&h1, h);
        let h2: Vec<f32> = y2.iter().map(|v| gelu(*v)).collect();
        let z1 = self.fc1.forward(&h2);
        let g1: Vec<f32> = z1.iter().map(|v| gelu(*v)).collect();
        let z2 = self.fc2.forward(&g1);
        // l2_normalize: z / max(|z|, eps) as crate::nn does.
        let norm = z2.iter().map(|v| v * v).sum::<f32>().sqrt().max(crate::nn::L2_EPS);
        let emb: Vec<f32> = z2.iter().map(|v| v / norm).collect();
        let score: f32 = emb.iter().zip(o).map(|(e, o)| e * o).sum();
        // d(o . z/|z|)/dz = (o - e (e . o)) / |z|.
        let dz2: Vec<f32> = o.iter().zip(&emb).map(|(o, e)| (o - e * score) / norm).collect();
        let dg1 = self.fc2.backward(&dz2);
        let dz1: Vec<f32> = dg1.iter().zip(&z1).map(|(g, z)| g * gelu_grad(*z)).collect();
        let dh2 = self.fc1.backward(&dz1);
        let dy2: Vec<f32> = dh2.iter().zip(&y2).map(|(g, y)| g * gelu_grad(*y)).collect();
        let dh1 = self.conv2.backward(&dy2, h);
        let dy1: Vec<f32> = dh1.iter().zip(&y1).map(|(g, y)| g * gelu_grad(*y)).collect();
        let dxin = self.conv1.backward(&dy1, h);
        let mut dx = vec![0f32; h * a];
        for t in 0..h {
            for i in 0..a {
                dx[t * a + i] = dxin[i * h + t];
            }
        }
        (score, dx)
    }
}
