//! `meta/stats.json` as lerobot 0.6 computes it, so that its normalisation works unchanged:
//! per episode `get_feature_stats` (min, max, mean, population std from the mean of squares,
//! the sample count, and the quantiles q01, q10, q50, q90, q99 read off a 5000-bin histogram
//! between min and max), then `aggregate_feature_stats` over the episodes (count-weighted
//! means, the parallel variance formula, count-weighted quantiles). Images are sampled per
//! episode as `sample_indices` picks them, downsampled as `auto_downsample_height_width` does,
//! and reduced per channel, scaled to [0, 1].
//!
//! Multi-axis features (a force field of shape (35, 20, 3)) get statistics per entry of the
//! last axis, which is what lerobot's reduction of `batch.reshape(-1, shape[-1])` gives.

use serde_json::{Value as Json, json};

/// lerobot's `DEFAULT_QUANTILES` and their keys.
const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];
/// `RunningQuantileStats`' `num_quantile_bins`.
const BINS: usize = 5000;

/// How a feature's statistics are shaped in stats.json.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum StatsShape {
    /// A vector feature of shape (d,): lists of d.
    Vector,
    /// A scalar feature of shape (1,): lists of one.
    Scalar,
    /// An RGB image: (3, 1, 1) per statistic, scaled by 1/255.
    Image,
}

/// One feature's statistics over one episode (or aggregated over several), per component.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FeatureStats {
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    std: Vec<f64>,
    count: u64,
    quantiles: [Vec<f64>; 5],
}

impl FeatureStats {
    /// The statistics of `rows` (row-major, `width` values per row) that stand for `count`
    /// samples, as `get_feature_stats` computes them; `None` for no rows.
    pub(crate) fn of_rows(rows: &[f64], width: usize, count: u64) -> Option<Self> {
        let n = rows.len().checked_div(width)?;
        if n == 0 || rows.len() != n * width {
            return None;
        }
        let column = |c: usize| rows.iter().skip(c).step_by(width).copied();
        let mut stats = FeatureStats {
            min: (0..width).map(|c| column(c).fold(f64::INFINITY, f64::min)).collect(),
            max: (0..width)
                .map(|c| column(c).fold(f64::NEG_INFINITY, f64::max))
                .collect(),
            mean: (0..width).map(|c| column(c).sum::<f64>() / n as f64).collect(),
            std: Vec::with_capacity(width),
            count,
            quantiles: Default::default(),
        };
        for c in 0..width {
            let mean = stats.mean[c];
            if n < 2 {
                // `_compute_basic_stats`: np.std, and every quantile the mean.
                stats
                    .std
                    .push((column(c).map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt());
                for q in &mut stats.quantiles {
                    q.push(mean);
                }
                continue;
            }
            let mean_of_squares = column(c).map(|v| v * v).sum::<f64>() / n as f64;
            stats.std.push((mean_of_squares - mean * mean).max(0.0).sqrt());
            let histogram = Histogram::new(stats.min[c], stats.max[c], column(c).map(|v| (v, 1.0)));
            for (slot, (q, _)) in stats.quantiles.iter_mut().zip(QUANTILES) {
                slot.push(histogram.quantile(q * n as f64));
            }
        }
        Some(stats)
    }

    /// The statistics of 8-bit channels given as value counts (`counts[c][v]`: how many
    /// pixels of channel `c` have value `v`), over `samples` images: the same numbers as
    /// [`FeatureStats::of_rows`] of the pixels, in time proportional to 256 per channel.
    pub(crate) fn of_u8_counts(counts: &[[u64; 256]], samples: u64) -> Option<Self> {
        let width = counts.len();
        let mut stats = FeatureStats {
            min: Vec::with_capacity(width),
            max: Vec::with_capacity(width),
            mean: Vec::with_capacity(width),
            std: Vec::with_capacity(width),
            count: samples,
            quantiles: Default::default(),
        };
        for channel in counts {
            let n: u64 = channel.iter().sum();
            let present = || {
                channel
                    .iter()
                    .enumerate()
                    .filter(|(_, c)| **c > 0)
                    .map(|(v, _)| v as f64)
            };
            let (min, max) = (present().next()?, present().next_back()?);
            let weighted = || channel.iter().enumerate().map(|(v, c)| (v as f64, *c as f64));
            let mean = weighted().map(|(v, c)| v * c).sum::<f64>() / n as f64;
            let mean_of_squares = weighted().map(|(v, c)| v * v * c).sum::<f64>() / n as f64;
            stats.min.push(min);
            stats.max.push(max);
            stats.mean.push(mean);
            if n < 2 {
                stats.std.push(0.0);
                for q in &mut stats.quantiles {
                    q.push(mean);
                }
                continue;
            }
            stats.std.push((mean_of_squares - mean * mean).max(0.0).sqrt());
            let histogram = Histogram::new(min, max, weighted().filter(|(_, c)| *c > 0.0));
            for (slot, (q, _)) in stats.quantiles.iter_mut().zip(QUANTILES) {
                slot.push(histogram.quantile(q * n as f64));
            }
        }
        Some(stats)
    }

    /// `aggregate_feature_stats` of per-episode statistics.
    pub(crate) fn aggregate(parts: &[FeatureStats]) -> Option<Self> {
        let first = parts.first()?;
        let width = first.mean.len();
        let total: u64 = parts.iter().map(|p| p.count).sum();
        if total == 0 || parts.iter().any(|p| p.mean.len() != width) {
            return None;
        }
        let weighted = |f: &dyn Fn(&FeatureStats, usize) -> f64| -> Vec<f64> {
            (0..width)
                .map(|c| parts.iter().map(|p| f(p, c) * p.count as f64).sum::<f64>() / total as f64)
                .collect()
        };
        let mean = weighted(&|p, c| p.mean[c]);
        let variance = weighted(&|p, c| p.std[c].powi(2) + (p.mean[c] - mean[c]).powi(2));
        let mut quantiles: [Vec<f64>; 5] = Default::default();
        for (k, slot) in quantiles.iter_mut().enumerate() {
            *slot = weighted(&|p, c| p.quantiles[k][c]);
        }
        Some(FeatureStats {
            min: (0..width)
                .map(|c| parts.iter().map(|p| p.min[c]).fold(f64::INFINITY, f64::min))
                .collect(),
            max: (0..width)
                .map(|c| parts.iter().map(|p| p.max[c]).fold(f64::NEG_INFINITY, f64::max))
                .collect(),
            mean,
            std: variance.into_iter().map(f64::sqrt).collect(),
            count: total,
            quantiles,
        })
    }

    /// The feature's entry of stats.json.
    pub(crate) fn to_json(&self, shape: StatsShape) -> Json {
        let values = |v: &[f64]| -> Json {
            match shape {
                StatsShape::Vector | StatsShape::Scalar => json!(v),
                StatsShape::Image => json!(v.iter().map(|x| json!([[x / 255.0]])).collect::<Vec<_>>()),
            }
        };
        let mut out = serde_json::Map::new();
        out.insert("min".into(), values(&self.min));
        out.insert("max".into(), values(&self.max));
        out.insert("mean".into(), values(&self.mean));
        out.insert("std".into(), values(&self.std));
        out.insert("count".into(), json!([self.count]));
        for ((_, key), q) in QUANTILES.iter().zip(&self.quantiles) {
            out.insert((*key).into(), values(q));
        }
        Json::Object(out)
    }
}

/// `RunningQuantileStats`' histogram of one component after a single update.
struct Histogram {
    edges: Vec<f64>,
    counts: Vec<f64>,
}

impl Histogram {
    /// The histogram of `(value, weight)` pairs.
    fn new(min: f64, max: f64, values: impl Iterator<Item = (f64, f64)>) -> Self {
        let (start, stop) = (min - 1e-10, max + 1e-10);
        let step = (stop - start) / BINS as f64;
        let mut edges: Vec<f64> = (0..=BINS).map(|i| start + step * i as f64).collect();
        if let Some(last) = edges.last_mut() {
            *last = stop;
        }
        let mut histogram = Histogram {
            counts: vec![0.0; BINS],
            edges,
        };
        for (v, weight) in values {
            if let Some(bin) = histogram.bin_of(v, start, step) {
                histogram.counts[bin] += weight;
            }
        }
        histogram
    }

    /// np.histogram's bin of `v`: bins are half-open but the last, which holds its right
    /// edge. The edges are uniform, so the bin is computed, then moved to agree with the
    /// edges as rounded.
    fn bin_of(&self, v: f64, start: f64, step: f64) -> Option<usize> {
        let (first, last) = (*self.edges.first()?, *self.edges.last()?);
        if !(first..=last).contains(&v) {
            return None;
        }
        let mut bin = (((v - start) / step) as usize).min(BINS - 1);
        while bin > 0 && v < self.edges[bin] {
            bin -= 1;
        }
        while bin + 1 < BINS && v >= self.edges[bin + 1] {
            bin += 1;
        }
        Some(bin)
    }

    /// `_compute_single_quantile`.
    fn quantile(&self, target: f64) -> f64 {
        let mut cumulative = Vec::with_capacity(self.counts.len());
        let mut running = 0.0;
        for c in &self.counts {
            running += c;
            cumulative.push(running);
        }
        let idx = cumulative.partition_point(|c| *c < target);
        let edge = |i: usize| self.edges.get(i).copied().unwrap_or(f64::NAN);
        if idx == 0 {
            return edge(0);
        }
        if idx >= cumulative.len() {
            return edge(self.edges.len() - 1);
        }
        let before = cumulative[idx - 1];
        let in_bin = cumulative[idx] - before;
        if in_bin == 0.0 {
            return edge(idx);
        }
        edge(idx) + (target - before) / in_bin * (edge(idx + 1) - edge(idx))
    }
}

/// lerobot's `sample_indices`: which of an episode's `len` images its statistics use.
pub(crate) fn sample_indices(len: usize) -> Vec<usize> {
    if len == 0 {
        return Vec::new();
    }
    let samples = estimate_num_samples(len);
    if samples <= 1 {
        return vec![0];
    }
    // np.linspace(0, last, samples): start + i * step, its last value exactly `last`.
    let last = (len - 1) as f64;
    let step = last / (samples - 1) as f64;
    (0..samples)
        .map(|i| {
            let value = if i == samples - 1 { last } else { i as f64 * step };
            value.round_ties_even() as usize
        })
        .collect()
}

/// `estimate_num_samples` with its defaults (100 to 10 000 samples, power 0.75).
fn estimate_num_samples(len: usize) -> usize {
    let minimum = len.min(100);
    let by_power = (len as f64).powf(0.75) as usize;
    minimum.max(by_power.min(10_000))
}

/// `auto_downsample_height_width`: every `k`-th row and column of an image at least 300
/// pixels on a side, `k = side / 150` of its longer side.
pub(crate) fn downsample_step(height: usize, width: usize) -> usize {
    if height.max(width) < 300 {
        return 1;
    }
    let side = if width > height { width } else { height };
    (side / 150).max(1)
}

/// Adds an RGB image's pixels to per-channel value counts, as lerobot samples them: every
/// `downsample_step`-th row and column.
pub(crate) fn count_pixels(counts: &mut [[u64; 256]; 3], rgb: &[u8], height: usize, width: usize) {
    let step = downsample_step(height, width);
    for (y, line) in rgb.chunks_exact(width.max(1) * 3).enumerate() {
        if !y.is_multiple_of(step) {
            continue;
        }
        for pixel in line.chunks_exact(3).step_by(step) {
            for (channel, v) in counts.iter_mut().zip(pixel) {
                channel[usize::from(*v)] += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_indices_follow_lerobot() {
        // np.round(np.linspace(0, 9, 10)) and, for 1000 frames, 177 samples ending on 999.
        assert_eq!(sample_indices(10), (0..10).collect::<Vec<_>>());
        let many = sample_indices(1000);
        assert_eq!(many.len(), 177);
        assert_eq!((many[0], many[176]), (0, 999));
        assert_eq!(sample_indices(1), vec![0]);
        // np.round(np.linspace(0, 473, 474 ** 0.75 -> 101 samples))[50] is 237 (step first,
        // then the multiple; computing 473 * 50 / 100 first rounds 236.5 down to 236).
        assert_eq!(sample_indices(474)[50], 237);
        assert_eq!(downsample_step(224, 224), 1);
        assert_eq!(downsample_step(480, 640), 4);
    }

    #[test]
    fn quantiles_of_a_uniform_ramp_and_aggregation() {
        let rows: Vec<f64> = (0..=1000).map(f64::from).collect();
        let stats = FeatureStats::of_rows(&rows, 1, 1001).unwrap();
        assert_eq!((stats.min[0], stats.max[0], stats.mean[0]), (0.0, 1000.0, 500.0));
        // Within one bin (0.2) of the exact quantile.
        for (k, (q, _)) in QUANTILES.iter().enumerate() {
            assert!(
                (stats.quantiles[k][0] - q * 1000.0).abs() < 1.0,
                "{q}: {}",
                stats.quantiles[k][0]
            );
        }
        let halves = [
            FeatureStats::of_rows(&rows[..500], 1, 500).unwrap(),
            FeatureStats::of_rows(&rows[500..], 1, 501).unwrap(),
        ];
        let whole = FeatureStats::aggregate(&halves).unwrap();
        assert!((whole.mean[0] - 500.0).abs() < 1e-9);
        assert!((whole.std[0] - stats.std[0]).abs() < 1e-9);
        assert_eq!(whole.count, 1001);
        // Pixels as value counts give what the pixels themselves give.
        let pixels: Vec<f64> = (0..3000).map(|k| f64::from((k * 7 % 251) as u8)).collect();
        let mut counts = [[0u64; 256]; 1];
        for p in &pixels {
            counts[0][*p as usize] += 1;
        }
        let by_counts = FeatureStats::of_u8_counts(&counts, 3).unwrap();
        let by_rows = FeatureStats::of_rows(&pixels, 1, 3).unwrap();
        assert_eq!(
            (by_counts.min.clone(), by_counts.max.clone()),
            (by_rows.min.clone(), by_rows.max.clone())
        );
        assert!((by_counts.mean[0] - by_rows.mean[0]).abs() < 1e-9 && (by_counts.std[0] - by_rows.std[0]).abs() < 1e-9);
        for k in 0..5 {
            assert!(
                (by_counts.quantiles[k][0] - by_rows.quantiles[k][0]).abs() < 1e-9,
                "{k}"
            );
        }
        // A single sample: lerobot's basic statistics, every quantile the mean.
        let one = FeatureStats::of_rows(&[2.0, 3.0], 2, 1).unwrap();
        assert_eq!(one.quantiles[4], vec![2.0, 3.0]);
        assert_eq!(one.std, vec![0.0, 0.0]);
    }
}
