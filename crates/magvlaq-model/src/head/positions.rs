//! Fourier features of the LiDAR tokens' horizontal positions (`head.lidar_position_octaves`;
//! ours, not the reference).
//!
//! The head aggregates the last Utonia stage as a bag of tokens: VLAQ's softmax and
//! residuals are permutation invariant, and the frozen encoder's features describe local
//! geometry (a few metres), so the descriptor cannot say *where* around the sensor a wall
//! stands. The aerial tile says exactly that (DINOv2's patch tokens carry their position),
//! and the hand-made bird's-eye-view baseline, which keeps it, beats the learned LiDAR
//! branch. Appending `sin`/`cos` of the east and north offsets at octave wavelengths lets
//! the projector give each token a place, so a query can gather "structure 10 m north".

use burn::tensor::Tensor;

/// Default longest wavelength (m): about one tile footprint of the synthetic worlds.
pub const DEFAULT_LONGEST_WAVELENGTH_M: f64 = 64.0;

/// Channels the encoding adds per octave: sin and cos of x and of y.
pub const CHANNELS_PER_OCTAVE: usize = 4;

/// Fourier features of the x and y columns of `pos` at wavelengths `longest_m / 2^k`,
/// k = 0..octaves; per octave the columns are `sin(w x), sin(w y), cos(w x), cos(w y)`
/// with `w = 2 pi 2^k / longest_m`. z is not encoded (the features carry height).
/// pos: [N, 3] metres -> [N, 4 * octaves]
pub fn fourier_positions(pos: Tensor<2>, octaves: usize, longest_m: f64) -> Tensor<2> {
    if octaves == 0 {
        let [n, _] = pos.dims();
        return Tensor::zeros([n, 0], &pos.device());
    }
    let xy = pos.narrow(1, 0, 2);
    let mut parts = Vec::with_capacity(2 * octaves);
    for k in 0..octaves {
        let w = std::f64::consts::TAU * (1u64 << k) as f64 / longest_m;
        let a = xy.clone().mul_scalar(w);
        parts.push(a.clone().sin());
        parts.push(a.cos());
    }
    Tensor::cat(parts, 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn hand_values_at_two_octaves() {
        let dev = Device::flex();
        // x = 16 m, y = -8 m with a 64 m longest wavelength: octave 0 is a quarter and
        // an eighth of a turn, octave 1 half and a quarter.
        let pos = Tensor::<2>::from_data(TensorData::new(vec![16.0f32, -8.0, 3.0], [1, 3]), &dev);
        let got = fourier_positions(pos, 2, 64.0).into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let want = [1.0, -h, 0.0, h, 0.0, -1.0, -1.0, 0.0];
        assert_eq!(got.len(), 2 * CHANNELS_PER_OCTAVE);
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn zero_octaves_add_no_channel() {
        let dev = Device::flex();
        let pos = Tensor::<2>::zeros([5, 3], &dev);
        assert_eq!(fourier_positions(pos, 0, 64.0).dims(), [5, 0]);
    }
}
