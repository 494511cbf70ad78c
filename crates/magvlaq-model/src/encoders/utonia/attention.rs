//! Serialised patch attention: qkv projection, 3D RoPE on q and k, softmax attention inside
//! each patch of a serialisation (padded patches copy points of their predecessor, and
//! the copies' outputs are dropped), output projection. The patches run through
//! [`grouped_attention`] (the fused kernel, its differentiable wrapper on flex, or burn's
//! `attention` elsewhere).

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};

use super::geometry::LayoutTensors;
use super::rope::Rope;
use crate::init::{linear, linear_bias, SeededRng};
use crate::kernels::grouped::{grouped_attention, QKV};

/// Multi-head patch attention of one block.
#[derive(Module, Debug)]
pub struct SerializedAttention {
    /// `[C, 3C]` fused projection.
    pub qkv: Linear,
    /// `[C, C]` output projection.
    pub proj: Linear,
    /// The 3D RoPE frequencies.
    pub rope: Rope,
    /// Heads.
    pub heads: usize,
}

impl SerializedAttention {
    /// A randomly initialised attention of `channels` and `heads`.
    pub fn new(
        channels: usize,
        heads: usize,
        qkv_bias: bool,
        inv_freq: Vec<f32>,
        rng: &mut SeededRng,
        device: &Device,
    ) -> Self {
        Self {
            qkv: linear_bias(channels, QKV * channels, qkv_bias, rng, device),
            proj: linear(channels, channels, rng, device),
            rope: Rope::new(inv_freq, device),
            heads,
        }
    }

    /// x: [N, C], coord: [N, 3] -> [N, C]
    pub fn forward(&self, x: Tensor<2>, coord: &Tensor<2>, layout: &LayoutTensors) -> Tensor<2> {
        let [n, c] = x.dims();
        let (h, d) = (self.heads, c / self.heads);
        let qkv = self.qkv.forward(x).reshape([n, QKV, h, d]);
        let (cos, sin) = self.rope.cos_sin(coord.clone());
        let part = |i: usize| qkv.clone().narrow(1, i, 1).reshape([n, h, d]);
        let q = Rope::apply(part(0), &cos, &sin);
        let k = Rope::apply(part(1), &cos, &sin);
        // RoPE is per point, so rotating before the patch gather equals rotating after it.
        let qkv = Tensor::stack::<4>(vec![q, k, part(2)], 1).reshape([n, QKV * c]);
        let padded = qkv.select(0, layout.gather.clone());
        // Training on the CPU backend takes the fused kernel with a backward that
        // recomputes the probabilities (burn's composed attention would keep [patches, H,
        // L, L]).
        let out = grouped_attention(padded, h, d, &layout.groups);
        self.proj.forward(out.select(0, layout.scatter.clone()))
    }
}
