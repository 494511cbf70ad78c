//! Low-rank adaptation of a linear projection: y = W x + b + (alpha / r) * B A x.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::init::{linear, tensor, uniform_values, SeededRng};

/// LoRA hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    /// Rank r of the update.
    pub rank: usize,
    /// Scale numerator: the update is multiplied by alpha / r.
    pub alpha: f64,
    /// Blocks that get LoRA (0-based); empty means all blocks.
    pub blocks: Vec<usize>,
}

impl Default for LoraConfig {
    fn default() -> Self {
        const DEFAULT_RANK: usize = 8;
        const DEFAULT_ALPHA: f64 = 16.0;
        Self { rank: DEFAULT_RANK, alpha: DEFAULT_ALPHA, blocks: Vec::new() }
    }
}

/// The low-rank pair: A `[in, r]` (random), B `[r, out]` (zeros, so the adapted layer starts
/// equal to the base layer).
#[derive(Module, Debug)]
pub struct Lora {
    /// Down projection `[d_in, rank]`.
    pub a: Param<Tensor<2>>,
    /// Up projection `[rank, d_out]`.
    pub b: Param<Tensor<2>>,
    /// alpha / rank.
    pub scale: f64,
}

impl Lora {
    /// New LoRA pair for a `[d_in, d_out]` projection; A is U(-1/sqrt(d_in), 1/sqrt(d_in))
    /// drawn from `rng`.
    pub fn new(d_in: usize, d_out: usize, config: &LoraConfig, rng: &mut SeededRng, device: &Device) -> Self {
        let bound = 1.0 / (d_in as f64).sqrt();
        let rank = config.rank.max(1);
        let a = tensor(uniform_values(d_in * rank, bound, rng), [d_in, rank], device);
        let b = Tensor::<2>::zeros([rank, d_out], device);
        Self { a: Param::from_tensor(a), b: Param::from_tensor(b), scale: config.alpha / rank as f64 }
    }

    /// x: [..., d_in] -> [..., d_out]
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let a = self.a.val().unsqueeze::<D>();
        let b = self.b.val().unsqueeze::<D>();
        x.matmul(a).matmul(b) * self.scale
    }
}

/// A linear projection (burn layout: weight `[d_in, d_out]`) with an optional LoRA update.
#[derive(Module, Debug)]
pub struct Projection {
    /// The base (pretrained) layer.
    pub base: Linear,
    /// The low-rank update, when LoRA is on for this layer.
    pub lora: Option<Lora>,
}

impl Projection {
    /// A fresh projection with bias (PyTorch's default init, drawn from `rng`).
    pub fn new(d_in: usize, d_out: usize, rng: &mut SeededRng, device: &Device) -> Self {
        Self { base: linear(d_in, d_out, rng, device), lora: None }
    }

    /// `[d_in, d_out]` of the base weight.
    pub fn dims(&self) -> [usize; 2] {
        self.base.weight.shape().dims()
    }

    /// Adds a LoRA update (A drawn from `rng`); the base layer is frozen.
    pub fn with_lora(self, config: &LoraConfig, rng: &mut SeededRng, device: &Device) -> Self {
        let [d_in, d_out] = self.dims();
        Self { base: self.base.no_grad(), lora: Some(Lora::new(d_in, d_out, config, rng, device)) }
    }

    /// x: [..., d_in] -> [..., d_out]
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match &self.lora {
            Some(lora) => self.base.forward(x.clone()) + lora.forward(x),
            None => self.base.forward(x),
        }
    }
}
