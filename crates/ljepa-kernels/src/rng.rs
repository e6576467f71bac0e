//! SplitMix64 (Steele, Lea, Flood 2014): 64-bit state, one addition and three
//! xor-shift-multiplies. The one copy of it: the report's bootstrap resamples draw from its
//! stream ([`SplitMix64::next_u64`], [`SplitMix64::below`]), and the dropout masks use its
//! counter form ([`SplitMix64::at`], the i-th output without the i steps before it, so a mask
//! fills in parallel). Simple enough to replicate exactly in NumPy with integer arithmetic.

/// The state increment (the golden ratio in 64-bit fixed point).
pub const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// A SplitMix64 stream; the field is its state, the seed before the first draw.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// The output function of a state.
    #[inline(always)]
    pub fn mix(mut z: u64) -> u64 {
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// The `i`-th output (0-based) of the stream seeded with `seed`: what `next_u64` returns
    /// after `i` earlier calls.
    #[inline(always)]
    pub fn at(seed: u64, i: u64) -> u64 {
        Self::mix(seed.wrapping_add(i.wrapping_add(1).wrapping_mul(GAMMA)))
    }

    /// The next output: the state advanced by [`GAMMA`], then mixed.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GAMMA);
        Self::mix(self.0)
    }

    /// An index in 0..n: the top 32 bits scaled by n (multiply-shift; bias < n / 2³²).
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }
}

/// Test inputs of the kernel tests: `len` values in [-1, 1) from a xorshift64 stream (not
/// SplitMix64) whose state starts at `seed · GAMMA | 1`.
#[cfg(test)]
pub(crate) fn test_values(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(GAMMA) | 1;
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect()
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
    fn counter_form_is_the_stream() {
        for seed in [0u64, 1, 0xDEAD_BEEF, u64::MAX] {
            let mut r = SplitMix64(seed);
            for i in 0..100 {
                assert_eq!(
                    SplitMix64::at(seed, i),
                    r.next_u64(),
                    "seed {seed}, output {i}"
                );
            }
        }
    }
}
