//! Helpers the integration tests share (`mod common;` in a test file).

// Each test file uses some of them.
#![allow(dead_code)]

use allfocus::Frame;

/// The one seeded generator of the tests, examples and benchmarks: the
/// simulator's SplitMix64, whose stream is fixed on every platform.
pub use allfocus::sim::rng::Rng;

/// Draws on [`Rng`] the tests share.
pub trait Draw {
    /// Uniform in `0..n`.
    fn below(&mut self, n: u64) -> u64;
    /// A uniform u32 (the high half of a draw).
    fn next_u32(&mut self) -> u32;
}

impl Draw for Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }

    fn next_u32(&mut self) -> u32 {
        (self.next_u64() >> 32) as u32
    }
}

/// A `w`×`h` Gray8 frame of uniform noise.
pub fn noise_gray8(w: u32, h: u32, rng: &mut Rng) -> Frame {
    let data = (0..w * h).map(|_| (rng.next_u64() >> 56) as u8).collect();
    Frame::gray8(w, h, data).unwrap()
}
