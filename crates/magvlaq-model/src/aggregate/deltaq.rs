//! ODE-conditioned query shift (REFERENCE 2.3), ground side only:
//! DeltaQ(e) = alpha * Linear(r -> S*D)(GELU(Linear(C -> r)(LN_plain(e)))), alpha = 0 at
//! init, NaN/inf -> 0; then scaled by `bias_scale` (0.1) and clamped per sample so that
//! ||dq||_F <= max_ratio (0.2) * ||q_k||_F, the clamp factor computed on detached norms
//! as the reference does.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::init::{linear_xavier_zero_bias, SeededRng};
use crate::ops::layer_norm_plain;

/// LayerNorm epsilon of PyTorch's default.
pub const DELTAQ_LN_EPS: f64 = 1e-5;
/// Norm floor of the clamp.
const NORM_FLOOR: f64 = 1e-12;

/// DeltaQ hyper-parameters (reference config: rank 64, alpha 0 learnable, scale 0.1,
/// max ratio 0.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeltaQConfig {
    pub state_dim: usize,
    pub rank: usize,
    pub alpha_init: f64,
    pub alpha_learn: bool,
    pub bias_scale: f64,
    /// 0 disables the clamp.
    pub max_ratio: f64,
}

impl Default for DeltaQConfig {
    fn default() -> Self {
        Self { state_dim: 256, rank: 64, alpha_init: 0.0, alpha_learn: true, bias_scale: 0.1, max_ratio: 0.2 }
    }
}

/// The query-shift generator.
#[derive(Module, Debug)]
pub struct DeltaQ {
    pub w_down: Linear,
    pub w_up_q: Linear,
    /// The gate, a scalar `[1]`.
    pub alpha: Param<Tensor<1>>,
    pub n_queries: usize,
    pub query_dim: usize,
    pub bias_scale: f64,
    pub max_ratio: f64,
}

impl DeltaQ {
    /// A seeded DeltaQ for S queries of dimension D.
    pub fn new(cfg: &DeltaQConfig, n_queries: usize, query_dim: usize, seed: u64, device: &Device) -> Result<Self> {
        if cfg.state_dim == 0 || cfg.rank == 0 || n_queries == 0 || query_dim == 0 {
            return Err(ModelError::Config(format!("DeltaQ dimensions must be positive: {cfg:?}")));
        }
        let mut rng = SeededRng::new(seed);
        let alpha = Param::from_tensor(Tensor::<1>::from_floats([cfg.alpha_init as f32], device));
        let alpha = if cfg.alpha_learn { alpha } else { alpha.set_require_grad(false) };
        Ok(Self {
            w_down: linear_xavier_zero_bias(cfg.state_dim, cfg.rank, &mut rng, device),
            w_up_q: linear_xavier_zero_bias(cfg.rank, n_queries * query_dim, &mut rng, device),
            alpha,
            n_queries,
            query_dim,
            bias_scale: cfg.bias_scale,
            max_ratio: cfg.max_ratio,
        })
    }

    /// The raw shift alpha * W_up(GELU(W_down(LN(e)))), non-finite values zeroed.
    /// e_fuse: [B, C] -> [B, S, D]
    pub fn raw(&self, e_fuse: Tensor<2>) -> Tensor<3> {
        let [b, _] = e_fuse.dims();
        let h = gelu(self.w_down.forward(layer_norm_plain(e_fuse, DELTAQ_LN_EPS)));
        let q = self.w_up_q.forward(h).reshape([b, self.n_queries, self.query_dim]);
        let out = q * self.alpha.val().reshape([1, 1, 1]);
        let bad = out.clone().is_nan().bool_or(out.clone().is_inf());
        out.mask_fill(bad, 0.0)
    }

    /// The shift the ground side adds to `q_k` [S, D]: raw * bias_scale, clamped per
    /// sample to ||dq|| <= max_ratio ||q_k||.
    /// e_fuse: [B, C] -> [B, S, D]
    pub fn forward(&self, e_fuse: Tensor<2>, q_k: Tensor<2>) -> Tensor<3> {
        let dq = self.raw(e_fuse).mul_scalar(self.bias_scale);
        if self.max_ratio <= 0.0 {
            return dq;
        }
        let [b, s, d] = dq.dims();
        let qk_norm = q_k.detach().powf_scalar(2.0).sum().sqrt().clamp_min(NORM_FLOOR);
        let dq_norm = dq.clone().detach().reshape([b, s * d]).powf_scalar(2.0).sum_dim(1).sqrt().clamp_min(NORM_FLOOR);
        let max_norm = qk_norm.mul_scalar(self.max_ratio).reshape([1, 1]);
        let factor = (max_norm / dq_norm).clamp_max(1.0).reshape([b, 1, 1]);
        dq * factor
    }

    /// The query-shift penalty L_q = mean over the batch of ||dq||_F^2.
    /// dq: [B, S, D] -> [1]
    pub fn penalty(dq: Tensor<3>) -> Tensor<1> {
        let [b, s, d] = dq.dims();
        dq.reshape([b, s * d]).powf_scalar(2.0).sum_dim(1).mean().reshape([1])
    }
}
