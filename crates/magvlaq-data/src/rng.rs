//! The workspace's one seeded generator: SplitMix64 (Steele, Lea and Flood 2014), small,
//! fast and well mixed, the same stream on every platform. The synthetic world, the
//! augmentation draws, the weight initialisers, training's sampling and the fuzz
//! mutator all draw from it (each with its own derivation on top).

/// SplitMix64's increment (the golden-ratio constant).
pub const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;
/// 2^-53: a 53-bit integer times this is uniform in [0, 1).
pub const UNIT_53: f64 = 1.0 / (1u64 << 53) as f64;

/// SplitMix64's finaliser: a strong 64-bit mix.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A SplitMix64 stream.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// The stream whose state starts at `state` (its first output is
    /// `mix64(state + GOLDEN_GAMMA)`).
    pub const fn from_state(state: u64) -> Self {
        Self { state }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        mix64(self.state)
    }

    /// Uniform in [0, 1), from the top 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * UNIT_53
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The published reference outputs of SplitMix64 seeded with 1234567 (Vigna's
    /// splitmix64.c), so every user of the stream keeps its numbers.
    #[test]
    fn the_stream_is_the_reference_splitmix64() {
        let mut r = SplitMix64::from_state(1_234_567);
        let got: Vec<u64> = (0..5).map(|_| r.next_u64()).collect();
        assert_eq!(
            got,
            [
                6_457_827_717_110_365_317,
                3_203_168_211_198_807_973,
                9_817_491_932_198_370_423,
                4_593_380_528_125_082_431,
                16_408_922_859_458_223_821
            ]
        );
        let u = SplitMix64::from_state(0).unit();
        assert!((0.0..1.0).contains(&u));
    }
}
