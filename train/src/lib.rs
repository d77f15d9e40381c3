//! The guidance steps of TouchGuide (the paper's Alg. 1), on plain slices so that any policy
//! runtime can call them: given the gradient of the CPM feasibility score `s` with respect
//! to the noisy action,
//!
//! - diffusion (DDPM/DDIM, epsilon prediction): `eps_hat = eps - eta * sqrt(1 - abar_k) * grad_A s`
//! - flow matching (pi0 direction, t = 1 is noise): `v_hat = v - eta * t / (1 - t) * grad_A s`
//!
//! The burn CPM that produces `grad_A s` comes with the training issue.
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
    #[error("prediction has {prediction} values, gradient {gradient}: they must match")]
    LengthMismatch { prediction: usize, gradient: usize },
    #[error("{name} = {value} is outside {range}")]
    OutOfRange {
        name: &'static str,
        value: f64,
        range: &'static str,
    },
}

pub type Result<T, E = GuidanceError> = std::result::Result<T, E>;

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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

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
        fn epsilon_guidance_is_linear_in_eta(e in -1.0f32..1.0, g in -1.0f32..1.0, eta in 0.0f32..2.0, abar in 0.01f64..1.0) {
            let once = guide_epsilon(&[e], &[g], eta, abar).unwrap()[0];
            let twice = guide_epsilon(&[e], &[g], 2.0 * eta, abar).unwrap()[0];
            prop_assert!(((e - twice) - 2.0 * (e - once)).abs() < 1e-5);
        }
    }
}
