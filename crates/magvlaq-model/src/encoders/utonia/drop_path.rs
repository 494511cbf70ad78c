//! Stochastic depth in Utonia's blocks, the official fine-tuning regulariser
//! (`UtoniaFE`: `drop_path = 0.1`; `utonia/model.py` `Block`, timm's `DropPath` on the point
//! features): in a training forward, each point's attention branch and MLP branch are
//! each dropped with the block's rate and kept ones scaled by `1 / (1 - rate)`; the rates
//! rise linearly from 0 at the first block to the configured rate at the last
//! (`torch.linspace(0, drop_path, sum(enc_depths))`). Evaluation never drops.
//!
//! Masks come from the draw's seed, the block and the branch through SplitMix64, not from
//! a device RNG, so the same seed gives the same training run.

use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{ModelError, Result};
use crate::init::SeededRng;

/// Which residual branch of a block a mask drops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    Attention = 0,
    Mlp = 1,
}

/// The stochastic depth of one training forward: the masks' seed (a step's own, see the
/// trainer). None anywhere means an evaluation forward: nothing is dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DropPathDraw {
    pub seed: u64,
}

/// The configured rate at the last block, checked.
pub fn check_rate(rate: f32) -> Result<f32> {
    if (0.0..1.0).contains(&rate) {
        Ok(rate)
    } else {
        Err(ModelError::Config(format!("lidar.drop_path = {rate}: a drop rate must lie in [0, 1)")))
    }
}

/// Each block's rate, stage by stage: `rate * k / (blocks - 1)` for the k-th block overall.
/// depths: blocks per stage -> one rate per block of each stage
pub fn block_rates(rate: f32, depths: &[usize]) -> Vec<Vec<f32>> {
    let total: usize = depths.iter().sum();
    let mut k = 0usize;
    depths
        .iter()
        .map(|&d| {
            (0..d)
                .map(|_| {
                    let r = if total > 1 { rate * k as f32 / (total - 1) as f32 } else { rate };
                    k += 1;
                    r
                })
                .collect()
        })
        .collect()
}

/// The mask of one branch of block `block` (its index over all stages) for `n` points:
/// `[n, 1]`, 0 for a dropped point, `1 / (1 - rate)` for a kept one.
pub fn mask(draw: DropPathDraw, block: usize, branch: Branch, rate: f32, n: usize, device: &Device) -> Tensor<2> {
    let keep = 1.0 - rate;
    let stream = draw.seed ^ ((block as u64) << 8 | branch as u64).wrapping_mul(0xA24B_AED4_963E_E407);
    let mut rng = SeededRng::new(stream);
    let values: Vec<f32> = (0..n).map(|_| if rng.uniform() < f64::from(rate) { 0.0 } else { 1.0 / keep }).collect();
    Tensor::from_data(TensorData::new(values, [n, 1]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_rise_linearly_over_all_blocks() {
        // MAG-VLAQ's base depths (2, 2, 2, 6, 2): 14 blocks, 0.1 at the last.
        let r = block_rates(0.1, &[2, 2, 2, 6, 2]);
        let flat: Vec<f32> = r.iter().flatten().copied().collect();
        assert_eq!(r.iter().map(Vec::len).collect::<Vec<_>>(), vec![2, 2, 2, 6, 2]);
        assert_eq!(flat[0], 0.0);
        assert!((flat[13] - 0.1).abs() < 1e-7);
        assert!((flat[1] - 0.1 / 13.0).abs() < 1e-7 && (flat[7] - 0.7 / 13.0).abs() < 1e-7);
        assert!(check_rate(1.0).is_err() && check_rate(-0.1).is_err() && check_rate(0.0).is_ok());
    }

    #[test]
    fn masks_drop_the_rate_and_keep_the_mean() {
        let device = Device::default();
        let draw = DropPathDraw { seed: 7 };
        let n = 20_000;
        let m: Vec<f32> =
            mask(draw, 3, Branch::Mlp, 0.25, n, &device).into_data().try_to_vec::<f32>().unwrap_or_default();
        let dropped = m.iter().filter(|v| **v == 0.0).count() as f64 / n as f64;
        assert!((dropped - 0.25).abs() < 0.015, "dropped {dropped}");
        assert!(m.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.75).abs() < 1e-6));
        let mean = m.iter().map(|v| f64::from(*v)).sum::<f64>() / n as f64;
        assert!((mean - 1.0).abs() < 0.02, "an unbiased mask: mean {mean}");
        // Same draw, same mask; another block, branch or seed, another.
        let again: Vec<f32> =
            mask(draw, 3, Branch::Mlp, 0.25, n, &device).into_data().try_to_vec::<f32>().unwrap_or_default();
        assert_eq!(m, again);
        for other in [
            mask(draw, 4, Branch::Mlp, 0.25, n, &device),
            mask(draw, 3, Branch::Attention, 0.25, n, &device),
            mask(DropPathDraw { seed: 8 }, 3, Branch::Mlp, 0.25, n, &device),
        ] {
            assert_ne!(m, other.into_data().try_to_vec::<f32>().unwrap_or_default());
        }
    }
}
