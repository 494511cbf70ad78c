//! Serialised patch attention: qkv projection, 3D RoPE on q and k, softmax attention inside
//! each patch of a serialisation (padded patches copy points of their predecessor, and
//! the copies' outputs are dropped), output projection. Without a gradient to track the
//! patches run through [`patch_attention`](crate::kernels::patch_attention); with one,
//! on the flex backend, through its differentiable wrapper
//! [`patch_attention_tracked`](crate::kernels::autodiff::patch_attention_tracked);
//! elsewhere through burn's `attention`.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor, TensorData};

use super::geometry::LayoutTensors;
use super::rope::Rope;
use crate::kernels::autodiff::patch_attention_tracked;
use crate::kernels::patch_attention;

/// Query, key and value.
const QKV: usize = 3;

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
    pub fn new(channels: usize, heads: usize, qkv_bias: bool, inv_freq: Vec<f32>, device: &Device) -> Self {
        Self {
            qkv: LinearConfig::new(channels, QKV * channels).with_bias(qkv_bias).init(device),
            proj: LinearConfig::new(channels, channels).init(device),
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
        if !padded.is_tracked() {
            if let Ok(data) = padded.clone().into_data().convert::<f32>().try_into_vec::<f32>() {
                let out = patch_attention(&data, h, d, &layout.groups);
                let slots = out.len() / c;
                let out = Tensor::<2>::from_data(TensorData::new(out, [slots, c]), &padded.device());
                return self.proj.forward(out.select(0, layout.scatter.clone()));
            }
        }
        // Training on the CPU backend: the fused kernel with a backward that recomputes
        // the probabilities (burn's composed attention would keep [patches, H, L, L]).
        if let Some(out) = patch_attention_tracked(padded.clone(), h, d, &layout.groups) {
            return self.proj.forward(out.select(0, layout.scatter.clone()));
        }
        let mut outs = Vec::with_capacity(layout.groups.len());
        let mut start = 0;
        for g in &layout.groups {
            let slots = g.len * g.count;
            // [G*L, 3C] -> [G, L, 3, H, d] -> [3, G, H, L, d]
            let t =
                padded.clone().narrow(0, start, slots).reshape([g.count, g.len, QKV, h, d]).permute([2, 0, 3, 1, 4]);
            let qkv_part = |i: usize| t.clone().narrow(0, i, 1).reshape([g.count, h, g.len, d]);
            let o = attention(qkv_part(0), qkv_part(1), qkv_part(2), None, None, AttentionModuleOptions::default());
            // [G, H, L, d] -> [G*L, C]
            outs.push(o.swap_dims(1, 2).reshape([slots, c]));
            start += slots;
        }
        let out = if outs.len() == 1 { outs.remove(0) } else { Tensor::cat(outs, 0) };
        self.proj.forward(out.select(0, layout.scatter.clone()))
    }
}
