//! Dropout keep masks, counter-based: element i of a mask is kept iff the high 32 bits of the
//! i-th output of SplitMix64 seeded with the mask's seed are ≥ p·2³². So the mask fills in
//! parallel, vectorised, with the same values for any thread count (drawing every element from
//! ChaCha, as f64s, was 9–11 % of a fine-tuning step).

use rayon::prelude::*;

use crate::cpu::simd_dispatch;
use crate::rng::SplitMix64;

/// `n` keep values (1 = keep) from `seed`, each kept iff its SplitMix64 output's high 32 bits
/// are ≥ `threshold` (= p·2³², rounded).
pub fn keep_mask(seed: u64, n: usize, threshold: u64) -> Vec<u8> {
    const CHUNK: usize = 1 << 16;
    let mut out = vec![0u8; n];
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, o)| fill_keep(o, seed, (c * CHUNK) as u64, threshold));
    out
}

#[inline(always)]
fn fill_keep_generic(o: &mut [u8], seed: u64, start: u64, threshold: u64) {
    for (i, o) in o.iter_mut().enumerate() {
        let z = SplitMix64::at(seed, start + i as u64);
        *o = ((z >> 32) >= threshold) as u8;
    }
}
simd_dispatch!(fill_keep => fill_keep_generic(o: &mut [u8], seed: u64, start: u64, threshold: u64));
