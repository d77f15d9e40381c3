//! Per-dimension action normalisation, in the forms the base policies use, so that noise is
//! added where the policy's denoiser works (the paper noises actions "using the same noise
//! scheduler as DP"; DP's denoiser sees normalised actions).
//!
//! Every normaliser is `x_n = scale * x + offset` per dimension, so a trainer or a policy
//! inverts it with the two vectors the batch metadata carries.

use serde::{Deserialize, Serialize};

use crate::error::{Result, TransformError};
use crate::stats::{DEFAULT_ALPHA, FeatureStats, Summary};

/// Which normalisation the pair sampler applies to action chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Normalizer {
    /// Diffusion Policy's `LinearNormalizer` (`mode='limits'`): min/max to [-1, 1]; a
    /// dimension whose range is under 1e-4 is shifted to 0 and not scaled.
    #[default]
    MinMax,
    /// `(x - mean) / std` (LeRobot's `MEAN_STD`); std under 1e-4 is not scaled.
    MeanStd,
    /// openpi's quantile normalisation: q01/q99 to [-1, 1], `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1`.
    Quantile,
    /// The raw relative actions.
    None,
}

/// Below this range (min/max) or std, a dimension is treated as constant (DP's `range_eps`).
const RANGE_EPS: f64 = 1e-4;

/// The fitted parameters of one normaliser for one feature: `x_n = scale * x + offset`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FittedNormalizer {
    /// Which normaliser.
    pub kind: Normalizer,
    /// Per dimension: the factor.
    pub scale: Vec<f32>,
    /// Per dimension: the offset.
    pub offset: Vec<f32>,
    /// The statistics it was fitted on (per dimension), for the record.
    pub stats: Vec<Summary>,
}

impl FittedNormalizer {
    /// Fits `kind` to per-dimension statistics.
    pub fn fit(kind: Normalizer, stats: &FeatureStats) -> Self {
        let summaries = stats.summaries();
        let (scale, offset) = summaries
            .iter()
            .map(|s| {
                let (scale, offset) = match kind {
                    Normalizer::MinMax => {
                        let range = s.max - s.min;
                        if range < RANGE_EPS {
                            (1.0, -s.min)
                        } else {
                            let scale = 2.0 / range;
                            (scale, -1.0 - scale * s.min)
                        }
                    }
                    Normalizer::MeanStd => {
                        let scale = if s.std < RANGE_EPS { 1.0 } else { 1.0 / s.std };
                        (scale, -s.mean * scale)
                    }
                    Normalizer::Quantile => {
                        let scale = 2.0 / (s.q99 - s.q01 + 1e-6);
                        (scale, -1.0 - scale * s.q01)
                    }
                    Normalizer::None => (1.0, 0.0),
                };
                (scale as f32, offset as f32)
            })
            .unzip();
        FittedNormalizer {
            kind,
            scale,
            offset,
            stats: summaries,
        }
    }

    /// Fits `kind` to the rows `values` (each `dim` long).
    pub fn fit_rows<'a>(kind: Normalizer, dim: usize, rows: impl IntoIterator<Item = &'a [f32]>) -> Result<Self> {
        let names = (0..dim).map(|d| d.to_string()).collect();
        let mut stats = FeatureStats::new(names, DEFAULT_ALPHA)?;
        for row in rows {
            stats.add(row)?;
        }
        if stats.count() == 0 {
            return Err(TransformError::InvalidInput {
                field: "normalizer",
                expected: "at least one action to fit on".into(),
                got: "none".into(),
            });
        }
        Ok(Self::fit(kind, &stats))
    }

    /// Dimensions it normalises.
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// Normalises `values` in place: a sequence of steps of `dim` values each.
    pub fn apply(&self, values: &mut [f32]) {
        let dim = self.dim().max(1);
        for step in values.chunks_mut(dim) {
            for ((v, s), o) in step.iter_mut().zip(&self.scale).zip(&self.offset) {
                *v = *v * s + o;
            }
        }
    }

    /// The inverse of [`Self::apply`].
    pub fn invert(&self, values: &mut [f32]) {
        let dim = self.dim().max(1);
        for step in values.chunks_mut(dim) {
            for ((v, s), o) in step.iter_mut().zip(&self.scale).zip(&self.offset) {
                *v = (*v - o) / s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows() -> Vec<Vec<f32>> {
        // Dimension 0 spans [-0.05, 0.05] m, dimension 1 is constant (a gripper at rest).
        (0..=100).map(|i| vec![-0.05 + 0.001 * i as f32, 0.04]).collect()
    }

    fn fitted(kind: Normalizer) -> FittedNormalizer {
        let rows = rows();
        FittedNormalizer::fit_rows(kind, 2, rows.iter().map(Vec::as_slice)).unwrap()
    }

    #[test]
    fn min_max_maps_the_range_to_minus_one_one_like_diffusion_policy() {
        let n = fitted(Normalizer::MinMax);
        let mut v = vec![-0.05, 0.04, 0.05, 0.04, 0.0, 0.04];
        n.apply(&mut v);
        for (got, want) in v.iter().zip([-1.0, 0.0, 1.0, 0.0, 0.0, 0.0]) {
            assert!((got - want).abs() < 1e-5, "{v:?}");
        }
    }

    #[test]
    fn mean_std_standardises_and_quantile_maps_q01_q99() {
        let n = fitted(Normalizer::MeanStd);
        let mut mean = vec![0.0, 0.04];
        n.apply(&mut mean);
        assert!(mean[0].abs() < 1e-5 && mean[1].abs() < 1e-6, "{mean:?}");
        let q = fitted(Normalizer::Quantile);
        let (q01, q99) = (q.stats[0].q01, q.stats[0].q99);
        let mut v = vec![q01 as f32, 0.04, q99 as f32, 0.04];
        q.apply(&mut v);
        assert!((v[0] + 1.0).abs() < 1e-3 && (v[2] - 1.0).abs() < 1e-3, "{v:?}");
    }

    #[test]
    fn every_normalizer_inverts() {
        for kind in [
            Normalizer::MinMax,
            Normalizer::MeanStd,
            Normalizer::Quantile,
            Normalizer::None,
        ] {
            let n = fitted(kind);
            let raw = vec![0.013_f32, 0.04, -0.031, 0.04];
            let mut v = raw.clone();
            n.apply(&mut v);
            n.invert(&mut v);
            for (a, b) in v.iter().zip(&raw) {
                assert!((a - b).abs() < 1e-6, "{kind:?}: {v:?}");
            }
        }
    }

    #[test]
    fn fitting_on_nothing_is_an_error() {
        assert!(FittedNormalizer::fit_rows(Normalizer::MinMax, 2, std::iter::empty()).is_err());
    }
}
