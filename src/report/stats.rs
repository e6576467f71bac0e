//! Means with 95 % percentile-bootstrap intervals.
//!
//! The resampling stream is SplitMix64, a generator simple enough to replicate exactly in NumPy
//! with integer arithmetic, so that a test can recompute every interval independently.

use serde::{Deserialize, Serialize};

/// SplitMix64 (Steele, Lea, Flood 2014): 64-bit state, one addition and three xor-shift-multiplies.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// An index in 0..n: the top 32 bits scaled by n (multiply-shift; bias < n / 2³²).
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct Estimate {
    pub mean: f64,
    /// 2.5th and 97.5th percentiles of the bootstrap means
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
}

/// numpy.percentile's default (linear interpolation between closest ranks) on sorted data.
pub fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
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
pub fn bootstrap_mean(values: &[f64], resamples: usize, seed: u64) -> Estimate {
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
    fn splitmix_reference_values() {
        // first outputs for seed 0, as published with the algorithm
        let mut r = SplitMix64(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }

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
