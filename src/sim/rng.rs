//! The simulator's seeded random numbers.
//!
//! Hand-written SplitMix64 (Steele, Lea & Flood 2014) rather than a crate: a
//! seed must render the same stack on every platform and with every future
//! build, so the algorithm is fixed here instead of in a dependency that may
//! change its stream between versions. Gaussian samples use the Irwin–Hall
//! sum of uniforms, which needs no `ln`/`cos` (whose last bit may differ
//! between platforms' maths libraries).

/// The SplitMix64 output function: a strong 64-bit mixer.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A hash of a seed and a list of integers (lattice coordinates, frame and
/// row numbers): stateless, so parallel code draws the same values in any
/// order.
#[inline]
pub fn hash(seed: u64, parts: &[u64]) -> u64 {
    let mut h = mix(seed ^ 0x6A09_E667_F3BC_C909);
    for &p in parts {
        h = mix(h ^ p.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    }
    h
}

/// A uniform value in [0, 1) from the top 24 bits of a hash.
#[inline]
pub fn unit_f32(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / 16_777_216.0)
}

/// SplitMix64, a small, fast, statistically solid generator.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng { state: seed }
    }

    /// A generator for one stream of a seed (one frame's noise, one object).
    pub fn stream(seed: u64, parts: &[u64]) -> Self {
        Rng::new(hash(seed, parts))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.state)
    }

    /// Uniform in [0, 1).
    #[inline]
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// A standard normal sample, approximated by the Irwin–Hall sum of eight
    /// 16-bit uniforms (two draws): mean 0, variance 1, tails cut at ±4.9σ.
    #[inline]
    pub fn gauss(&mut self) -> f32 {
        let a = self.next_u64();
        let b = self.next_u64();
        let mut s = 0u32;
        for k in 0..4 {
            s += ((a >> (16 * k)) & 0xFFFF) as u32 + ((b >> (16 * k)) & 0xFFFF) as u32;
        }
        // Eight uniforms on [0, 1): mean 4, variance 8/12.
        const SCALE: f32 = 1.224_744_9 / 65_536.0; // sqrt(12/8) / 2^16
        (s as f32 - 4.0 * 65_535.0) * SCALE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_is_fixed() {
        // The first SplitMix64 outputs for seed 0 (reference values of the
        // published algorithm): the stream must never change.
        let mut r = Rng::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn gauss_has_unit_moments() {
        let mut r = Rng::new(7);
        let n = 200_000;
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        for _ in 0..n {
            let g = r.gauss() as f64;
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "variance {var}");
    }
}
