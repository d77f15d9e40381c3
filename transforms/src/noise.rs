//! Noise augmentation of actions for CPM pre-training (the paper's "noise pretraining"):
//! DDPM's `squaredcos_cap_v2` schedule and `add_noise` as diffusers computes them, the
//! flow-matching interpolation, and draws of the noising step `k ~ Geometric(p)` (failures
//! before the first success, as torch), all from a counter-based generator so that every
//! draw is a pure function of (seed, epoch, global sample index): the same on every rank and
//! thread count.

use serde::{Deserialize, Serialize};

use crate::error::{Result, TransformError};

/// Philox 4x32-10 (Salmon et al., Random123): a counter-based generator; the same
/// (key, counter) always gives the same four words, on any thread.
pub fn philox4x32(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    const M0: u64 = 0xD251_1F53;
    const M1: u64 = 0xCD9E_8D57;
    const W0: u32 = 0x9E37_79B9;
    const W1: u32 = 0xBB67_AE85;
    let (mut c, mut k) = (counter, key);
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
        }
        let p0 = M0 * u64::from(c[0]);
        let p1 = M1 * u64::from(c[2]);
        c = [
            ((p1 >> 32) as u32) ^ c[1] ^ k[0],
            p1 as u32,
            ((p0 >> 32) as u32) ^ c[3] ^ k[1],
            p0 as u32,
        ];
    }
    c
}

/// Where a draw comes from: its sample, and which of the sample's random quantities it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct DrawKey {
    /// The spec's seed.
    pub seed: u64,
    /// The epoch.
    pub epoch: u32,
    /// The sample's (or group's) index in the whole epoch, not within a rank's shard.
    pub sample: u64,
}

/// Independent streams of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DrawStream {
    /// The noise step of a noised sample.
    NoiseStep = 1,
    /// Whether the sample is noised.
    NoiseOrNot = 2,
    /// The Gaussian noise.
    Epsilon = 3,
    /// The explicit negative's offset and direction.
    NegativeOffset = 4,
    /// The order of groups within an epoch.
    Shuffle = 5,
    /// A group's spacing and start.
    Group = 6,
    /// The order of the samples left over from whole groups.
    TailShuffle = 7,
}

impl DrawKey {
    /// The `index`-th block of four u32 of `stream`.
    pub fn block(&self, stream: DrawStream, index: u32) -> [u32; 4] {
        let key = [self.seed as u32, (self.seed >> 32) as u32];
        let counter = [
            self.sample as u32,
            (self.sample >> 32) as u32,
            // (The rank once took part here; it was always 0: draws are keyed globally.)
            self.epoch ^ ((stream as u32) << 24),
            index,
        ];
        philox4x32(counter, key)
    }

    /// A uniform draw in (0, 1) (never exactly 0 or 1), 53-bit.
    pub fn uniform(&self, stream: DrawStream, index: u32) -> f64 {
        let b = self.block(stream, index);
        let bits = (u64::from(b[0]) << 21) ^ (u64::from(b[1]) >> 11);
        ((bits & ((1 << 53) - 1)) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal draws (Box-Muller over consecutive uniforms).
    pub fn normals(&self, stream: DrawStream, n: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(n);
        let mut i = 0u32;
        while out.len() < n {
            let (u1, u2) = (self.uniform(stream, 2 * i), self.uniform(stream, 2 * i + 1));
            let r = (-2.0 * u1.ln()).sqrt();
            let theta = std::f64::consts::TAU * u2;
            out.push((r * theta.cos()) as f32);
            if out.len() < n {
                out.push((r * theta.sin()) as f32);
            }
            i += 1;
        }
        out
    }
}

/// A `Gamma(shape, 1)` draw by Marsaglia and Tsang's method (2000), from the uniforms in
/// (0, 1) that `uniform` yields in turn (shape below 1: `Gamma(shape + 1) U^(1 / shape)`).
/// Deterministic for a deterministic `uniform`; after 64 rejections (probability below
/// 1e-80 for shape >= 1) it returns the mode's neighbourhood `d`.
pub fn gamma_draw(shape: f64, uniform: &mut dyn FnMut() -> f64) -> f64 {
    if shape < 1.0 {
        let u = uniform();
        return gamma_draw(shape + 1.0, uniform) * u.powf(1.0 / shape);
    }
    let d = shape - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    for _ in 0..64 {
        let (u1, u2) = (uniform(), uniform());
        let x = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u = uniform();
        if u.ln() < 0.5 * x * x + d - d * v + d * v.ln() {
            return d * v;
        }
    }
    d
}

/// A `Beta(alpha, beta)` draw as `X / (X + Y)` of two Gamma draws.
pub fn beta_draw(alpha: f64, beta: f64, uniform: &mut dyn FnMut() -> f64) -> f64 {
    let x = gamma_draw(alpha, uniform);
    let y = gamma_draw(beta, uniform);
    if x + y > 0.0 { x / (x + y) } else { 0.5 }
}

/// `k ~ Geometric(p)`: failures before the first success (torch's convention, support 0, 1, ...),
/// by inversion of a uniform, then clipped to `[0, max]`.
pub fn geometric(uniform: f64, p: f64, max: usize) -> Result<usize> {
    if !(p > 0.0 && p <= 1.0) {
        return Err(TransformError::InvalidInput {
            field: "geometric p",
            expected: "in (0, 1]".into(),
            got: p.to_string(),
        });
    }
    if p == 1.0 {
        return Ok(0);
    }
    let k = (uniform.ln() / (-p).ln_1p()).floor();
    Ok(if k.is_finite() && k >= 0.0 {
        (k as usize).min(max)
    } else {
        max
    })
}

/// DDPM noise schedule (diffusers' `DDPMScheduler(beta_schedule="squaredcos_cap_v2")`).
#[derive(Debug, Clone, PartialEq)]
pub struct DdpmSchedule {
    /// beta_k per training step.
    pub betas: Vec<f64>,
    /// The cumulative product of `1 - beta_k` (diffusers' `alphas_cumprod`).
    pub alphas_cumprod: Vec<f64>,
}

impl DdpmSchedule {
    /// `betas_for_alpha_bar` with the cosine `alpha_bar(t) = cos((t + 0.008) / 1.008 * pi / 2)^2`
    /// and `max_beta = 0.999` (Nichol & Dhariwal), over `steps` training steps.
    pub fn squaredcos_cap_v2(steps: usize) -> Result<Self> {
        if steps == 0 {
            return Err(TransformError::InvalidInput {
                field: "num_train_timesteps",
                expected: "at least 1".into(),
                got: "0".into(),
            });
        }
        let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let betas: Vec<f64> = (0..steps)
            .map(|i| {
                let (t1, t2) = (i as f64 / steps as f64, (i + 1) as f64 / steps as f64);
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999)
            })
            .collect();
        let mut product = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                product *= 1.0 - b;
                product
            })
            .collect();
        Ok(DdpmSchedule { betas, alphas_cumprod })
    }

    /// Training steps of the schedule.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// `sqrt(abar_k) x + sqrt(1 - abar_k) eps` (diffusers' `add_noise`).
    pub fn add_noise(&self, clean: &[f32], noise: &[f32], k: usize) -> Result<Vec<f32>> {
        let abar = *self.alphas_cumprod.get(k).ok_or_else(|| TransformError::InvalidInput {
            field: "noise step",
            expected: format!("< {}", self.steps()),
            got: k.to_string(),
        })?;
        check_len(clean, noise)?;
        let (a, b) = (abar.sqrt() as f32, (1.0 - abar).sqrt() as f32);
        Ok(clean.iter().zip(noise).map(|(x, e)| a * x + b * e).collect())
    }
}

fn check_len(clean: &[f32], noise: &[f32]) -> Result<()> {
    if clean.len() != noise.len() {
        return Err(TransformError::InvalidInput {
            field: "noise",
            expected: format!("{} values like the action", clean.len()),
            got: noise.len().to_string(),
        });
    }
    Ok(())
}

/// Flow matching (pi0 convention, `t = 1` is noise): `x_t = (1 - t) A + t eps`.
pub fn flow_interpolate(clean: &[f32], noise: &[f32], t: f64) -> Result<Vec<f32>> {
    check_len(clean, noise)?;
    if !(0.0..=1.0).contains(&t) {
        return Err(TransformError::InvalidInput {
            field: "t",
            expected: "in [0, 1]".into(),
            got: t.to_string(),
        });
    }
    let t = t as f32;
    Ok(clean.iter().zip(noise).map(|(a, e)| (1.0 - t) * a + t * e).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn philox_matches_the_random123_known_answers() {
        assert_eq!(
            philox4x32([0; 4], [0; 2]),
            [0x6627_e8d5, 0xe169_c58d, 0xbc57_ac4c, 0x9b00_dbd8]
        );
        assert_eq!(
            philox4x32([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f_276d, 0x41c8_3b0e, 0xa20b_c7c6, 0x6d54_51fd]
        );
        assert_eq!(
            philox4x32(
                [0x243f_6a88, 0x85a3_08d3, 0x1319_8a2e, 0x0370_7344],
                [0xa409_3822, 0x299f_31d0]
            ),
            [0xd16c_fe09, 0x94fd_cceb, 0x5001_e420, 0x2412_6ea1]
        );
    }

    #[test]
    fn draws_depend_on_every_part_of_the_key_and_nothing_else() {
        let key = DrawKey {
            seed: 7,
            epoch: 1,
            sample: 42,
        };
        assert_eq!(
            key.uniform(DrawStream::NoiseStep, 0),
            key.uniform(DrawStream::NoiseStep, 0)
        );
        for other in [
            DrawKey { seed: 8, ..key },
            DrawKey { epoch: 2, ..key },
            DrawKey { sample: 43, ..key },
        ] {
            assert_ne!(
                key.uniform(DrawStream::NoiseStep, 0),
                other.uniform(DrawStream::NoiseStep, 0)
            );
        }
        assert_ne!(
            key.uniform(DrawStream::NoiseStep, 0),
            key.uniform(DrawStream::Epsilon, 0)
        );
        let n = key.normals(DrawStream::Epsilon, 5);
        assert_eq!(n.len(), 5);
        assert_eq!(n, key.normals(DrawStream::Epsilon, 5));
    }

    #[test]
    fn beta_draws_follow_pi0s_time_distribution() {
        // Beta(1.5, 1) has the CDF t^1.5: the empirical CDF of 20,000 Philox-driven draws stays
        // within the Kolmogorov-Smirnov bound (1.63 / sqrt(n): 1 % level).
        let n = 20_000u64;
        let mut draws: Vec<f64> = (0..n)
            .map(|sample| {
                let key = DrawKey {
                    seed: 3,
                    epoch: 0,
                    sample,
                };
                let mut i = 0;
                beta_draw(1.5, 1.0, &mut || {
                    i += 1;
                    key.uniform(DrawStream::NoiseStep, i)
                })
            })
            .collect();
        draws.sort_by(f64::total_cmp);
        let ks = draws
            .iter()
            .enumerate()
            .map(|(i, t)| ((i + 1) as f64 / n as f64 - t.powf(1.5)).abs())
            .fold(0.0, f64::max);
        assert!(ks < 1.63 / (n as f64).sqrt(), "KS distance {ks}");
        // Beta(2, 5): mean 2/7, variance 10 / (49 * 8); a shape below 1 too.
        for (a, b) in [(2.0, 5.0), (0.5, 0.5)] {
            let draws: Vec<f64> = (0..n)
                .map(|sample| {
                    let key = DrawKey {
                        seed: 9,
                        epoch: 1,
                        sample,
                    };
                    let mut i = 0;
                    beta_draw(a, b, &mut || {
                        i += 1;
                        key.uniform(DrawStream::NoiseStep, i)
                    })
                })
                .collect();
            let mean = draws.iter().sum::<f64>() / n as f64;
            let var = draws.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
            let (want_mean, want_var) = (a / (a + b), a * b / ((a + b).powi(2) * (a + b + 1.0)));
            assert!(
                (mean - want_mean).abs() < 0.01 && (var - want_var).abs() < 0.01,
                "{a} {b}: {mean} {var}"
            );
            assert!(draws.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }

    #[test]
    fn geometric_inverts_the_cdf_and_clips() {
        // P(K <= k) = 1 - (1-p)^(k+1): u just below 1 - (1-p)^(k+1)... inversion of the survival.
        assert_eq!(geometric(0.999_999, 0.05, 99).unwrap(), 0);
        assert_eq!(geometric(0.95, 0.05, 99).unwrap(), 1, "(0.95)^1 <= 0.95 < (0.95)^0");
        assert_eq!(geometric(1e-300, 0.05, 99).unwrap(), 99);
        assert!(geometric(0.5, 0.0, 99).is_err());
    }
}
