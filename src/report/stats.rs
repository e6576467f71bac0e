//! Means with 95 % percentile-bootstrap intervals, and paired differences between two conditions
//! measured on the same trajectories (over one or more seeds).
//!
//! The resampling stream is SplitMix64, a generator simple enough to replicate exactly in NumPy
//! with integer arithmetic, so that a test can recompute every interval independently. One stream,
//! drawn in a documented order on one thread: no interval depends on the thread count.

use serde::{Deserialize, Serialize};

use crate::error::{ensure, Result};

// the resampling stream (shared with the dropout masks)
use ljepa_kernels::rng::SplitMix64;

/// An estimate as a report's JSON holds it (`{"mean", "lo", "hi"}`, with `"trajectories"` where
/// the report counts them, else n = 0); a missing number reads as NaN.
pub(crate) fn estimate_of(v: &serde_json::Value) -> Estimate {
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    Estimate {
        mean: f("mean"),
        lo: f("lo"),
        hi: f("hi"),
        n: v["trajectories"].as_u64().unwrap_or(0) as usize,
    }
}

/// A report's estimate as `mean [lo, hi]` with `prec` decimals; `signed` puts a sign on every
/// number (a difference).
pub(crate) fn interval_text(v: &serde_json::Value, prec: usize, signed: bool) -> String {
    let e = estimate_of(v);
    if signed {
        format!("{:+.p$} [{:+.p$}, {:+.p$}]", e.mean, e.lo, e.hi, p = prec)
    } else {
        format!("{:.p$} [{:.p$}, {:.p$}]", e.mean, e.lo, e.hi, p = prec)
    }
}

/// A mean with its 95 % percentile-bootstrap interval (`bootstrap_mean`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct Estimate {
    /// Mean of the values themselves (not of the resampled means).
    pub mean: f64,
    /// 2.5th and 97.5th percentiles of the bootstrap means
    pub lo: f64,
    /// Upper end of the interval (97.5th percentile of the bootstrap means).
    pub hi: f64,
    /// Values the mean is over (e.g. trajectories).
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

/// Arithmetic mean; NaN for an empty slice.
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

/// A paired difference a − b between two conditions measured on the same trajectories, with its
/// 95 % percentile-bootstrap interval ([`paired_bootstrap`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct PairedDifference {
    /// mean over a's seeds and the trajectories, minus the same mean of b
    pub mean: f64,
    /// 2.5th and 97.5th percentiles of the resampled differences
    pub lo: f64,
    /// Upper end of the interval (97.5th percentile of the resampled differences).
    pub hi: f64,
    /// trajectories, the pairing unit
    pub trajectories: usize,
    /// Seeds (runs) S_a of condition a.
    pub seeds_a: usize,
    /// Seeds (runs) S_b of condition b.
    pub seeds_b: usize,
    /// Bootstrap resamples of the interval.
    pub resamples: usize,
}

/// How the seeds (runs) of the two conditions of a [`paired_bootstrap`] relate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SeedPairing {
    /// Seed i of a and seed i of b belong together (two conditions evaluated on the same run,
    /// such as a checkpoint against persistence; or recipes fine-tuned from the same seeds when
    /// the seed is meant to be shared): one draw of seed indices serves both; the counts must
    /// be equal.
    Paired,
    /// The two conditions' runs are independent: each condition's seeds are redrawn on their own.
    Independent,
}

/// The difference a − b of two conditions measured on the same `T` trajectories, `a[s][t]` being
/// seed (run) s's value on trajectory t, with a 95 % percentile interval from a two-level
/// bootstrap: each of `resamples` resamples draws seeds, then trajectories.
///
/// Resample r, from one SplitMix64 stream seeded with `seed`, in this order: `S_a` seed indices
/// `rng.below(S_a)` for a; for b the same indices ([`SeedPairing::Paired`]) or `S_b` draws
/// `rng.below(S_b)` ([`SeedPairing::Independent`]); then `T` trajectory indices `rng.below(T)`.
/// Its value is the mean over the drawn trajectories t of (mean of a[s][t] over a's drawn seeds −
/// mean of b[s][t] over b's drawn seeds). One trajectory draw serves every seed and both
/// conditions: every run is measured on the same trajectories, so a trajectory's effect is shared
/// by all of them (resampling trajectories afresh per seed would understate it), and the pairing
/// cancels what the two conditions share on a trajectory. With one seed per condition this is the
/// ordinary paired bootstrap over trajectories. The point estimate is the same mean over all
/// seeds and trajectories, without resampling.
///
/// Coverage, measured by simulation (paired data with a known difference, 1000 resamples per
/// interval): 0.93–0.94 with one seed and 40–100 trajectories (the percentile interval's usual
/// slight shortfall); with seeds it depends on how much the runs differ. Resampling both levels
/// counts the seed × trajectory noise twice, so with 3 seeds whose effects are negligible it is
/// conservative (0.99 over 100 trajectories), and 3 seeds cannot measure a large seed effect
/// (0.93 for a seed standard deviation of 0.2, 0.83 for 0.5, against trajectory noise of 1 and 100
/// trajectories); 8 seeds with 0.3 gave 0.96.
///
/// Errors: no seeds, no trajectories, seeds with different trajectory counts, values that are not
/// finite, unequal seed counts under [`SeedPairing::Paired`], or no resamples.
pub fn paired_bootstrap(
    a: &[Vec<f64>],
    b: &[Vec<f64>],
    pairing: SeedPairing,
    resamples: usize,
    seed: u64,
) -> Result<PairedDifference> {
    ensure!(
        !a.is_empty() && !b.is_empty(),
        "paired bootstrap: each condition needs at least one seed (a has {}, b has {})",
        a.len(),
        b.len()
    );
    let t = a[0].len();
    ensure!(t > 0, "paired bootstrap: no trajectories");
    for (name, runs) in [("a", a), ("b", b)] {
        for (s, run) in runs.iter().enumerate() {
            ensure!(
                run.len() == t,
                "paired bootstrap: {name}'s seed {s} has {} trajectories, a's seed 0 has {t}: the pairing needs the same trajectories under every seed",
                run.len()
            );
            if let Some(i) = run.iter().position(|v| !v.is_finite()) {
                crate::error::bail!(
                    "paired bootstrap: {name}'s seed {s}, trajectory {i} is {}",
                    run[i]
                );
            }
        }
    }
    ensure!(
        pairing == SeedPairing::Independent || a.len() == b.len(),
        "paired bootstrap: paired seeds need as many seeds for a as for b ({} and {})",
        a.len(),
        b.len()
    );
    ensure!(resamples >= 1, "paired bootstrap: no resamples");
    let grand_mean =
        |runs: &[Vec<f64>]| runs.iter().map(|r| mean(r)).sum::<f64>() / runs.len() as f64;
    let mut rng = SplitMix64(seed);
    let (mut seeds_a, mut seeds_b) = (vec![0; a.len()], vec![0; b.len()]);
    // per trajectory, the mean over the drawn seeds of a minus that of b
    let mut column = vec![0.0; t];
    let mut values: Vec<f64> = (0..resamples)
        .map(|_| {
            seeds_a.iter_mut().for_each(|s| *s = rng.below(a.len()));
            match pairing {
                SeedPairing::Paired => seeds_b.copy_from_slice(&seeds_a),
                SeedPairing::Independent => {
                    seeds_b.iter_mut().for_each(|s| *s = rng.below(b.len()))
                }
            }
            for (j, c) in column.iter_mut().enumerate() {
                let ma = seeds_a.iter().map(|&s| a[s][j]).sum::<f64>() / a.len() as f64;
                let mb = seeds_b.iter().map(|&s| b[s][j]).sum::<f64>() / b.len() as f64;
                *c = ma - mb;
            }
            (0..t).map(|_| column[rng.below(t)]).sum::<f64>() / t as f64
        })
        .collect();
    values.sort_by(|x, y| x.total_cmp(y));
    Ok(PairedDifference {
        mean: grand_mean(a) - grand_mean(b),
        lo: percentile_sorted(&values, 2.5),
        hi: percentile_sorted(&values, 97.5),
        trajectories: t,
        seeds_a: a.len(),
        seeds_b: b.len(),
        resamples,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    const RESAMPLES: usize = 20_000;

    #[test]
    fn every_paired_difference_equal_collapses_the_interval_to_it() {
        // b varies across trajectories and seeds; a = b + 0.25 everywhere
        let b: Vec<Vec<f64>> = (0..3)
            .map(|s| (0..7).map(|t| (t * t + 3 * s) as f64).collect())
            .collect();
        let a: Vec<Vec<f64>> = b
            .iter()
            .map(|r| r.iter().map(|v| v + 0.25).collect())
            .collect();
        let d = paired_bootstrap(&a, &b, SeedPairing::Paired, 500, 7).unwrap();
        for x in [d.mean, d.lo, d.hi] {
            assert!((x - 0.25).abs() < 1e-12, "{d:?}");
        }
        assert_eq!((d.trajectories, d.seeds_a, d.seeds_b), (7, 3, 3));
    }

    #[test]
    fn three_trajectories_give_the_extremes_as_the_interval() {
        // n = 3: a resample of three copies of one trajectory has probability 1/27 = 3.7 %,
        // more than the 2.5 % in each tail, so the interval is [min, max] of the differences
        let b = vec![vec![1.0, 1.0, 1.0]];
        let a = vec![vec![1.5, 3.0, 0.0]]; // differences 0.5, 2, −1
        let d = paired_bootstrap(&a, &b, SeedPairing::Paired, RESAMPLES, 3).unwrap();
        assert_eq!((d.lo, d.hi), (-1.0, 2.0), "{d:?}");
        assert!((d.mean - 0.5).abs() < 1e-15);
    }

    #[test]
    fn four_trajectories_match_the_enumerated_distribution() {
        // differences [0, 0, 0, 1]: the resampled mean is K/4 with K ~ Binomial(4, 1/4):
        // P(K <= 0) = 81/256 = 0.316 >= 0.025 and P(K <= 2) = 243/256 = 0.949 < 0.975 <=
        // P(K <= 3) = 255/256, so the exact interval is [0, 3/4] around the mean 1/4
        let exact = (0.0, 0.75);
        let b = vec![vec![2.0; 4]];
        let a = vec![vec![2.0, 2.0, 2.0, 3.0]];
        let d = paired_bootstrap(&a, &b, SeedPairing::Paired, RESAMPLES, 11).unwrap();
        assert_eq!((d.lo, d.hi), exact, "{d:?}");
        assert_eq!(d.mean, 0.25);
        // the same distribution one level up: four seeds of a, each shifted by [0, 0, 0, 1]
        // over trajectories that do not differ, against one seed of b, independent seeds
        let a: Vec<Vec<f64>> = [0.0, 0.0, 0.0, 1.0]
            .iter()
            .map(|shift| vec![5.0 + shift; 6])
            .collect();
        let b = vec![vec![5.0; 6]];
        let d = paired_bootstrap(&a, &b, SeedPairing::Independent, RESAMPLES, 11).unwrap();
        assert_eq!((d.lo, d.hi), exact, "{d:?}");
        assert_eq!(d.mean, 0.25);
        // paired seeds with the shift on both sides: the seed level cancels, nothing is left
        let d = paired_bootstrap(&a, &a, SeedPairing::Paired, 200, 11).unwrap();
        assert_eq!((d.mean, d.lo, d.hi), (0.0, 0.0, 0.0));
    }

    #[test]
    fn the_same_seed_gives_the_same_interval_and_another_seed_another() {
        let a = vec![
            vec![0.1, 0.4, 0.35, 0.8, 0.2],
            vec![0.3, 0.1, 0.5, 0.9, 0.0],
        ];
        let b = vec![vec![0.0, 0.2, 0.3, 0.4, 0.1]];
        let run = |seed| paired_bootstrap(&a, &b, SeedPairing::Independent, 300, seed).unwrap();
        assert_eq!(run(5), run(5));
        assert_ne!((run(5).lo, run(5).hi), (run(6).lo, run(6).hi));
    }

    #[test]
    fn bad_inputs_are_refused_with_what_is_wrong() {
        let ok = vec![vec![1.0, 2.0]];
        let err = |a: &[Vec<f64>], b: &[Vec<f64>], p| {
            paired_bootstrap(a, b, p, 10, 0).unwrap_err().to_string()
        };
        assert!(err(&[], &ok, SeedPairing::Independent).contains("at least one seed"));
        assert!(err(&ok, &[vec![1.0]], SeedPairing::Independent).contains("b's seed 0 has 1"));
        assert!(err(&ok, &[vec![1.0, f64::NAN]], SeedPairing::Independent).contains("NaN"));
        assert!(
            err(&ok, &[ok[0].clone(), ok[0].clone()], SeedPairing::Paired)
                .contains("as many seeds")
        );
        assert!(err(&[vec![]], &[vec![]], SeedPairing::Paired).contains("no trajectories"));
        assert!(paired_bootstrap(&ok, &ok, SeedPairing::Paired, 0, 0).is_err());
    }

    /// Coverage of the 95 % interval over `replications` simulated studies with a known
    /// difference: per trajectory a shared effect (large, cancelled by the pairing) and noise;
    /// per seed an effect of standard deviation `seed_sd`.
    fn coverage(replications: usize, trajectories: usize, seeds: usize, seed_sd: f64) -> f64 {
        const TRUE_DIFFERENCE: f64 = 0.3;
        let mut rng = ChaCha8Rng::seed_from_u64(2026);
        let (shared, noise) = (
            Normal::new(0.0, 2.0).unwrap(),
            Normal::new(0.0, 1.0).unwrap(),
        );
        let seed_effect = Normal::new(0.0, seed_sd.max(1e-300)).unwrap();
        let mut covered = 0;
        for rep in 0..replications {
            let traj: Vec<f64> = (0..trajectories).map(|_| shared.sample(&mut rng)).collect();
            let mut draw = |offset: f64| -> Vec<Vec<f64>> {
                (0..seeds)
                    .map(|_| {
                        let s = if seed_sd > 0.0 {
                            seed_effect.sample(&mut rng)
                        } else {
                            0.0
                        };
                        traj.iter()
                            .map(|m| m + offset + s + noise.sample(&mut rng))
                            .collect()
                    })
                    .collect()
            };
            let (a, b) = (draw(TRUE_DIFFERENCE), draw(0.0));
            let d = paired_bootstrap(&a, &b, SeedPairing::Independent, 1000, rep as u64).unwrap();
            covered += (d.lo <= TRUE_DIFFERENCE && TRUE_DIFFERENCE <= d.hi) as usize;
        }
        covered as f64 / replications as f64
    }

    #[test]
    fn the_interval_covers_a_known_difference_95_percent_of_the_time() {
        let c = coverage(400, 40, 1, 0.0);
        assert!(
            (0.91..=0.98).contains(&c),
            "coverage {c} over 400 replications"
        );
    }

    #[test]
    fn with_seeds_the_two_level_interval_covers_a_known_difference() {
        // eight independent seeds per condition with a seed effect of 0.3 (against the
        // per-seed mean's standard error of 0.16): the seed level carries part of the variance
        let c = coverage(400, 40, 8, 0.3);
        assert!(
            (0.91..=0.99).contains(&c),
            "coverage {c} over 400 replications"
        );
        // without the seed level the same data would be treated as 8 × 40 independent
        // measurements of one run: the interval must be wider than the trajectory-only one
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let effect = Normal::new(0.0, 0.5).unwrap();
        let a: Vec<Vec<f64>> = (0..8)
            .map(|_| {
                let s = effect.sample(&mut rng);
                (0..40).map(|t| s + (t % 7) as f64 * 0.1).collect()
            })
            .collect();
        let b = vec![vec![0.0; 40]];
        let two_level = paired_bootstrap(&a, &b, SeedPairing::Independent, 2000, 1).unwrap();
        let averaged: Vec<f64> = (0..40)
            .map(|t| a.iter().map(|r| r[t]).sum::<f64>() / 8.0)
            .collect();
        let one_level = paired_bootstrap(&[averaged], &b, SeedPairing::Paired, 2000, 1).unwrap();
        assert!((two_level.mean - one_level.mean).abs() < 1e-12);
        assert!(
            two_level.hi - two_level.lo > 3.0 * (one_level.hi - one_level.lo),
            "{two_level:?} against {one_level:?}"
        );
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
