//! The seeded random stream of a training run, whose exact position can be checkpointed.
//!
//! candle's CPU RNG cannot be seeded (docs/candle.md §0.5), so every random draw of training
//! (dropout, slot masking, the contrastive derangement, data order) comes from a ChaCha8
//! stream here and reaches candle through `Tensor::from_vec`. ChaCha's state is just
//! (seed, stream, word position), so saving those three and seeking back restores the stream
//! exactly, buffered words included.

use crate::error::{bail, Context, Result};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

pub(crate) const ALGORITHM: &str = "chacha8";

/// A uniform permutation of `0..n` (Fisher–Yates).
pub fn permutation(n: usize, rng: &mut impl Rng) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.random_range(0..=i);
        p.swap(i, j);
    }
    p
}

/// A permutation of `0..n` without fixed points (`d[i] != i` for every i), uniform over all
/// derangements: the training's contrastive negative and the evaluation's shuffled-action
/// condition. Uniform permutations are drawn until one has no fixed point (about e ≈ 2.7 draws
/// on average). Sattolo's algorithm would be cheaper but only yields the (n−1)! single-cycle
/// permutations, e.g. 6 of the 9 derangements of 4, so no two samples would ever swap.
pub fn derangement(n: usize, rng: &mut impl Rng) -> Result<Vec<usize>> {
    if n < 2 {
        bail!("a derangement needs at least 2 elements, got {n}");
    }
    // The chance of 1000 rejections in a row is (1 − 1/e)^1000 ≈ 1e-200.
    for _ in 0..1000 {
        let p = permutation(n, rng);
        if p.iter().enumerate().all(|(i, &j)| i != j) {
            return Ok(p);
        }
    }
    bail!("no derangement of {n} found in 1000 draws (the RNG is broken)")
}

/// A stream's position, as stored in the checkpoint's `ljepa.train` JSON. The 128-bit word
/// position is a decimal string so that no JSON reader rounds it through a double.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The generator's name (`chacha8`); a state for another is refused.
    pub algorithm: String,
    /// The 32-byte ChaCha key, hex.
    pub seed: String,
    /// The ChaCha stream number (see `for_stream`).
    pub stream: u64,
    /// The 128-bit word position within the stream, as a decimal string.
    pub word_pos: String,
}

/// A run's seeded random stream (ChaCha8), whose position a checkpoint saves and a resume restores.
#[derive(Clone, Debug)]
pub struct TrainRng {
    inner: ChaCha8Rng,
}

impl TrainRng {
    /// Stream 0 of `seed`.
    pub fn from_seed(seed: u64) -> Self {
        Self {
            inner: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// An independent stream of the same seed: e.g. one per epoch for the data order, so that
    /// the order of any epoch is recomputed from (seed, epoch) and needs no saved state.
    pub fn for_stream(seed: u64, stream: u64) -> Self {
        let mut inner = ChaCha8Rng::seed_from_u64(seed);
        inner.set_stream(stream);
        Self { inner }
    }

    /// The stream's seed, stream number and position, for the checkpoint.
    pub fn state(&self) -> RngState {
        RngState {
            algorithm: ALGORITHM.to_string(),
            seed: crate::io::hex(&self.inner.get_seed()),
            stream: self.inner.get_stream(),
            word_pos: self.inner.get_word_pos().to_string(),
        }
    }

    /// The stream at a checkpointed position; refuses another algorithm or a malformed seed or
    /// position.
    pub fn from_state(s: &RngState) -> Result<Self> {
        if s.algorithm != ALGORITHM {
            bail!(
                "RNG state is for `{}`, this build uses `{ALGORITHM}`",
                s.algorithm
            );
        }
        if s.seed.len() != 64 {
            bail!("RNG state: seed must be 64 hex digits, got {:?}", s.seed);
        }
        let mut key = [0u8; 32];
        for (i, b) in key.iter_mut().enumerate() {
            *b = u8::from_str_radix(&s.seed[2 * i..2 * i + 2], 16)
                .with_context(|| format!("RNG state: seed {:?} is not hex", s.seed))?;
        }
        let pos: u128 = s.word_pos.parse().with_context(|| {
            format!(
                "RNG state: word position {:?} is not an integer",
                s.word_pos
            )
        })?;
        let mut inner = ChaCha8Rng::from_seed(key);
        inner.set_stream(s.stream);
        inner.set_word_pos(pos);
        Ok(Self { inner })
    }

    /// The underlying generator, for draws the helpers below do not cover.
    pub fn inner(&mut self) -> &mut ChaCha8Rng {
        &mut self.inner
    }

    /// Uniform integer in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        self.inner.random_range(0..n)
    }

    /// A uniform permutation of `0..n` (Fisher–Yates).
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        permutation(n, &mut self.inner)
    }

    /// A uniform derangement of `0..n` (see [`derangement`]).
    pub fn derangement(&mut self, n: usize) -> Result<Vec<usize>> {
        derangement(n, &mut self.inner)
            .context("the contrastive negative needs a batch of at least 2")
    }

    /// A uniform k-subset of `0..n`, sorted (partial Fisher–Yates).
    pub fn subset(&mut self, n: usize, k: usize) -> Result<Vec<usize>> {
        if k > n {
            bail!("cannot choose {k} of {n} elements");
        }
        let mut p: Vec<usize> = (0..n).collect();
        for i in 0..k {
            let j = self.inner.random_range(i..n);
            p.swap(i, j);
        }
        let mut s = p[..k].to_vec();
        s.sort_unstable();
        Ok(s)
    }

    /// One k-subset of `0..n` per sample, and the matching `[batch, n]` f32 mask (1 = chosen),
    /// e.g. the object slots masked in the history of each sample.
    pub fn subset_mask(
        &mut self,
        batch: usize,
        n: usize,
        k: usize,
        device: &Device,
    ) -> Result<(Vec<Vec<usize>>, Tensor)> {
        let mut sets = Vec::with_capacity(batch);
        let mut mask = vec![0f32; batch * n];
        for b in 0..batch {
            let s = self.subset(n, k)?;
            for &i in &s {
                mask[b * n + i] = 1.0;
            }
            sets.push(s);
        }
        Ok((sets, Tensor::from_vec(mask, (batch, n), device)?))
    }

    /// An inverted-dropout mask as torch draws it: each element kept with probability `1 − p`
    /// and then worth `1/(1 − p)`, else 0. `p = 1` gives all zeros (as `torch.dropout` does).
    pub fn dropout_mask(&mut self, shape: &[usize], p: f64, device: &Device) -> Result<Tensor> {
        if !(0.0..=1.0).contains(&p) {
            bail!("dropout probability {p} must lie in [0, 1]");
        }
        let n: usize = shape.iter().product();
        let v: Vec<f32> = if p >= 1.0 {
            vec![0.0; n]
        } else {
            let keep = 1.0 - p;
            let scale = (1.0 / keep) as f32;
            (0..n)
                .map(|_| {
                    if self.inner.random::<f64>() < keep {
                        scale
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        Ok(Tensor::from_vec(v, shape, device)?)
    }

    /// `x` with dropout applied (identity when `!train` or `p == 0`, drawing nothing then).
    pub fn dropout(&mut self, x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
        if !train || p == 0.0 {
            return Ok(x.clone());
        }
        let m = self
            .dropout_mask(x.dims(), p, x.device())?
            .to_dtype(x.dtype())?;
        Ok(x.mul(&m)?)
    }

    /// Standard-normal f32 values.
    pub fn normal(&mut self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| StandardNormal.sample(&mut self.inner))
            .collect();
        Ok(Tensor::from_vec(v, shape, device)?)
    }

    /// Uniform f32 values in `[lo, hi)`.
    pub fn uniform(
        &mut self,
        shape: &[usize],
        lo: f32,
        hi: f32,
        device: &Device,
    ) -> Result<Tensor> {
        // also refuses NaN bounds, which `lo >= hi` would let through
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(lo < hi) {
            bail!("uniform: need lo < hi, got [{lo}, {hi})");
        }
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| lo + (hi - lo) * self.inner.random::<f32>())
            .collect();
        Ok(Tensor::from_vec(v, shape, device)?)
    }
}

/// The dataset indices of 0-based step `step`'s batch when every epoch is a fresh shuffle of
/// `0..n` and the last partial batch is dropped (`drop_last`, as C-JEPA trains). The shuffle
/// of epoch `e` is the permutation drawn from stream `STREAM_DATA + e` of `seed`, so a resumed
/// run gets the same batches without any saved data-loader state.
pub fn epoch_batch(seed: u64, step: u64, n: usize, batch: usize) -> Result<Vec<usize>> {
    if batch == 0 || batch > n {
        bail!("batch size {batch} must lie in 1..={n} (the number of training samples)");
    }
    let per_epoch = (n / batch) as u64;
    let epoch = step / per_epoch;
    let i = (step % per_epoch) as usize;
    let perm = TrainRng::for_stream(seed, STREAM_DATA + epoch).permutation(n);
    Ok(perm[i * batch..(i + 1) * batch].to_vec())
}

/// First stream of the per-epoch data shuffles; stream 0 is the training stream itself.
pub(crate) const STREAM_DATA: u64 = 1 << 32;
