//! Seeded parameter initialisers. Values are drawn by this crate's own generator, not
//! the device RNG (which parallel tests share), so the same seed gives the same weights.

use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_data::rng::SplitMix64;

/// Scrambles a seed before it starts the stream (so seed 0 is no special state).
const SEED_SCRAMBLE: u64 = 0x5DEE_CE66_D1CE_4E5B;

/// The workspace's SplitMix64 stream ([`magvlaq_data::rng`]), seeded for weights.
#[derive(Debug, Clone)]
pub struct SeededRng(SplitMix64);

impl SeededRng {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::from_state(seed ^ SEED_SCRAMBLE))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0.unit()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(f64::MIN_POSITIVE);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// A tensor from f64 values.
pub fn tensor<const D: usize>(values: Vec<f64>, shape: [usize; D], device: &Device) -> Tensor<D> {
    let v: Vec<f32> = values.into_iter().map(|x| x as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// U(-bound, bound) values.
pub fn uniform_values(n: usize, bound: f64, rng: &mut SeededRng) -> Vec<f64> {
    (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) * bound).collect()
}

/// A Linear layer `[d_in, d_out]` with PyTorch's default init (kaiming-uniform weights and
/// bias, both U(-1/sqrt(d_in), 1/sqrt(d_in))).
pub fn linear(d_in: usize, d_out: usize, rng: &mut SeededRng, device: &Device) -> Linear {
    let bound = 1.0 / (d_in as f64).sqrt();
    linear_with(d_in, d_out, bound, Some(bound), rng, device)
}

/// A Linear layer `[d_in, d_out]` with PyTorch's default init, without a bias when `bias`
/// is false.
pub fn linear_bias(d_in: usize, d_out: usize, bias: bool, rng: &mut SeededRng, device: &Device) -> Linear {
    let mut l = linear(d_in, d_out, rng, device);
    if !bias {
        l.bias = None;
    }
    l
}

/// N(0, std^2) values as a tensor of `shape`.
pub fn normal_tensor<const D: usize>(shape: [usize; D], std: f64, rng: &mut SeededRng, device: &Device) -> Tensor<D> {
    let n = shape.iter().product();
    tensor((0..n).map(|_| rng.normal() * std).collect(), shape, device)
}

/// A Linear layer with Xavier-uniform weights and zero bias (the reference's DeltaQ init).
pub fn linear_xavier_zero_bias(d_in: usize, d_out: usize, rng: &mut SeededRng, device: &Device) -> Linear {
    let bound = (6.0 / (d_in + d_out) as f64).sqrt();
    linear_with(d_in, d_out, bound, None, rng, device)
}

/// A Linear layer `[d_in, d_out]` with U(-w_bound, w_bound) weights and U(-b, b) bias
/// (zero bias for None).
pub fn linear_with(
    d_in: usize,
    d_out: usize,
    w_bound: f64,
    b_bound: Option<f64>,
    rng: &mut SeededRng,
    device: &Device,
) -> Linear {
    let w = tensor(uniform_values(d_in * d_out, w_bound, rng), [d_in, d_out], device);
    let b = match b_bound {
        Some(bound) => tensor(uniform_values(d_out, bound, rng), [d_out], device),
        None => Tensor::zeros([d_out], device),
    };
    Linear { weight: Param::from_tensor(w), bias: Some(Param::from_tensor(b)) }
}

/// Rows of an (semi-)orthogonal `[rows, cols]` matrix, as `torch.nn.init.orthogonal_`:
/// QR of a Gaussian matrix with the signs of R's diagonal folded into Q.
pub fn orthogonal_values(rows: usize, cols: usize, rng: &mut SeededRng) -> Vec<f64> {
    // Orthonormalise the longer side's vectors by modified Gram-Schmidt.
    let (n, m) = if rows >= cols { (cols, rows) } else { (rows, cols) };
    // n vectors of length m.
    let mut vecs: Vec<Vec<f64>> = (0..n).map(|_| (0..m).map(|_| rng.normal()).collect()).collect();
    for i in 0..n {
        for j in 0..i {
            let (done, rest) = vecs.split_at_mut(i);
            let (vi, vj) = (&mut rest[0], &done[j]);
            let d: f64 = vi.iter().zip(vj).map(|(a, b)| a * b).sum();
            vi.iter_mut().zip(vj).for_each(|(a, b)| *a -= d * b);
        }
        let norm = vecs[i].iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-300);
        vecs[i].iter_mut().for_each(|x| *x /= norm);
    }
    let mut out = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] = if rows >= cols { vecs[c][r] } else { vecs[r][c] };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_rows_and_columns() {
        let mut rng = SeededRng::new(1);
        for (r, c) in [(8, 8), (4, 8), (8, 4)] {
            let q = orthogonal_values(r, c, &mut rng);
            // Q Q^T = I when r <= c, Q^T Q = I when r >= c.
            let (a, b, len) = if r <= c { (r, r, c) } else { (c, c, r) };
            for i in 0..a {
                for j in 0..b {
                    let d: f64 = (0..len)
                        .map(|k| if r <= c { q[i * c + k] * q[j * c + k] } else { q[k * c + i] * q[k * c + j] })
                        .sum();
                    assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12, "{r}x{c}");
                }
            }
        }
    }

    #[test]
    fn same_seed_same_values() {
        let a: Vec<u64> = (0..5).scan(SeededRng::new(7), |r, _| Some(r.next_u64())).collect();
        let b: Vec<u64> = (0..5).scan(SeededRng::new(7), |r, _| Some(r.next_u64())).collect();
        assert_eq!(a, b);
        let mut r = SeededRng::new(3);
        let xs: Vec<f64> = (0..20000).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05);
    }
}
