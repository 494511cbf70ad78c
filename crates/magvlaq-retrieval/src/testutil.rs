//! Deterministic test data (xorshift64), no dependency needed.

/// Marsaglia's xorshift64: tiny, seeded, reproducible everywhere.
pub struct XorShift(u64);

impl XorShift {
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// `n` floats uniform in [-1, 1).
    pub fn floats(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.uniform()).collect()
    }

    /// `n` small integers in [-3, 3] as f32: every product and sum is exact in f32, so a
    /// blocked f32 search and an f64 brute force agree bit for bit (ties included).
    pub fn small_ints(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| (self.next_u64() % 7) as f32 - 3.0).collect()
    }
}
