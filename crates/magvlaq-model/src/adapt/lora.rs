//! Low-rank adaptation of a linear projection: y = W x + b + (alpha / r) * B A x.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Distribution, Tensor};
use serde::{Deserialize, Serialize};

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
    /// New LoRA pair for a `[d_in, d_out]` projection.
    pub fn new(d_in: usize, d_out: usize, config: &LoraConfig, device: &Device) -> Self {
        let bound = 1.0 / (d_in as f64).sqrt();
        let rank = config.rank.max(1);
        let a = Tensor::<2>::random([d_in, rank], Distribution::Uniform(-bound, bound), device);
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
    /// A fresh projection with bias.
    pub fn new(d_in: usize, d_out: usize, device: &Device) -> Self {
        Self { base: LinearConfig::new(d_in, d_out).init(device), lora: None }
    }

    /// `[d_in, d_out]` of the base weight.
    pub fn dims(&self) -> [usize; 2] {
        self.base.weight.shape().dims()
    }

    /// Adds a LoRA update; the base layer is frozen.
    pub fn with_lora(self, config: &LoraConfig, device: &Device) -> Self {
        let [d_in, d_out] = self.dims();
        Self { base: self.base.no_grad(), lora: Some(Lora::new(d_in, d_out, config, device)) }
    }

    /// x: [..., d_in] -> [..., d_out]
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match &self.lora {
            Some(lora) => self.base.forward(x.clone()) + lora.forward(x),
            None => self.base.forward(x),
        }
    }
}
