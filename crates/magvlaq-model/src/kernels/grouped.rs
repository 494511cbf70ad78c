//! Multi-head self-attention inside consecutive groups of rows, on any backend: the fused
//! kernel when no gradient is tracked ([`patch_attention`]); with one, on the flex
//! backend, its differentiable wrapper whose backward recomputes the probabilities
//! ([`patch_attention_tracked`]); elsewhere burn's `attention`, group by group. Memory is
//! O(rows x C) plus one `[len, len]` block per running (group, head) job, where burn's
//! composed attention keeps `[groups, H, len, len]` for the backward. Used by Utonia's
//! serialised patches and BoQ's transformer encoder.

use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Tensor, TensorData};

use super::autodiff::patch_attention_tracked;
use super::patch_attention;
use crate::encoders::utonia::patches::PatchGroup;

/// Query, key and value: the rows of a packed `[P, 3 * C]` projection.
pub(crate) const QKV: usize = 3;

/// `softmax(q k^T / sqrt(d)) v` per group and head.
/// qkv: [P, 3, H, d] (as [P, 3 H d]; `groups` partition the P rows) -> [P, H d]
pub fn grouped_attention(qkv: Tensor<2>, heads: usize, d: usize, groups: &[PatchGroup]) -> Tensor<2> {
    let c = heads * d;
    if !qkv.is_tracked() {
        if let Ok(data) = qkv.clone().into_data().convert::<f32>().try_into_vec::<f32>() {
            let out = patch_attention(&data, heads, d, groups);
            let rows = out.len() / c.max(1);
            return Tensor::<2>::from_data(TensorData::new(out, [rows, c]), &qkv.device());
        }
    }
    if let Some(out) = patch_attention_tracked(qkv.clone(), heads, d, groups) {
        return out;
    }
    let mut outs = Vec::with_capacity(groups.len());
    let mut start = 0;
    for g in groups {
        let rows = g.len * g.count;
        // [G*L, 3C] -> [G, L, 3, H, d] -> [3, G, H, L, d]
        let t = qkv.clone().narrow(0, start, rows).reshape([g.count, g.len, QKV, heads, d]).permute([2, 0, 3, 1, 4]);
        let part = |i: usize| t.clone().narrow(0, i, 1).reshape([g.count, heads, g.len, d]);
        let o = attention(part(0), part(1), part(2), None, None, AttentionModuleOptions::default());
        // [G, H, L, d] -> [G*L, C]
        outs.push(o.swap_dims(1, 2).reshape([rows, c]));
        start += rows;
    }
    if outs.len() == 1 {
        outs.remove(0)
    } else {
        Tensor::cat(outs, 0)
    }
}
