//! Small helpers shared by every module: named choices, seeded randomness, finiteness checks and
//! running work on rayon's pool. (Files, hashes and atomic writes are the I/O layer's: `io`.)

use crate::error::Result;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// An option whose value is one of a fixed set of names (a preset, a loss, a schedule …). The
/// library parses the names; the `ljepa` binary lists them in its help and errors.
pub trait Choice: Sized + Copy + PartialEq + 'static {
    /// Every accepted name with its value, in the order help texts list them.
    const CHOICES: &'static [(&'static str, Self)];

    /// The value of `name`; None for a name not in [`Self::CHOICES`].
    fn from_name(name: &str) -> Option<Self> {
        Self::CHOICES.iter().find(|c| c.0 == name).map(|c| c.1)
    }

    /// The name of this value (`?` if `CHOICES` lacks it).
    fn name(self) -> &'static str {
        Self::CHOICES
            .iter()
            .find(|c| c.1 == self)
            .map_or("?", |c| c.0)
    }
}

/// Standard-normal values from a seeded ChaCha8 stream. candle's CPU RNG cannot be seeded
/// (docs/candle.md §0.5), so every random tensor of the toolkit comes from here.
pub fn seeded_normal(seed: u64, shape: &[usize], device: &Device) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

/// Fails when a tensor holds NaN or infinite values; `what` names it in the message.
pub(crate) fn check_finite(t: &Tensor, what: &str) -> Result<()> {
    let v = t
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        crate::error::bail!(
            "{what}: holds a non-finite value ({} at flat index {i})",
            v[i]
        );
    }
    Ok(())
}

/// Runs `f` on a thread of rayon's global pool (directly, if this is one already).
///
/// Why: the CPU kernels split their work with rayon. Called from a thread outside the pool (a
/// binary's main thread), every parallel op hands its work to the pool and the caller sleeps on
/// a futex until it is done, then has to be woken: tens of µs on a VM, for each of the ~40
/// parallel ops of a batch-1 predictor forward. On a worker the same ops are work-stealing
/// joins: the calling worker takes a share itself and nobody sleeps between ops.
pub(crate) fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    rayon::scope(|_| f())
}

/// [`on_pool`] for a caller outside the pool, with up to `awake - 1` of the pool's other threads
/// kept awake until `f` returns: each runs a task that takes pending work (`rayon::yield_now`)
/// or spins, instead of going to sleep between `f`'s parallel ops. `awake` is the parallelism
/// `f`'s ops can use (a pool of 16 has no use for 15 spinners when an op has 8 tasks). Inside
/// the pool, just `f()`.
///
/// Why: a rayon worker that finds no work sleeps after a few µs, and on a VM a sleeping vCPU
/// halts and is given back to the host; waking it takes the host's scheduler, up to a
/// millisecond when the host is busy. A batch-1 predictor forward has ~20 parallel ops 0.1 ms
/// apart, so most of them waited for a wake-up (measured, 2 threads: best-of-30 forward 3.65 →
/// 3.12 ms, median of those 4.11 → 3.42 ms, for 8.0 → 11.8 CPU-ms of which the rest is
/// spinning). PyTorch's OpenMP threads spin between ops the same way.
pub(crate) fn on_pool_hot<R: Send>(awake: usize, f: impl FnOnce() -> R + Send) -> R {
    use std::sync::atomic::{AtomicBool, Ordering};
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let done = AtomicBool::new(false);
    rayon::scope(|s| {
        let home = rayon::current_thread_index();
        for _ in 1..rayon::current_num_threads().min(awake) {
            let done = &done;
            s.spawn(move |_| {
                // the thread running `f` may pick this task up while it waits inside one of
                // f's joins: spinning there would wait for itself
                if rayon::current_thread_index() == home {
                    return;
                }
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        let r = f();
        done.store(true, Ordering::Release);
        r
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// From outside the pool (the keepers run on the global pool's other threads while `f`'s
    /// parallel ops run, and stop when it returns), nested, and from inside a pool of one.
    #[test]
    fn on_pool_hot_returns_what_f_returns_and_ends() {
        use rayon::prelude::*;
        let sums = || -> u64 {
            (0..50u64)
                .map(|i| (0..10_000u64).into_par_iter().map(|x| x ^ i).sum::<u64>())
                .sum()
        };
        let want: u64 = (0..50u64)
            .map(|i| (0..10_000u64).map(|x| x ^ i).sum::<u64>())
            .sum();
        for _ in 0..20 {
            assert_eq!(on_pool_hot(8, sums), want);
            assert_eq!(on_pool_hot(2, || on_pool_hot(8, sums) + 1), want + 1);
        }
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert_eq!(one.install(|| on_pool_hot(8, sums)), want);
    }
}
