//! A small seeded generator (SplitMix64) for every random choice of training: query
//! order, negative samples, augmentation draws, modality dropout. Streams are derived from
//! (seed, purpose, epoch, step) so a resumed run draws exactly what an uninterrupted one
//! would have.

use magvlaq_model::init::SeededRng;

/// The model crate's SplitMix64 stream, with derivation and sampling on top.
#[derive(Debug, Clone)]
pub struct Rng(SeededRng);

/// Odd constant mixing the derivation parts.
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(SeededRng::new(seed))
    }

    /// A generator for one purpose at one point of the run: each part re-seeds the
    /// stream from its previous output.
    pub fn derive(seed: u64, parts: &[u64]) -> Self {
        let mut r = SeededRng::new(seed);
        for &p in parts {
            r = SeededRng::new(r.next_u64() ^ p.wrapping_mul(GOLDEN));
        }
        Self(r)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0.uniform()
    }

    /// Uniform in 0..n (n >= 1), by rejection (no modulo bias).
    pub fn below(&mut self, n: usize) -> usize {
        let n = n.max(1) as u64;
        let zone = u64::MAX - u64::MAX % n;
        loop {
            let v = self.next_u64();
            if v < zone {
                return (v % n) as usize;
            }
        }
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = self.below(i + 1);
            items.swap(i, j);
        }
    }

    /// `k` distinct values of 0..n (all of them, shuffled, when k >= n).
    pub fn sample(&mut self, n: usize, k: usize) -> Vec<usize> {
        let mut all: Vec<usize> = (0..n).collect();
        let k = k.min(n);
        for i in 0..k {
            let j = i + self.below(n - i);
            all.swap(i, j);
        }
        all.truncate(k);
        all
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| Rng::derive(7, &[1, 2]).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(Rng::derive(7, &[1, 2]).next_u64(), Rng::derive(7, &[1, 3]).next_u64());
        assert_ne!(Rng::derive(7, &[1, 2]).next_u64(), Rng::derive(8, &[1, 2]).next_u64());
    }

    #[test]
    fn sample_is_distinct_and_uniform_enough() {
        let mut r = Rng::new(3);
        let s = r.sample(10, 4);
        let mut d = s.clone();
        d.sort_unstable();
        d.dedup();
        assert_eq!(d.len(), 4);
        assert_eq!(r.sample(3, 10).len(), 3);
        let mut counts = [0usize; 5];
        for _ in 0..50_000 {
            counts[r.below(5)] += 1;
        }
        for c in counts {
            assert!((c as f64 / 50_000.0 - 0.2).abs() < 0.01, "{counts:?}");
        }
        let u: f64 = (0..10_000).map(|_| r.uniform()).sum::<f64>() / 10_000.0;
        assert!((u - 0.5).abs() < 0.01);
    }
}
