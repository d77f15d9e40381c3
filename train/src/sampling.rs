//! The sampling loops of the base policies with TouchGuide (Alg. 1), for any policy that
//! predicts the noise (diffusion) or the velocity (flow matching) of a batch of action chunks.
//!
//! - Diffusion: diffusers' `DDPMScheduler.step` as Diffusion Policy configures it (epsilon
//!   prediction, `fixed_small` variance, samples clipped to [-1, 1]), inference steps equal to
//!   training steps; checked against diffusers' own output (`fixtures/ddpm_reference.py`).
//! - Flow matching: pi0's Euler loop, `x <- x + dt v`, `dt = -1 / N`, from `t = 1` (noise).
//!
//! The CPM's gradient enters through [`FeasibilityGradient`]; [`CpmGuide`] is the burn CPM
//! with its observation embedding computed once per call (it does not depend on the action).

use burn::prelude::*;
use touchline_transforms::{DdpmSchedule, DrawKey, DrawStream};

use crate::action_grad::ActionGrad;
use crate::cpm::{Cpm, Observation};
use crate::error::{Result, invalid};
use crate::guidance::{GuidanceSteps, Sampler, SamplingStep, guide_epsilon, guide_velocity, guided_steps};
use crate::nn::values_of;

/// A base policy: what it predicts for noisy actions at one step (its observation is its own
/// business: a real policy holds the encoded images, the toy one needs none).
pub trait BasePolicy {
    /// Diffusion (predicts the noise) or flow matching (predicts the velocity).
    fn sampler(&self) -> Sampler;
    /// The prediction for `x` (`[batch, horizon, action_dim]` flattened) at `step`
    /// (`step.time` is diffusers' timestep or the flow time `t`).
    fn predict(&self, x: &[f32], step: &SamplingStep) -> Result<Vec<f32>>;
}

/// `grad_A s` of a feasibility score for a batch of noisy action chunks.
pub trait FeasibilityGradient {
    /// The gradient of each sample's score with respect to its own actions, same layout as `x`.
    fn gradient(&mut self, x: &[f32]) -> Result<Vec<f32>>;
}

/// How to guide.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guidance {
    /// The guidance scale `eta` (DP: 3-4; pi0.5: 10).
    pub eta: f32,
    /// Which steps (DP: `Last(10..20)` of 100; pi0.5: `Fraction(0.3)` of 10).
    pub steps: GuidanceSteps,
}

/// What to sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleShape {
    /// Chunks sampled together.
    pub batch: usize,
    /// Steps per chunk.
    pub horizon: usize,
    /// Dimensions per step.
    pub action_dim: usize,
}

impl SampleShape {
    fn len(self) -> usize {
        self.batch * self.horizon * self.action_dim
    }
}

/// diffusers' `DDPMScheduler.step` (epsilon prediction, `fixed_small`, `clip_sample` at 1):
/// from `x_t` and the predicted noise to `x_{t-1}`, with `variance_noise ~ N(0, I)` (unused
/// at `t = 0`).
pub fn ddpm_step(
    schedule: &DdpmSchedule,
    t: usize,
    x: &[f32],
    eps: &[f32],
    variance_noise: &[f32],
) -> Result<Vec<f32>> {
    let abar = |k: Option<usize>| -> Result<f64> {
        match k {
            None => Ok(1.0),
            Some(k) => schedule
                .alphas_cumprod
                .get(k)
                .copied()
                .ok_or_else(|| invalid("timestep", format!("< {}", schedule.steps()), k)),
        }
    };
    if x.len() != eps.len() || (t > 0 && variance_noise.len() != x.len()) {
        return Err(invalid(
            "ddpm step",
            format!("{} values in every input", x.len()),
            eps.len(),
        ));
    }
    let alpha_prod_t = abar(Some(t))?;
    let alpha_prod_prev = abar(t.checked_sub(1))?;
    let beta_prod_t = 1.0 - alpha_prod_t;
    let beta_prod_prev = 1.0 - alpha_prod_prev;
    let current_alpha = alpha_prod_t / alpha_prod_prev;
    let current_beta = 1.0 - current_alpha;
    let coeff_original = alpha_prod_prev.sqrt() * current_beta / beta_prod_t;
    let coeff_current = current_alpha.sqrt() * beta_prod_prev / beta_prod_t;
    let std = if t > 0 {
        (beta_prod_prev / beta_prod_t * current_beta).max(1e-20).sqrt()
    } else {
        0.0
    };
    Ok(x.iter()
        .zip(eps)
        .enumerate()
        .map(|(i, (&x, &e))| {
            let original = ((f64::from(x) - beta_prod_t.sqrt() * f64::from(e)) / alpha_prod_t.sqrt()).clamp(-1.0, 1.0);
            let mean = coeff_original * original + coeff_current * f64::from(x);
            let noise = if t > 0 {
                variance_noise.get(i).copied().unwrap_or(0.0)
            } else {
                0.0
            };
            (mean + std * f64::from(noise)) as f32
        })
        .collect())
}

/// Runs the policy's sampling loop from `N(0, I)` (drawn from `seed`), guided on the steps
/// `guidance` selects when a gradient is given. `schedule` is the diffusion policy's (its
/// length is the number of steps); a flow policy takes `flow_steps` Euler steps.
pub fn sample(
    policy: &dyn BasePolicy,
    shape: SampleShape,
    schedule: &DdpmSchedule,
    flow_steps: usize,
    guide: Option<(&mut dyn FeasibilityGradient, Guidance)>,
    seed: u64,
) -> Result<Vec<f32>> {
    let sampler = policy.sampler();
    let total = match sampler {
        Sampler::Diffusion => schedule.steps(),
        Sampler::FlowMatching => flow_steps,
    };
    let (mut gradient, guidance) = match guide {
        Some((g, guidance)) => (Some(g), guidance),
        None => (
            None,
            Guidance {
                eta: 0.0,
                steps: GuidanceSteps::Last(0),
            },
        ),
    };
    let steps = guided_steps(sampler, total, guidance.steps)?;
    let draw = |stream_index: u32| DrawKey {
        seed,
        epoch: stream_index,
        sample: 0,
    };
    let mut x = draw(0).normals(DrawStream::Epsilon, shape.len());
    for step in &steps {
        let mut prediction = policy.predict(&x, step)?;
        if prediction.len() != x.len() {
            return Err(invalid(
                "policy prediction",
                format!("{} values", x.len()),
                prediction.len(),
            ));
        }
        if let (true, Some(gradient)) = (step.guided, gradient.as_deref_mut()) {
            let g = gradient.gradient(&x)?;
            prediction = match sampler {
                Sampler::Diffusion => {
                    let abar = schedule.alphas_cumprod.get(step.time as usize).copied().unwrap_or(1.0);
                    guide_epsilon(&prediction, &g, guidance.eta, abar)?
                }
                Sampler::FlowMatching => guide_velocity(&prediction, &g, guidance.eta, step.time)?,
            };
        }
        x = match sampler {
            Sampler::Diffusion => {
                let t = step.time as usize;
                let noise = if t > 0 {
                    draw(step.iteration as u32 + 1).normals(DrawStream::Epsilon, x.len())
                } else {
                    Vec::new()
                };
                ddpm_step(schedule, t, &x, &prediction, &noise)?
            }
            Sampler::FlowMatching => {
                let dt = -1.0 / total as f32;
                x.iter().zip(&prediction).map(|(x, v)| x + dt * v).collect()
            }
        };
    }
    Ok(x)
}

/// The burn CPM as a [`FeasibilityGradient`] for one observation per chunk: `O_t` is computed
/// once (it does not depend on the action); each call runs the action encoder and its
/// gradient written out by hand (`action_grad`, the same function as burn's autodiff of it,
/// which [`CpmGuide::score_and_gradient_autodiff`] keeps as the reference).
#[derive(Debug)]
pub struct CpmGuide<'a> {
    cpm: &'a Cpm,
    observation: Tensor<2>,
    rows: Vec<f32>,
    grad: ActionGrad,
    horizon: usize,
    action_dim: usize,
    /// The policy's chunk the guide receives: its steps, and the step the CPM's chunk starts at.
    policy: PolicyChunk,
}

/// How a policy's action chunk lines up with the CPM's. LeRobot's Diffusion Policy predicts
/// `horizon` steps starting `n_obs_steps - 1` frames before the current one
/// (`action_delta_indices = range(1 - n_obs_steps, 1 - n_obs_steps + horizon)`; it executes
/// `actions[:, n_obs_steps - 1 : ...]`), while the CPM's chunk starts at the current frame:
/// the guide scores the slice `start .. start + cpm_horizon` and leaves the gradient of the
/// other steps at zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicyChunk {
    /// Steps of the policy's chunk.
    pub horizon: usize,
    /// The policy chunk's step that is the current frame (Diffusion Policy: `n_obs_steps - 1`;
    /// pi0's chunks start at the current frame: 0).
    pub start: usize,
}

impl PolicyChunk {
    /// Diffusion Policy's alignment: `horizon` steps from `n_obs_steps - 1` frames back.
    pub fn diffusion_policy(horizon: usize, n_obs_steps: usize) -> Self {
        PolicyChunk {
            horizon,
            start: n_obs_steps.saturating_sub(1),
        }
    }
}

impl<'a> CpmGuide<'a> {
    /// `cpm` (on an autodiff device for the autodiff reference path); `obs` holds one
    /// observation per chunk to be sampled.
    pub fn new(cpm: &'a Cpm, obs: &Observation, horizon: usize, action_dim: usize) -> Result<Self> {
        let observation = cpm.observe(obs).detach();
        let grad = ActionGrad::new(&cpm.action, horizon)?;
        if grad.chunk_len() != horizon * action_dim {
            return Err(invalid(
                "guided chunk",
                format!("{} values per chunk (the CPM's)", grad.chunk_len()),
                format!("{horizon} x {action_dim}"),
            ));
        }
        Ok(CpmGuide {
            cpm,
            rows: values_of(observation.clone(), "observation embeddings")?,
            observation,
            grad,
            horizon,
            action_dim,
            policy: PolicyChunk { horizon, start: 0 },
        })
    }

    /// Guides a policy whose chunks are laid out as `policy` says: the guide takes and
    /// returns whole policy chunks (`policy.horizon x action_dim`) and scores the CPM's
    /// `horizon` steps from `policy.start`.
    pub fn aligned_to(mut self, policy: PolicyChunk) -> Result<Self> {
        if policy.start + self.horizon > policy.horizon {
            return Err(invalid(
                "policy chunk",
                format!(
                    "at least start + {} steps (the CPM's chunk from the current frame)",
                    self.horizon
                ),
                format!("{} steps from start {}", policy.horizon, policy.start),
            ));
        }
        self.policy = policy;
        Ok(self)
    }

    fn check(&self, x: &[f32]) -> Result<usize> {
        let [batch, _] = self.observation.dims();
        let per = self.policy.horizon * self.action_dim;
        if x.len() != batch * per {
            return Err(invalid(
                "guided actions",
                format!("{batch} chunks of {} x {}", self.policy.horizon, self.action_dim),
                format!("{} values", x.len()),
            ));
        }
        Ok(batch)
    }

    /// The CPM's slice of each policy chunk, concatenated.
    fn cpm_slices(&self, x: &[f32]) -> Vec<f32> {
        let per = self.policy.horizon * self.action_dim;
        let (from, len) = (self.policy.start * self.action_dim, self.horizon * self.action_dim);
        x.chunks_exact(per.max(1))
            .flat_map(|chunk| chunk.get(from..from + len).unwrap_or_default().iter().copied())
            .collect()
    }

    /// Spreads per-slice gradients back onto whole policy chunks (zero off the slice).
    fn to_policy_chunks(&self, slices: &[f32]) -> Vec<f32> {
        let (per, len) = (self.policy.horizon * self.action_dim, self.horizon * self.action_dim);
        let from = self.policy.start * self.action_dim;
        let mut out = Vec::with_capacity(slices.len() / len.max(1) * per);
        for slice in slices.chunks_exact(len.max(1)) {
            out.extend(std::iter::repeat_n(0.0, from));
            out.extend_from_slice(slice);
            out.extend(std::iter::repeat_n(0.0, per - from - len));
        }
        out
    }

    /// Each chunk's score `O_i . a_i` and its gradient with respect to the chunk.
    pub fn score_and_gradient(&self, x: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let batch = self.check(x)?;
        let x = self.cpm_slices(x);
        let per = self.horizon * self.action_dim;
        let width = self.rows.len() / batch.max(1);
        let (mut scores, mut gradient) = (Vec::with_capacity(batch), Vec::with_capacity(x.len()));
        for (o, chunk) in self.rows.chunks_exact(width.max(1)).zip(x.chunks_exact(per)) {
            let (s, g) = self.grad.score_and_gradient(o, chunk);
            scores.push(s);
            gradient.extend(g);
        }
        Ok((scores, self.to_policy_chunks(&gradient)))
    }

    /// The same through burn's autodiff (needs an autodiff device): the reference the
    /// hand-written gradient is tested against.
    pub fn score_and_gradient_autodiff(&self, x: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let batch = self.check(x)?;
        let device = self.observation.device();
        let actions: Tensor<3> = Tensor::from_data(
            TensorData::new(self.cpm_slices(x), [batch, self.horizon, self.action_dim]),
            &device,
        )
        .require_grad();
        let a = self.cpm.act(actions.clone());
        let scores = (self.observation.clone() * a).sum_dim(1).reshape([batch]);
        let values = values_of(scores.clone(), "feasibility scores")?;
        let grads = scores.sum().backward();
        let gradient = actions.grad(&grads).ok_or_else(|| {
            invalid(
                "cpm device",
                "an autodiff device (Device::flex().autodiff())",
                "a plain one",
            )
        })?;
        Ok((values, self.to_policy_chunks(&values_of(gradient, "score gradient")?)))
    }
}

impl FeasibilityGradient for CpmGuide<'_> {
    fn gradient(&mut self, x: &[f32]) -> Result<Vec<f32>> {
        self.score_and_gradient(x).map(|(_, g)| g)
    }
}

/// An analytic base policy: a Gaussian mixture over action chunks, `sum_m w_m N(mu_m, s^2 I)`,
/// whose noise prediction (diffusion, `x_t = sqrt(abar) x_0 + sqrt(1 - abar) eps`) and velocity
/// (flow, `x_t = (1 - t) x_0 + t eps`, `v = E[eps - x_0 | x_t]`) are exact.
#[derive(Debug, Clone)]
pub struct ToyGmmPolicy {
    /// Diffusion or flow.
    pub sampler: Sampler,
    /// The diffusion schedule (for `abar` of a timestep).
    pub schedule: DdpmSchedule,
    /// Component means, each one chunk (`horizon * action_dim` values).
    pub means: Vec<Vec<f32>>,
    /// Component weights (normalised here).
    pub weights: Vec<f64>,
    /// Component standard deviation `s`.
    pub std: f64,
}

impl ToyGmmPolicy {
    /// Responsibilities of each component for chunk `x` under `N(c mu_m, var I)`.
    fn responsibilities(&self, x: &[f32], c: f64, var: f64) -> Vec<f64> {
        let total: f64 = self.weights.iter().sum();
        let logs: Vec<f64> = self
            .means
            .iter()
            .zip(&self.weights)
            .map(|(mu, w)| {
                let d2: f64 = x
                    .iter()
                    .zip(mu)
                    .map(|(&x, &m)| (f64::from(x) - c * f64::from(m)).powi(2))
                    .sum();
                (w / total).ln() - d2 / (2.0 * var)
            })
            .collect();
        let max = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let exps: Vec<f64> = logs.iter().map(|l| (l - max).exp()).collect();
        let sum: f64 = exps.iter().sum();
        exps.into_iter().map(|e| e / sum).collect()
    }

    /// Which component a chunk is nearest to (for tests and the demo).
    pub fn nearest(&self, chunk: &[f32]) -> usize {
        let d2 = |mu: &Vec<f32>| -> f64 { chunk.iter().zip(mu).map(|(&x, &m)| f64::from(x - m).powi(2)).sum() };
        self.means
            .iter()
            .enumerate()
            .min_by(|a, b| d2(a.1).total_cmp(&d2(b.1)))
            .map_or(0, |(i, _)| i)
    }
}

impl BasePolicy for ToyGmmPolicy {
    fn sampler(&self) -> Sampler {
        self.sampler
    }

    fn predict(&self, x: &[f32], step: &SamplingStep) -> Result<Vec<f32>> {
        let per = self.means.first().map_or(0, Vec::len);
        if per == 0 || !x.len().is_multiple_of(per) {
            return Err(invalid(
                "toy policy input",
                format!("whole chunks of {per} values"),
                x.len(),
            ));
        }
        let s2 = self.std * self.std;
        let mut out = Vec::with_capacity(x.len());
        for chunk in x.chunks_exact(per) {
            match self.sampler {
                Sampler::Diffusion => {
                    let abar = self
                        .schedule
                        .alphas_cumprod
                        .get(step.time as usize)
                        .copied()
                        .unwrap_or(1.0);
                    let (c, var) = (abar.sqrt(), abar * s2 + 1.0 - abar);
                    let r = self.responsibilities(chunk, c, var);
                    // eps = -sqrt(1 - abar) * score, score = sum_m r_m (c mu_m - x) / var.
                    for (i, &xi) in chunk.iter().enumerate() {
                        let score: f64 = self
                            .means
                            .iter()
                            .zip(&r)
                            .map(|(mu, r)| r * (c * f64::from(mu.get(i).copied().unwrap_or(0.0)) - f64::from(xi)) / var)
                            .sum();
                        out.push((-(1.0 - abar).sqrt() * score) as f32);
                    }
                }
                Sampler::FlowMatching => {
                    let t = step.time;
                    let (c, var) = (1.0 - t, (1.0 - t).powi(2) * s2 + t * t);
                    let r = self.responsibilities(chunk, c, var);
                    for (i, &xi) in chunk.iter().enumerate() {
                        let v: f64 = self
                            .means
                            .iter()
                            .zip(&r)
                            .map(|(mu, r)| {
                                let mu = f64::from(mu.get(i).copied().unwrap_or(0.0));
                                let resid = f64::from(xi) - c * mu;
                                let x0 = mu + c * s2 / var * resid;
                                let eps = t / var * resid;
                                r * (eps - x0)
                            })
                            .sum();
                        out.push(v as f32);
                    }
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::weights::WeightFile;

    #[test]
    fn the_ddpm_step_matches_diffusers() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/ddpm_reference.safetensors");
        let file = WeightFile::open(&path).unwrap();
        let schedule = DdpmSchedule::squaredcos_cap_v2(100).unwrap();
        let (_, abar) = file.get("alphas_cumprod").unwrap();
        for (ours, theirs) in schedule.alphas_cumprod.iter().zip(abar) {
            assert!((*ours as f32 - theirs).abs() < 1e-6);
        }
        let (shape, x) = file.get("sample").unwrap();
        let n = shape[1] * shape[2] * shape[3];
        let (_, eps) = file.get("model_output").unwrap();
        let (_, noise) = file.get("variance_noise").unwrap();
        let (_, prev) = file.get("prev_sample").unwrap();
        let mut worst = 0f32;
        for (i, t) in (0..100).rev().enumerate() {
            let r = i * n..(i + 1) * n;
            let got = ddpm_step(&schedule, t, &x[r.clone()], &eps[r.clone()], &noise[r.clone()]).unwrap();
            for (g, e) in got.iter().zip(&prev[r]) {
                worst = worst.max((g - e).abs());
            }
        }
        assert!(worst < 1e-5, "max difference from diffusers {worst}");
    }

    fn toy(sampler: Sampler) -> ToyGmmPolicy {
        ToyGmmPolicy {
            sampler,
            schedule: DdpmSchedule::squaredcos_cap_v2(100).unwrap(),
            means: vec![vec![0.6; 4], vec![-0.6; 4]],
            weights: vec![0.5, 0.5],
            std: 0.05,
        }
    }

    /// A feasibility score peaked at one mode: `s = -|x - target|^2 / 2`.
    struct Toward(Vec<f32>);
    impl FeasibilityGradient for Toward {
        fn gradient(&mut self, x: &[f32]) -> Result<Vec<f32>> {
            Ok(x.chunks_exact(self.0.len())
                .flat_map(|c| c.iter().zip(&self.0).map(|(x, t)| t - x).collect::<Vec<_>>())
                .collect())
        }
    }

    fn share_in_first_mode(policy: &ToyGmmPolicy, samples: &[f32]) -> f64 {
        let chunks: Vec<&[f32]> = samples.chunks_exact(4).collect();
        chunks.iter().filter(|c| policy.nearest(c) == 0).count() as f64 / chunks.len() as f64
    }

    #[test]
    fn unguided_samples_land_on_the_mixture_and_zero_guided_steps_change_nothing() {
        for (sampler, flow_steps) in [(Sampler::Diffusion, 0), (Sampler::FlowMatching, 10)] {
            let policy = toy(sampler);
            let shape = SampleShape {
                batch: 200,
                horizon: 2,
                action_dim: 2,
            };
            let plain = sample(&policy, shape, &policy.schedule, flow_steps, None, 5).unwrap();
            let mut g = Toward(vec![0.6; 4]);
            let steps = match sampler {
                Sampler::Diffusion => GuidanceSteps::Last(0),
                Sampler::FlowMatching => GuidanceSteps::Fraction(0.0),
            };
            let zero = sample(
                &policy,
                shape,
                &policy.schedule,
                flow_steps,
                Some((&mut g, Guidance { eta: 4.0, steps })),
                5,
            )
            .unwrap();
            assert_eq!(
                plain, zero,
                "{sampler:?}: K_TG = 0 must reproduce the unguided sampler bit for bit"
            );
            // Every sample near a mode (within 4 std per value), about half in each.
            for chunk in plain.chunks_exact(4) {
                let mode = &policy.means[policy.nearest(chunk)];
                let d = chunk.iter().zip(mode).map(|(x, m)| (x - m).abs()).fold(0f32, f32::max);
                assert!(d < 0.3, "{sampler:?}: sample {chunk:?} is {d} from its mode");
            }
            let share = share_in_first_mode(&policy, &plain);
            assert!((0.35..0.65).contains(&share), "{sampler:?}: unguided share {share}");
        }
    }

    /// Mean distance of the samples nearest `mode` to `target`.
    fn distance_within_mode(policy: &ToyGmmPolicy, samples: &[f32], mode: usize, target: &[f32]) -> f64 {
        let inside: Vec<f64> = samples
            .chunks_exact(4)
            .filter(|c| policy.nearest(c) == mode)
            .map(|c| {
                c.iter()
                    .zip(target)
                    .map(|(x, t)| f64::from(x - t).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        inside.iter().sum::<f64>() / inside.len().max(1) as f64
    }

    #[test]
    fn guidance_moves_samples_toward_the_feasible_mode() {
        let shape = SampleShape {
            batch: 200,
            horizon: 2,
            action_dim: 2,
        };
        // The paper's step counts (DP: the last 20 of 100 DDPM steps; pi0.5: the last 0.3 of 10
        // flow steps, eta 10) refine the action inside the mode the policy chose: the feasible
        // optimum sits 0.1 per value off the centre of mode 0, and guided samples of that mode
        // must end at least 10 % closer to it (measured: 20 % for DDPM, 17 % for flow). DDPM
        // takes eta 40 here, not the paper's 4: the toy's modes are sharp (std 0.05), so its
        // prior pulls back harder than a trained policy's. Guiding from earlier on (the last 60
        // DDPM steps, 0.6 of the flow) also chooses the mode: its share rises by 25 points or
        // more (measured: 0.5 -> 1.0).
        let target = vec![0.7f32; 4];
        for (sampler, flow_steps, refine, choose) in [
            (
                Sampler::Diffusion,
                0,
                Guidance {
                    eta: 40.0,
                    steps: GuidanceSteps::Last(20),
                },
                Guidance {
                    eta: 4.0,
                    steps: GuidanceSteps::Last(60),
                },
            ),
            (
                Sampler::FlowMatching,
                10,
                Guidance {
                    eta: 10.0,
                    steps: GuidanceSteps::Fraction(0.3),
                },
                Guidance {
                    eta: 10.0,
                    steps: GuidanceSteps::Fraction(0.6),
                },
            ),
        ] {
            let policy = toy(sampler);
            let plain = sample(&policy, shape, &policy.schedule, flow_steps, None, 9).unwrap();
            let mut g = Toward(target.clone());
            let refined = sample(&policy, shape, &policy.schedule, flow_steps, Some((&mut g, refine)), 9).unwrap();
            let chosen = sample(&policy, shape, &policy.schedule, flow_steps, Some((&mut g, choose)), 9).unwrap();
            let (d_plain, d_refined) = (
                distance_within_mode(&policy, &plain, 0, &target),
                distance_within_mode(&policy, &refined, 0, &target),
            );
            let (before, after) = (
                share_in_first_mode(&policy, &plain),
                share_in_first_mode(&policy, &chosen),
            );
            eprintln!("{sampler:?}: distance {d_plain:.4} -> {d_refined:.4}; share {before} -> {after}");
            assert!(
                d_refined <= 0.9 * d_plain,
                "{sampler:?}: distance to the optimum {d_plain} -> {d_refined}"
            );
            assert!(
                after >= before + 0.25,
                "{sampler:?}: share in the feasible mode {before} -> {after}"
            );
        }
    }
}
