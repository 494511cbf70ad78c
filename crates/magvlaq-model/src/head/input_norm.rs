//! Fixed per-channel standardisation of the encoder features entering the head
//! (`head.standardise_inputs`, ours, not the reference): `(x - mean) / std` per channel,
//! with the mean and standard deviation of training tokens measured once before the first
//! step (`magvlaq_train::input_stats`) and never trained.
//!
//! Why: frozen DINOv2 tokens share a large per-channel offset (demo world: a few channels
//! with |mean| ~6 against a typical std of 0.5; tiles' mean pairwise cosine 0.87). A random
//! projection of raw tokens carries mostly that offset, and Adam's per-weight steps keep
//! rebuilding it, so the head's descriptors stay close together and a few hub tiles win
//! most queries. A LayerNorm after the projection normalises each token across channels
//! and cannot remove an offset shared by all tokens. Folding the standardisation into the
//! projector's initial weights did not help either (the updates still act on raw inputs);
//! the fixed standardisation does (README, training finding 34).

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{ModelError, Result};

/// Smallest standard deviation a channel is divided by (a constant channel is centred to
/// 0 and not blown up).
pub const MIN_STD: f64 = 1e-3;

/// `(x - mean) * inv_std` over the last axis; both vectors are frozen parameters so that
/// checkpoints carry them.
#[derive(Module, Debug)]
pub struct InputNorm {
    /// `[C]` per-channel mean.
    pub mean: Param<Tensor<1>>,
    /// `[C]` per-channel 1 / max(std, MIN_STD).
    pub inv_std: Param<Tensor<1>>,
}

fn frozen(values: Vec<f32>, device: &Device) -> Param<Tensor<1>> {
    let n = values.len();
    Param::from_tensor(Tensor::<1>::from_data(TensorData::new(values, [n]), device)).set_require_grad(false)
}

impl InputNorm {
    /// The identity (mean 0, std 1) of width `dim`, until statistics are set.
    pub fn identity(dim: usize, device: &Device) -> Self {
        Self { mean: frozen(vec![0.0; dim], device), inv_std: frozen(vec![1.0; dim], device) }
    }

    /// Channel width.
    pub fn dim(&self) -> usize {
        self.mean.val().dims()[0]
    }

    /// The same module with these statistics (`[C]` each; std floored at [`MIN_STD`]).
    pub fn with_stats(self, mean: &[f32], std: &[f32]) -> Result<Self> {
        let c = self.dim();
        if mean.len() != c || std.len() != c {
            return Err(ModelError::shape([c, c], [mean.len(), std.len()]));
        }
        if let Some(bad) = mean.iter().chain(std).find(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!("input statistics must be finite, got {bad}")));
        }
        let device = self.mean.val().device();
        let inv: Vec<f32> = std.iter().map(|s| (1.0 / f64::from(*s).max(MIN_STD)) as f32).collect();
        Ok(Self { mean: frozen(mean.to_vec(), &device), inv_std: frozen(inv, &device) })
    }

    /// x: [.., C] -> [.., C]
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let mean = self.mean.val().unsqueeze::<D>();
        let inv = self.inv_std.val().unsqueeze::<D>();
        (x - mean) * inv
    }
}

/// Per-channel mean and standard deviation (population, f64 sums) of `rows` row-major
/// `[M, dim]`; None when there are no rows.
pub fn channel_stats(rows: &[f32], dim: usize) -> Option<(Vec<f32>, Vec<f32>)> {
    if dim == 0 || rows.is_empty() || !rows.len().is_multiple_of(dim) {
        return None;
    }
    let m = (rows.len() / dim) as f64;
    let mut sum = vec![0f64; dim];
    let mut sq = vec![0f64; dim];
    for row in rows.chunks_exact(dim) {
        for (j, &v) in row.iter().enumerate() {
            sum[j] += f64::from(v);
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / m).collect();
    for row in rows.chunks_exact(dim) {
        for (j, &v) in row.iter().enumerate() {
            let d = f64::from(v) - mean[j];
            sq[j] += d * d;
        }
    }
    Some((mean.iter().map(|v| *v as f32).collect(), sq.iter().map(|s| (s / m).sqrt() as f32).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_a_hand_made_matrix() {
        // Columns (1, 3) and (2, 2): means 2 and 2, stds 1 and 0.
        let (mean, std) = channel_stats(&[1.0, 2.0, 3.0, 2.0], 2).expect("rows");
        assert_eq!(mean, vec![2.0, 2.0]);
        assert_eq!(std, vec![1.0, 0.0]);
        assert!(channel_stats(&[], 2).is_none());
        assert!(channel_stats(&[1.0, 2.0, 3.0], 2).is_none(), "ragged");
    }

    #[test]
    fn forward_standardises_and_floors_a_constant_channel() {
        let dev = Device::flex();
        let norm = InputNorm::identity(2, &dev).with_stats(&[2.0, 2.0], &[0.5, 0.0]).expect("stats");
        let x = Tensor::<3>::from_data(TensorData::new(vec![3.0f32, 2.0, 1.0, 2.001], [1, 2, 2]), &dev);
        let y = norm.forward(x).into_data().try_to_vec::<f32>().expect("f32");
        let want = [2.0, 0.0, -2.0, 1.0];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-3, "{y:?} vs {want:?}");
        }
        assert!(InputNorm::identity(2, &dev).with_stats(&[0.0], &[1.0]).is_err(), "wrong width");
        assert!(InputNorm::identity(1, &dev).with_stats(&[f32::NAN], &[1.0]).is_err(), "NaN");
    }

    #[test]
    fn statistics_are_not_trained() {
        let dev = Device::flex().autodiff();
        let norm = InputNorm::identity(3, &dev).with_stats(&[1.0, 2.0, 3.0], &[1.0, 1.0, 1.0]).expect("stats");
        let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32; 6], [2, 3]), &dev).require_grad();
        let grads = norm.forward(x.clone()).sum().backward();
        assert!(norm.mean.val().grad(&grads).is_none() && norm.inv_std.val().grad(&grads).is_none());
        assert!(x.grad(&grads).is_some(), "the input still gets its gradient");
    }
}
