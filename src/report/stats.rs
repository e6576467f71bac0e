//! Means with 95 % percentile-bootstrap intervals.
//!
//! The resampling stream is SplitMix64, a generator simple enough to replicate exactly in NumPy
//! with integer arithmetic, so that a test can recompute every interval independently.

use serde::{Deserialize, Serialize};

// the resampling stream (shared with the dropout masks)
use ljepa_kernels::rng::SplitMix64;

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct Estimate {
    pub mean: f64,
    /// 2.5th and 97.5th percentiles of the bootstrap means
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
}

/// numpy.percentile's default (linear interpolation between closest ranks) on sorted data.
pub(crate) fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q / 100.0 * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    if i + 1 < sorted.len() {
        sorted[i] + (sorted[i + 1] - sorted[i]) * frac
    } else {
        sorted[i]
    }
}

pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Mean of `values` with a 95 % percentile-bootstrap interval from `resamples` resamples.
/// Resample r draws n indices `rng.below(n)` in order; its mean is their average.
pub(crate) fn bootstrap_mean(values: &[f64], resamples: usize, seed: u64) -> Estimate {
    let n = values.len();
    // no values or no resamples: no interval (callers validate `--bootstrap` >= 1)
    if n == 0 || resamples == 0 {
        return Estimate {
            mean: if n == 0 { f64::NAN } else { mean(values) },
            lo: f64::NAN,
            hi: f64::NAN,
            n,
        };
    }
    let mut rng = SplitMix64(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| values[rng.below(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(|a, b| a.total_cmp(b));
    Estimate {
        mean: mean(values),
        lo: percentile_sorted(&means, 2.5),
        hi: percentile_sorted(&means, 97.5),
        n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_brackets_the_mean_and_shrinks_with_n() {
        let small: Vec<f64> = (0..20).map(|i| (i % 5) as f64).collect();
        let large: Vec<f64> = (0..2000).map(|i| (i % 5) as f64).collect();
        let (a, b) = (
            bootstrap_mean(&small, 500, 1),
            bootstrap_mean(&large, 500, 1),
        );
        assert!(a.lo < a.mean && a.mean < a.hi);
        assert!((b.hi - b.lo) < (a.hi - a.lo) / 5.0);
        assert_eq!(
            bootstrap_mean(&small, 500, 1),
            a,
            "same seed, same interval"
        );
    }
}
