//! The cross-entropy method with the public planner's semantics (stable-worldmodel's CEMSolver
//! as C-JEPA configures it, docs/cjepa.md §5.2; docs/planning.md §2):
//!
//! 1. mean = 0 (or a warm start) and "var" = `init_std` everywhere. Despite its name the public
//!    code uses "var" as a **standard deviation**, so it is one here.
//! 2. Each iteration draws candidates = N(0, 1) · std + mean, **sets candidate 0 to the mean**,
//!    scores them all, takes the `elites` lowest costs, and sets mean and std to the elites'
//!    mean and **unbiased** (n − 1) standard deviation.
//! 3. The plan is the **final mean**, not the best candidate seen. There are **no action bounds
//!    and no clipping**.
//!
//! The noise comes from ChaCha8 (candle's CPU RNG cannot be seeded, docs/candle.md §0.5): the
//! normals of iteration i are stream i of the seed, drawn in candidate-major order for all
//! candidates at once, so they do not depend on how the cost function batches its work.
//! Ties in cost are broken by candidate index (torch.topk leaves their order unspecified).

use crate::error::{ensure, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// The cross-entropy method's sizes (docs/planning.md; the public planner's values in the field
/// comments).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CemOptions {
    /// Candidates per iteration (public: 300).
    pub samples: usize,
    /// Iterations (public: 30).
    pub iterations: usize,
    /// Elites kept per iteration (public: 30).
    pub elites: usize,
    /// Blocks per candidate (public: 5).
    pub horizon: usize,
    /// Values per block (the stacked action width).
    pub width: usize,
    /// The initial standard deviation ("var_scale", public: 1.0).
    pub init_std: f64,
    /// Seed of the ChaCha8 stream the candidates' normals come from (iteration i uses stream i).
    pub seed: u64,
}

impl CemOptions {
    /// Refuses sizes CEM cannot run with (fewer than 2 samples or elites, elites > samples, zero
    /// horizon or width, a non-positive std); messages name the CLI flags.
    pub fn check(&self) -> Result<()> {
        ensure!(self.samples >= 2, "--samples must be at least 2");
        ensure!(self.iterations >= 1, "--iterations must be at least 1");
        ensure!(
            (2..=self.samples).contains(&self.elites),
            "--elites must be in 2..={} (the unbiased std of the elites needs two)",
            self.samples
        );
        ensure!(self.horizon >= 1, "--horizon must be at least 1");
        ensure!(self.width >= 1, "the action width must be at least 1");
        ensure!(
            self.init_std.is_finite() && self.init_std > 0.0,
            "--init-std must be positive and finite"
        );
        Ok(())
    }

    fn values(&self) -> usize {
        self.horizon * self.width
    }
}

/// One iteration's record.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CemIteration {
    /// The cost of candidate 0 (the iteration's starting mean).
    pub mean_cost: f64,
    /// The lowest cost of the iteration.
    pub best_cost: f64,
    /// The mean cost of the elites.
    pub elite_cost: f64,
    /// The mean of the new standard deviation over every value.
    pub std_mean: f64,
}

/// What [`cem`] returns: the final distribution and a record per iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct CemResult {
    /// The final mean, [horizon × width] row-major: the plan.
    pub mean: Vec<f32>,
    /// The final standard deviation.
    pub std: Vec<f32>,
    /// One record per iteration, in order.
    pub iterations: Vec<CemIteration>,
}

/// Runs CEM; `cost` scores `samples` candidates given as [samples × horizon × width] values
/// (candidate-major) and returns one cost each. `init_mean` is a warm start (None: zeros).
pub fn cem(
    opts: &CemOptions,
    init_mean: Option<&[f32]>,
    cost: impl FnMut(&[f32]) -> Result<Vec<f64>>,
) -> Result<CemResult> {
    cem_bounded(opts, init_mean, None, cost)
}

/// [`cem`] with optional box bounds `(lo, hi)`, one pair per value of a block (`width` each):
/// every drawn candidate is clipped into the box before it is scored (the mean of clipped
/// elites stays inside it, so candidate 0 does too). `None` is the public solver, unchanged.
pub fn cem_bounded(
    opts: &CemOptions,
    init_mean: Option<&[f32]>,
    bounds: Option<(&[f32], &[f32])>,
    mut cost: impl FnMut(&[f32]) -> Result<Vec<f64>>,
) -> Result<CemResult> {
    opts.check()?;
    if let Some((lo, hi)) = bounds {
        ensure!(
            lo.len() == opts.width && hi.len() == opts.width,
            "the action bounds have {} / {} values, a block {}",
            lo.len(),
            hi.len(),
            opts.width
        );
        ensure!(
            lo.iter()
                .zip(hi)
                .all(|(a, b)| a.is_finite() && b.is_finite() && a <= b),
            "the action bounds must be finite with lo <= hi"
        );
    }
    let m = opts.values();
    let mut mean = match init_mean {
        Some(v) => {
            ensure!(
                v.len() == m,
                "the warm start has {} values, the plan {m}",
                v.len()
            );
            v.to_vec()
        }
        None => vec![0.0f32; m],
    };
    if let Some((lo, hi)) = bounds {
        for (j, v) in mean.iter_mut().enumerate() {
            *v = v.clamp(lo[j % opts.width], hi[j % opts.width]);
        }
    }
    let mut std = vec![opts.init_std as f32; m];
    let mut log = Vec::with_capacity(opts.iterations);
    let mut cands = vec![0.0f32; opts.samples * m];
    for it in 0..opts.iterations {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        rng.set_stream(it as u64);
        for (j, c) in cands.iter_mut().enumerate() {
            let z: f32 = StandardNormal.sample(&mut rng);
            // torch: randn(...) * var + mean, in float32
            *c = z * std[j % m] + mean[j % m];
        }
        if let Some((lo, hi)) = bounds {
            for (j, c) in cands.iter_mut().enumerate() {
                let k = j % opts.width;
                *c = c.clamp(lo[k], hi[k]);
            }
        }
        // candidate 0 is the mean itself (the public solver overwrites it after drawing)
        cands[..m].copy_from_slice(&mean);
        let costs = cost(&cands)?;
        ensure!(
            costs.len() == opts.samples,
            "the cost function returned {} costs for {} candidates",
            costs.len(),
            opts.samples
        );
        if let Some(i) = costs.iter().position(|c| !c.is_finite()) {
            crate::error::bail!(
                "iteration {it}: candidate {i} has a non-finite cost {}",
                costs[i]
            );
        }
        let mut order: Vec<usize> = (0..opts.samples).collect();
        order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]).then(a.cmp(&b)));
        let elites = &order[..opts.elites];
        let e = opts.elites as f64;
        for v in 0..m {
            let mu = elites.iter().map(|&i| cands[i * m + v] as f64).sum::<f64>() / e;
            let var = elites
                .iter()
                .map(|&i| (cands[i * m + v] as f64 - mu).powi(2))
                .sum::<f64>()
                / (e - 1.0);
            mean[v] = mu as f32;
            std[v] = var.sqrt() as f32;
        }
        log.push(CemIteration {
            mean_cost: costs[0],
            best_cost: costs[order[0]],
            elite_cost: elites.iter().map(|&i| costs[i]).sum::<f64>() / e,
            std_mean: std.iter().map(|&s| s as f64).sum::<f64>() / m as f64,
        });
    }
    Ok(CemResult {
        mean,
        std,
        iterations: log,
    })
}

/// The warm start of the next plan after executing `executed` blocks of `mean` (public:
/// `receding_horizon`): the remaining blocks shifted to the front, zeros after them. With
/// executed = horizon (the public setting) this is all zeros, so each replan starts from 0.
pub fn shift_warm_start(mean: &[f32], width: usize, executed: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; mean.len()];
    let skip = (executed * width).min(mean.len());
    out[..mean.len() - skip].copy_from_slice(&mean[skip..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(seed: u64) -> CemOptions {
        CemOptions {
            samples: 64,
            iterations: 20,
            elites: 8,
            horizon: 3,
            width: 2,
            init_std: 1.0,
            seed,
        }
    }

    #[test]
    fn warm_start_shifts_and_zero_fills() {
        let m = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert_eq!(
            shift_warm_start(&m, 2, 1),
            vec![3.0, 4.0, 5.0, 6.0, 0.0, 0.0]
        );
        assert_eq!(shift_warm_start(&m, 2, 3), vec![0.0; 6]);
        assert_eq!(shift_warm_start(&m, 2, 0), m.to_vec());
    }

    #[test]
    fn bounded_candidates_stay_in_the_box_and_unbounded_is_cem() {
        // a cost that pulls every value to 5: unbounded CEM goes past the box, bounded CEM
        // scores only candidates inside it and ends at its edge
        let pull = |c: &[f32]| -> Result<Vec<f64>> {
            Ok(c.chunks(6)
                .map(|v| v.iter().map(|&x| (x as f64 - 5.0).powi(2)).sum())
                .collect())
        };
        let (lo, hi) = ([-1.0f32, -0.5], [1.0f32, 0.25]);
        let mut seen_outside = false;
        let b = cem_bounded(&opts(3), None, Some((&lo, &hi)), |c| {
            for (j, &x) in c.iter().enumerate() {
                seen_outside |= x < lo[j % 2] || x > hi[j % 2];
            }
            pull(c)
        })
        .unwrap();
        assert!(!seen_outside, "a candidate outside the bounds was scored");
        for (j, &x) in b.mean.iter().enumerate() {
            assert!((x - hi[j % 2]).abs() < 1e-3, "value {j}: {x}");
        }
        let u = cem(&opts(3), None, pull).unwrap();
        assert!(u.mean.iter().all(|&x| x > 1.5), "{:?}", u.mean);
        assert_eq!(u, cem_bounded(&opts(3), None, None, pull).unwrap());
        // bounds of the wrong width or crossed are refused
        assert!(cem_bounded(&opts(3), None, Some((&lo[..1], &hi[..1])), pull).is_err());
        assert!(cem_bounded(&opts(3), None, Some((&hi, &lo)), pull).is_err());
    }

    #[test]
    fn bad_options_are_refused() {
        let mut o = opts(0);
        o.elites = 1;
        assert!(cem(&o, None, |c| Ok(vec![0.0; c.len() / 6])).is_err());
        let mut o = opts(0);
        o.elites = 65;
        assert!(o.check().is_err());
        assert!(cem(&opts(0), Some(&[0.0; 5]), |c| Ok(vec![0.0; c.len() / 6])).is_err());
        // a cost function returning the wrong count
        assert!(cem(&opts(0), None, |_| Ok(vec![0.0; 3])).is_err());
    }
}
