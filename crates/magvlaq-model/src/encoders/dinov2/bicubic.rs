//! PyTorch-exact bicubic resize (`interpolate(mode="bicubic", align_corners=False)`,
//! no antialias) as two small interpolation matrices, so the resize of the position grid
//! is a pair of matmuls that autodiff differentiates.

use burn::tensor::{Device, Tensor, TensorData};

/// Keys' cubic convolution coefficient used by PyTorch and ONNX (`cubic_coeff_a`).
pub const CUBIC_A: f64 = -0.75;
/// Taps of the cubic kernel.
const TAPS: usize = 4;

fn cubic_near(x: f64) -> f64 {
    ((CUBIC_A + 2.0) * x - (CUBIC_A + 3.0)) * x * x + 1.0
}

fn cubic_far(x: f64) -> f64 {
    ((CUBIC_A * x - 5.0 * CUBIC_A) * x + 8.0 * CUBIC_A) * x - 4.0 * CUBIC_A
}

/// The `[out, in]` matrix of a 1-D bicubic resize. `src_per_dst` is the source step per
/// output pixel: `in / out` for `size=`, `1 / scale_factor` for `scale_factor=`.
/// Source index of output i: (i + 0.5) * src_per_dst - 0.5; taps clamped to the border.
pub fn bicubic_matrix(input: usize, output: usize, src_per_dst: f64) -> Vec<f64> {
    let mut m = vec![0.0; output * input];
    if input == 0 {
        return m;
    }
    let last = input as i64 - 1;
    for i in 0..output {
        let real = (i as f64 + 0.5) * src_per_dst - 0.5;
        let base = real.floor();
        let t = real - base;
        let coeffs = [cubic_far(t + 1.0), cubic_near(t), cubic_near(1.0 - t), cubic_far(2.0 - t)];
        for (k, c) in coeffs.iter().enumerate().take(TAPS) {
            let idx = (base as i64 - 1 + k as i64).clamp(0, last) as usize;
            m[i * input + idx] += c;
        }
    }
    m
}

/// Resizes `[C, h_in, w_in]` to `[C, h_out, w_out]` with the given source steps.
/// x: [C, Hi, Wi] -> [C, Ho, Wo]
pub fn resize_bicubic(x: Tensor<3>, out: [usize; 2], src_per_dst: [f64; 2]) -> Tensor<3> {
    let [_, hi, wi] = x.dims();
    let device: Device = x.device();
    let wy = matrix_tensor(bicubic_matrix(hi, out[0], src_per_dst[0]), [out[0], hi], &device);
    let wx = matrix_tensor(bicubic_matrix(wi, out[1], src_per_dst[1]), [out[1], wi], &device);
    // [1, Ho, Hi] x [C, Hi, Wi] -> [C, Ho, Wi]; then x [1, Wi, Wo] -> [C, Ho, Wo].
    let rows = wy.unsqueeze::<3>().matmul(x);
    rows.matmul(wx.transpose().unsqueeze::<3>())
}

/// PIL's (and PyTorch `antialias=True`'s) bicubic coefficient.
pub const CUBIC_A_ANTIALIAS: f64 = -0.5;

/// A separable resampling filter for antialiased resizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AaFilter {
    /// Triangle, support 1 (PIL `BILINEAR`).
    Bilinear,
    /// Cubic with a = -0.5, support 2 (PIL `BICUBIC`, torch `antialias=True`).
    Bicubic,
}

impl AaFilter {
    fn support(self) -> f64 {
        match self {
            AaFilter::Bilinear => 1.0,
            AaFilter::Bicubic => 2.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            AaFilter::Bilinear => (1.0 - x).max(0.0),
            AaFilter::Bicubic => {
                let a = CUBIC_A_ANTIALIAS;
                if x < 1.0 {
                    ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * a
                } else {
                    0.0
                }
            }
        }
    }
}

/// The `[out, in]` matrix of an antialiased 1-D resize (PIL's `ImagingResample`, PyTorch's
/// `_upsample_*_aa`): the filter is stretched by in/out when shrinking, taps are cut at
/// the borders and each row is renormalised.
pub fn antialias_matrix(input: usize, output: usize, filter: AaFilter) -> Vec<f64> {
    let mut m = vec![0.0; output * input];
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    for i in 0..output {
        let center = (i as f64 + 0.5) * scale;
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(input as i64).max(0) as usize;
        let row = &mut m[i * input..(i + 1) * input];
        let mut total = 0.0;
        for (x, slot) in row.iter_mut().enumerate().take(xmax).skip(xmin) {
            let w = filter.weight((x as f64 - center + 0.5) / filterscale);
            *slot = w;
            total += w;
        }
        if total != 0.0 {
            row.iter_mut().for_each(|w| *w /= total);
        }
    }
    m
}

/// Antialiased bicubic resize (PyTorch `interpolate(mode="bicubic", antialias=True)`).
/// x: [C, Hi, Wi] -> [C, Ho, Wo]
pub fn resize_bicubic_antialias(x: Tensor<3>, out: [usize; 2]) -> Tensor<3> {
    let [_, hi, wi] = x.dims();
    let device: Device = x.device();
    let wy = antialias_matrix(hi, out[0], AaFilter::Bicubic);
    let wx = antialias_matrix(wi, out[1], AaFilter::Bicubic);
    let wy = matrix_tensor(wy, [out[0], hi], &device);
    let wx = matrix_tensor(wx, [out[1], wi], &device);
    wy.unsqueeze::<3>().matmul(x).matmul(wx.transpose().unsqueeze::<3>())
}

fn matrix_tensor(values: Vec<f64>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    let values: Vec<f32> = values.into_iter().map(|v| v as f32).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_sum_to_one_and_identity_at_same_size() {
        let m = bicubic_matrix(37, 16, 37.0 / 16.0);
        for row in m.chunks(37) {
            assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        let id = bicubic_matrix(5, 5, 1.0);
        for i in 0..5 {
            for j in 0..5 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((id[i * 5 + j] - want).abs() < 1e-12);
            }
        }
    }
}
