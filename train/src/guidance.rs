//! The guidance steps of TouchGuide (the paper's Alg. 1), on plain slices so that any policy
//! runtime can call them: given the gradient of the CPM feasibility score `s` with respect
//! to the noisy action,
//!
//! - diffusion (DDPM/DDIM, epsilon prediction): `eps_hat = eps - eta * sqrt(1 - abar_k) * grad_A s`
//! - flow matching (pi0 direction, t = 1 is noise): `v_hat = v - eta * t / (1 - t) * grad_A s`
//!
//! Which steps are guided ([`guided_steps`]) follows Alg. 1: the last `K_TouchGuide` of `K`.
//! [`crate::Cpm`] gives `grad_A s` ([`crate::score_gradient`]); the samplers of this module run the
//! whole loop for any [`BasePolicy`].
//!
//! ```
//! let eps = [0.5_f32, -0.25];
//! let grad = [1.0_f32, 2.0];
//! let guided = touchline_train::guide_epsilon(&eps, &grad, 0.1, 0.75).unwrap();
//! assert!((guided[0] - (0.5 - 0.1 * 0.5 * 1.0)).abs() < 1e-6);
//! ```

/// Bad arguments to a guidance step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GuidanceError {
    /// The prediction and the CPM gradient differ in length.
    #[error("prediction has {prediction} values, gradient {gradient}: they must match")]
    LengthMismatch {
        /// Values in the policy's prediction.
        prediction: usize,
        /// Values in the gradient.
        gradient: usize,
    },
    /// A parameter is outside its range.
    #[error("{name} = {value} is outside {range}")]
    OutOfRange {
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: f64,
        /// The range it must be in.
        range: &'static str,
    },
}

/// The result of guidance.
pub(crate) type Result<T, E = GuidanceError> = std::result::Result<T, E>;

fn check(prediction: &[f32], gradient: &[f32]) -> Result<()> {
    if prediction.len() != gradient.len() {
        return Err(GuidanceError::LengthMismatch {
            prediction: prediction.len(),
            gradient: gradient.len(),
        });
    }
    Ok(())
}

/// Diffusion guidance: `eps - eta * sqrt(1 - alpha_bar) * grad`, with `alpha_bar` the
/// cumulative product of the schedule at step k (in (0, 1]).
pub fn guide_epsilon(eps: &[f32], gradient: &[f32], eta: f32, alpha_bar: f64) -> Result<Vec<f32>> {
    check(eps, gradient)?;
    if !(alpha_bar > 0.0 && alpha_bar <= 1.0) {
        return Err(GuidanceError::OutOfRange {
            name: "alpha_bar",
            value: alpha_bar,
            range: "(0, 1]",
        });
    }
    let scale = eta * (1.0 - alpha_bar).sqrt() as f32;
    Ok(eps.iter().zip(gradient).map(|(e, g)| e - scale * g).collect())
}

/// Flow-matching guidance: `v - eta * t / (1 - t) * grad`, `t` in [0, 1) (1 is pure noise,
/// where the correction is unbounded and refused).
pub fn guide_velocity(velocity: &[f32], gradient: &[f32], eta: f32, t: f64) -> Result<Vec<f32>> {
    check(velocity, gradient)?;
    if !(0.0..1.0).contains(&t) {
        return Err(GuidanceError::OutOfRange {
            name: "t",
            value: t,
            range: "[0, 1)",
        });
    }
    let scale = eta * (t / (1.0 - t)) as f32;
    Ok(velocity.iter().zip(gradient).map(|(v, g)| v - scale * g).collect())
}

/// The sampler of the base policy, for [`guided_steps`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampler {
    /// DDPM / DDIM: Alg. 1 counts `k = K, ..., 1`; diffusers' `timesteps` run `K - 1, ..., 0`.
    Diffusion,
    /// Flow matching: time runs from 1 (noise) to 0 in `K` Euler steps of `1 / K` (pi0, pi0.5).
    FlowMatching,
}

/// How many of the sampling steps are guided: Alg. 1's `K_TouchGuide`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GuidanceSteps {
    /// The last `n` steps (Diffusion Policy: the paper's counts of DDPM steps out of 100).
    Last(usize),
    /// The steps whose time is at most this fraction of the way from clean to noise: for
    /// flow matching the scaled time of Alg. 1 (`K_TouchGuide = 0.3` of 10 steps guides the
    /// last three, as the appendix says).
    Fraction(f64),
}

/// One iteration of the sampling loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplingStep {
    /// Position in the loop, 0 first (at pure noise).
    pub iteration: usize,
    /// Alg. 1's step number: `K` at the first iteration, 1 at the last.
    pub k: usize,
    /// The time this iteration starts from: diffusion `k - 1` as diffusers' timestep (for
    /// inference steps equal to training steps), flow matching `k / K` in (0, 1].
    pub time: f64,
    /// Whether this iteration applies the CPM gradient.
    pub guided: bool,
}

/// Which of `total` sampling steps Alg. 1 guides.
///
/// Convention: the paper's Alg. 1 (`for k = K, ..., 1: if k <= K_TouchGuide`), so the guided
/// steps are always the **last** ones, nearest the clean action, where the CPM sees actions
/// like those it was trained on. Code listings that loop `for i in range(K)` index the other
/// way (i = 0 is pure noise); the returned list is in loop order, so callers index it by
/// their own loop counter and never convert by hand. Fractions are counted in whole steps
/// (`round(fraction * K)`) so that 0.3 of 10 steps is three steps, not two by floating-point
/// accident.
pub fn guided_steps(sampler: Sampler, total: usize, steps: GuidanceSteps) -> Result<Vec<SamplingStep>> {
    if total == 0 {
        return Err(GuidanceError::OutOfRange {
            name: "total steps",
            value: 0.0,
            range: "at least 1",
        });
    }
    let guided_count = match steps {
        GuidanceSteps::Last(n) if n <= total => n,
        GuidanceSteps::Last(n) => {
            return Err(GuidanceError::OutOfRange {
                name: "guided steps",
                value: n as f64,
                range: "0 ..= total steps",
            });
        }
        GuidanceSteps::Fraction(f) if (0.0..=1.0).contains(&f) => (f * total as f64).round() as usize,
        GuidanceSteps::Fraction(f) => {
            return Err(GuidanceError::OutOfRange {
                name: "guided fraction",
                value: f,
                range: "[0, 1]",
            });
        }
    };
    Ok((0..total)
        .map(|iteration| {
            let k = total - iteration;
            let time = match sampler {
                Sampler::Diffusion => (k - 1) as f64,
                Sampler::FlowMatching => k as f64 / total as f64,
            };
            SamplingStep {
                iteration,
                k,
                time,
                guided: k <= guided_count,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn flow_matching_guides_the_last_three_of_ten_steps_for_0_3() {
        // Appendix: "K_TouchGuide = 0.3 means that contact physics steering is applied only
        // during the last three flow-matching sampling steps" (pi0.5, 10 steps).
        let steps = guided_steps(Sampler::FlowMatching, 10, GuidanceSteps::Fraction(0.3)).unwrap();
        let guided: Vec<usize> = steps.iter().filter(|s| s.guided).map(|s| s.iteration).collect();
        assert_eq!(guided, vec![7, 8, 9]);
        let times: Vec<f64> = steps.iter().filter(|s| s.guided).map(|s| s.time).collect();
        assert_eq!(times, vec![0.3, 0.2, 0.1]);
        // The first iteration is pure noise (t = 1), never guided: its weight t / (1 - t) is unbounded.
        assert_eq!((steps[0].k, steps[0].time, steps[0].guided), (10, 1.0, false));
    }

    #[test]
    fn diffusion_guides_k_at_most_k_tg_which_are_the_last_iterations() {
        let steps = guided_steps(Sampler::Diffusion, 100, GuidanceSteps::Last(20)).unwrap();
        let guided: Vec<&SamplingStep> = steps.iter().filter(|s| s.guided).collect();
        assert_eq!(guided.len(), 20);
        assert_eq!((guided[0].iteration, guided[0].k, guided[0].time), (80, 20, 19.0));
        assert_eq!((guided[19].iteration, guided[19].k, guided[19].time), (99, 1, 0.0));
        assert!(steps[..80].iter().all(|s| !s.guided));
    }

    #[test]
    fn guided_step_counts_out_of_range_are_refused() {
        assert!(guided_steps(Sampler::Diffusion, 10, GuidanceSteps::Last(11)).is_err());
        assert!(guided_steps(Sampler::FlowMatching, 10, GuidanceSteps::Fraction(1.5)).is_err());
        assert!(guided_steps(Sampler::FlowMatching, 0, GuidanceSteps::Last(0)).is_err());
        let none = guided_steps(Sampler::FlowMatching, 10, GuidanceSteps::Fraction(0.0)).unwrap();
        assert!(none.iter().all(|s| !s.guided));
    }

    #[test]
    fn bad_arguments_are_refused() {
        assert_eq!(
            guide_epsilon(&[1.0], &[1.0, 2.0], 1.0, 0.5),
            Err(GuidanceError::LengthMismatch {
                prediction: 1,
                gradient: 2
            })
        );
        assert!(guide_epsilon(&[1.0], &[1.0], 1.0, 0.0).is_err());
        assert!(guide_velocity(&[1.0], &[1.0], 1.0, 1.0).is_err());
    }

    #[test]
    fn flow_guidance_vanishes_at_clean_actions_and_grows_towards_noise() {
        assert_eq!(guide_velocity(&[0.3], &[5.0], 2.0, 0.0).unwrap(), vec![0.3]);
        let near_noise = guide_velocity(&[0.0], &[1.0], 1.0, 0.9).unwrap()[0];
        assert!((near_noise + 9.0).abs() < 1e-5);
    }

    proptest! {
        #[test]
        fn guided_steps_are_a_suffix_of_the_loop(total in 1usize..200, n in 0usize..200) {
            let n = n.min(total);
            let steps = guided_steps(Sampler::Diffusion, total, GuidanceSteps::Last(n)).unwrap();
            prop_assert_eq!(steps.iter().filter(|s| s.guided).count(), n);
            prop_assert!(steps.iter().all(|s| s.guided == (s.iteration >= total - n)));
        }

        #[test]
        fn epsilon_guidance_is_linear_in_eta(e in -1.0f32..1.0, g in -1.0f32..1.0, eta in 0.0f32..2.0, abar in 0.01f64..1.0) {
            let once = guide_epsilon(&[e], &[g], eta, abar).unwrap()[0];
            let twice = guide_epsilon(&[e], &[g], 2.0 * eta, abar).unwrap()[0];
            prop_assert!(((e - twice) - 2.0 * (e - once)).abs() < 1e-5);
        }
    }
}
