//! Seeded, platform-independent random numbers (SplitMix64) and hash-based noise keys.
//!
//! Every random choice of the generator comes from a [`Rng`] derived from the config seed
//! and a fixed tag path, or from [`hash_unit`] keyed by the same, so that the output does
//! not depend on thread scheduling.

pub use magvlaq_data::rng::mix64;
use magvlaq_data::rng::{SplitMix64, GOLDEN_GAMMA as GOLDEN, UNIT_53};

/// Hash of a key path.
pub fn hash_keys(keys: &[u64]) -> u64 {
    let mut h = GOLDEN;
    for &k in keys {
        h = mix64(h ^ k.wrapping_add(GOLDEN));
    }
    h
}

/// A uniform number in [0, 1) from a key path.
pub fn hash_unit(keys: &[u64]) -> f64 {
    (hash_keys(keys) >> 11) as f64 * UNIT_53
}

/// A standard normal number from a key path (Box-Muller on two hashed uniforms).
pub fn hash_normal(keys: &[u64]) -> f64 {
    let h = hash_keys(keys);
    let u1 = ((h >> 11) as f64 * UNIT_53).max(f64::MIN_POSITIVE);
    let u2 = (mix64(h) >> 11) as f64 * UNIT_53;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Tags naming the independent random streams of the generator.
pub mod tag {
    pub const SEQUENCE: u64 = 1;
    pub const ROADS: u64 = 2;
    pub const CITY: u64 = 3;
    pub const ROUTE: u64 = 4;
    pub const FRAMES: u64 = 5;
    pub const TILES: u64 = 6;
    pub const GNSS: u64 = 7;
    pub const LIDAR_NOISE: u64 = 8;
    pub const SAT_NOISE: u64 = 9;
    pub const LIGHT: u64 = 10;
    pub const TEXTURE: u64 = 11;
}

/// A small seeded generator (SplitMix64).
#[derive(Debug, Clone)]
pub struct Rng {
    stream: SplitMix64,
}

impl Rng {
    /// A generator for a key path (seed first).
    pub fn derive(keys: &[u64]) -> Self {
        Self { stream: SplitMix64::from_state(hash_keys(keys)) }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.stream.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        self.stream.unit()
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in [lo, hi) as f32.
    pub fn range_f32(&mut self, lo: f32, hi: f32) -> f32 {
        self.range(f64::from(lo), f64::from(hi)) as f32
    }

    /// Uniform index in 0..n (0 when n is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        ((self.unit() * n as f64) as usize).min(n - 1)
    }

    /// True with probability p.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(f64::MIN_POSITIVE);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// One element of a non-empty slice.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> Option<&'a T> {
        items.get(self.below(items.len()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_keys_same_stream() {
        let mut a = Rng::derive(&[1, 2, 3]);
        let mut b = Rng::derive(&[1, 2, 3]);
        let mut c = Rng::derive(&[1, 2, 4]);
        let xa: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut r = Rng::derive(&[7]);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
    }
}
