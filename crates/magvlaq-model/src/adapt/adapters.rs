//! Bottleneck adapters of the paper's ablation, applied to a block's output tokens:
//! x + up(act(mix(down(x)))). `up` starts at zero, so an adapted model starts equal to the
//! pretrained one. The MLP adapter has no token mixing; the MultiConv adapter mixes the
//! patch tokens with parallel 1x1, 3x3 and 5x5 convolutions on the patch grid (summed),
//! while CLS/register tokens pass the identity branch.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::encoders::dinov2::TokenGrid;
use crate::init::{linear, tensor, uniform_values, SeededRng};

/// Kernel sizes of the MultiConv adapter's parallel branches.
pub const MULTICONV_KERNELS: [usize; 3] = [1, 3, 5];

/// Which adapter and where.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AdapterKind {
    /// Bottleneck MLP: down -> GELU -> up.
    Mlp,
    /// Bottleneck with multi-scale convolutions on the patch grid.
    MultiConv,
}

/// Adapter hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterConfig {
    /// Adapter type.
    pub kind: AdapterKind,
    /// Bottleneck width.
    pub bottleneck: usize,
    /// Blocks that get an adapter after them (0-based); empty means all blocks.
    pub blocks: Vec<usize>,
}

impl Default for AdapterConfig {
    fn default() -> Self {
        const DEFAULT_BOTTLENECK: usize = 64;
        Self { kind: AdapterKind::MultiConv, bottleneck: DEFAULT_BOTTLENECK, blocks: Vec::new() }
    }
}

fn zero_linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).with_initializer(burn::nn::Initializer::Zeros).init(device)
}

/// Down -> GELU -> up, residual.
#[derive(Module, Debug)]
pub struct MlpAdapter {
    /// `[C, bottleneck]`.
    pub down: Linear,
    /// `[bottleneck, C]`, zero-initialised.
    pub up: Linear,
}

impl MlpAdapter {
    /// New adapter for width `dim`, its down projection drawn from `rng`.
    pub fn new(dim: usize, bottleneck: usize, rng: &mut SeededRng, device: &Device) -> Self {
        Self { down: linear(dim, bottleneck, rng, device), up: zero_linear(bottleneck, dim, device) }
    }

    /// x: [B, T, C] -> [B, T, C]
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = gelu(self.down.forward(x.clone()));
        x + self.up.forward(h)
    }
}

/// Down -> (sum of 1x1, 3x3, 5x5 convs over the patch grid) -> GELU -> up, residual.
#[derive(Module, Debug)]
pub struct MultiConvAdapter {
    /// `[C, bottleneck]`.
    pub down: Linear,
    /// One same-padded convolution per kernel size in [`MULTICONV_KERNELS`].
    pub convs: Vec<Conv2d>,
    /// `[bottleneck, C]`, zero-initialised.
    pub up: Linear,
}

impl MultiConvAdapter {
    /// New adapter for width `dim`, its down projection and convolutions drawn from `rng`.
    pub fn new(dim: usize, bottleneck: usize, rng: &mut SeededRng, device: &Device) -> Self {
        let down = linear(dim, bottleneck, rng, device);
        let convs = MULTICONV_KERNELS
            .iter()
            .map(|&k| {
                let mut conv = Conv2dConfig::new([bottleneck, bottleneck], [k, k])
                    .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
                    .init(device);
                // PyTorch's Conv2d default: weight and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in)),
                // fan_in = in_channels k^2 (burn's own init is unseeded).
                let bound = 1.0 / ((bottleneck * k * k) as f64).sqrt();
                let w = uniform_values(bottleneck * bottleneck * k * k, bound, rng);
                conv.weight = Param::from_tensor(tensor(w, [bottleneck, bottleneck, k, k], device));
                conv.bias =
                    Some(Param::from_tensor(tensor(uniform_values(bottleneck, bound, rng), [bottleneck], device)));
                conv
            })
            .collect();
        Self { down, convs, up: zero_linear(bottleneck, dim, device) }
    }

    /// x: [B, T, C] with T = grid.prefix + grid.h * grid.w -> [B, T, C]
    pub fn forward(&self, x: Tensor<3>, grid: TokenGrid) -> Tensor<3> {
        let [b, t, _] = x.dims();
        let h = self.down.forward(x.clone());
        let [_, _, r] = h.dims();
        let prefix = h.clone().narrow(1, 0, grid.prefix);
        let patches = h.narrow(1, grid.prefix, t - grid.prefix);
        // [B, N, r] -> [B, r, h, w]
        let map = patches.swap_dims(1, 2).reshape([b, r, grid.h, grid.w]);
        let mut mixed = self.convs[0].forward(map.clone());
        for conv in &self.convs[1..] {
            mixed = mixed + conv.forward(map.clone());
        }
        let mixed = mixed.reshape([b, r, grid.h * grid.w]).swap_dims(1, 2);
        let h = gelu(Tensor::cat(vec![prefix, mixed], 1));
        x + self.up.forward(h)
    }
}
