//! GeM pooling over tokens (the pooling baseline, REFERENCE 2.5):
//! g = (mean_n clamp(x_n, eps)^p)^(1/p), p learnable (init 3), then Linear -> out, L2.
//! With `mlp` the projection is the official code's `MLP` (`network_mm/mm.py`):
//! Linear -> LayerNorm -> ReLU -> Linear, out -> out.

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::init::{linear, SeededRng};
use crate::kernels::gem_pool::gem_power_mean;
use crate::ops::{l2_normalize, masked_mean_tokens};

/// Floor of GeM's clamp (the reference's eps).
pub const GEM_EPS: f64 = 1e-6;

/// GeM hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GemConfig {
    pub token_dim: usize,
    pub out_dim: usize,
    pub p: f64,
    /// Project with the official two-layer MLP instead of one Linear.
    pub mlp: bool,
}

impl Default for GemConfig {
    fn default() -> Self {
        Self { token_dim: 256, out_dim: 512, p: 3.0, mlp: false }
    }
}

/// LayerNorm epsilon of the MLP (PyTorch's default).
const MLP_LN_EPS: f64 = 1e-5;

/// The rest of the official MLP after its first Linear: LayerNorm, ReLU, Linear.
#[derive(Module, Debug)]
pub struct GemMlp {
    pub norm: LayerNorm,
    /// `[out, out]`.
    pub out: Linear,
}

/// GeM + projection.
#[derive(Module, Debug)]
pub struct Gem {
    /// The exponent, `[1]`.
    pub p: Param<Tensor<1>>,
    /// `[C, out]`: the projection, or the MLP's first layer.
    pub proj: Linear,
    /// The MLP's LayerNorm, ReLU and second layer (`GemConfig::mlp`).
    pub mlp: Option<GemMlp>,
}

impl Gem {
    pub fn new(cfg: &GemConfig, seed: u64, device: &Device) -> Result<Self> {
        if cfg.token_dim == 0 || cfg.out_dim == 0 || cfg.p <= 0.0 {
            return Err(ModelError::Config(format!("GeM needs positive dims and p: {cfg:?}")));
        }
        let mut rng = SeededRng::new(seed);
        let proj = linear(cfg.token_dim, cfg.out_dim, &mut rng, device);
        let mlp = cfg.mlp.then(|| GemMlp {
            norm: LayerNormConfig::new(cfg.out_dim).with_epsilon(MLP_LN_EPS).init(device),
            out: linear(cfg.out_dim, cfg.out_dim, &mut rng, device),
        });
        Ok(Self { p: Param::from_tensor(Tensor::<1>::from_floats([cfg.p as f32], device)), proj, mlp })
    }

    /// The pooled vector before the projection; `mask` holds each token's weight in the
    /// mean (1 real, 0 padding, or the per-sensor masses of `head.modality_balance`).
    /// tokens: [B, N, C], mask: [B, N] -> [B, C]
    pub fn pool(&self, tokens: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<2> {
        // The mean of powers: one fused pass each way on the CPU backend, burn's chain of
        // elementwise operations elsewhere (the same formula).
        let mean = match gem_power_mean(tokens.clone(), self.p.val(), mask.as_ref(), GEM_EPS) {
            Some(mean) => mean,
            None => {
                let p3 = self.p.val().reshape([1, 1, 1]);
                let powered = tokens.clamp_min(GEM_EPS).log().mul(p3).exp();
                masked_mean_tokens(powered, mask)
            }
        };
        let p2 = self.p.val().reshape([1, 1]);
        mean.log().div(p2).exp()
    }

    /// tokens: [B, N, C], mask: [B, N] -> [B, out], L2-normalised
    pub fn forward(&self, tokens: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<2> {
        let y = self.proj.forward(self.pool(tokens, mask));
        let y = match &self.mlp {
            Some(m) => m.out.forward(relu(m.norm.forward(y))),
            None => y,
        };
        l2_normalize(y)
    }
}
