//! The fused inference path of a Utonia stage (no gradient): the same block as
//! [`Block::forward`](super::block::Block::forward) on row-major f32 buffers, with the
//! submanifold convolution as gather -> gemm -> scatter-add per kernel offset, the dense
//! layers through `gemm` with their biases folded in, the RoPE rotation computed once per
//! stage, the AVX-512 patch attention and row-parallel LayerNorm / GELU. Tested against
//! the burn path (`tests/utonia_fast.rs`).

use super::block::Block;
use super::geometry::StageGeometry;
use super::neighbours::{NeighbourMap, CENTRE};
use crate::encoders::FrozenPrecision;
use crate::error::Result;
use crate::kernels::dense::{
    dense_linear, dense_norm, gelu_inplace, linear_bias_into, matmul_into, sized, tensor_values, DenseLinear,
    DenseNorm as Norm,
};
use crate::kernels::{add_assign, gather_rows_into, patch_attention_into, Kernel, SharedMut};

/// Axes of the 3D RoPE.
const AXES: usize = 3;

/// cos and sin of every (point, axis, frequency) angle of a stage.
#[derive(Debug, Clone)]
pub struct RopeTable {
    /// `[N, 3, m/2]`.
    cos: Vec<f32>,
    /// `[N, 3, m/2]`.
    sin: Vec<f32>,
    /// m/2.
    half: usize,
}

impl RopeTable {
    /// The angles `coord[a] * inv_freq[j]` of every point.
    pub fn new(coord: &[[f32; 3]], inv_freq: &[f32]) -> Self {
        let half = inv_freq.len();
        let mut cos = Vec::with_capacity(coord.len() * AXES * half);
        let mut sin = Vec::with_capacity(coord.len() * AXES * half);
        for p in coord {
            for &x in p {
                for &f in inv_freq {
                    let (s, c) = (x * f).sin_cos();
                    cos.push(c);
                    sin.push(s);
                }
            }
        }
        Self { cos, sin, half }
    }

    /// Rotates q and k of `qkv` `[N, 3, H, d]` in place (d = 6 * half).
    fn apply(&self, qkv: &mut [f32], heads: usize) {
        use rayon::prelude::*;
        let (half, m) = (self.half, 2 * self.half);
        let d = AXES * m;
        let row = 3 * heads * d;
        qkv.par_chunks_mut(row).enumerate().for_each(|(n, r)| {
            let cos = &self.cos[n * AXES * half..(n + 1) * AXES * half];
            let sin = &self.sin[n * AXES * half..(n + 1) * AXES * half];
            // q and k only (parts 0 and 1); v is not rotated.
            for head in r[..2 * heads * d].chunks_exact_mut(d) {
                for a in 0..AXES {
                    let seg = &mut head[a * m..(a + 1) * m];
                    for u in 0..half {
                        let (c, s) = (cos[a * half + u], sin[a * half + u]);
                        let (x1, x2) = (seg[u], seg[half + u]);
                        seg[u] = x1 * c - x2 * s;
                        seg[half + u] = x2 * c + x1 * s;
                    }
                }
            }
        });
    }
}

/// A snapshot of one block's weights for the fused path.
#[derive(Debug, Clone)]
pub struct FastBlock {
    /// `[27, C, C]`.
    conv_weight: Vec<f32>,
    /// `[C]`.
    conv_bias: Vec<f32>,
    cpe_linear: DenseLinear,
    cpe_norm: Norm,
    norm1: Norm,
    qkv: DenseLinear,
    proj: DenseLinear,
    norm2: Norm,
    fc1: DenseLinear,
    fc2: DenseLinear,
    heads: usize,
    order_index: usize,
    channels: usize,
}

impl FastBlock {
    /// The current weights of `block` (LayerNorm epsilon `eps`), its dense layers in
    /// `precision` (the sparse convolution stays f32).
    pub fn new(block: &Block, eps: f64, precision: FrozenPrecision) -> Result<Self> {
        let [_, c, _] = block.cpe.conv.weight.dims();
        let mut fast = Self {
            conv_weight: tensor_values(block.cpe.conv.weight.val())?,
            conv_bias: tensor_values(block.cpe.conv.bias.val())?,
            cpe_linear: dense_linear(&block.cpe.linear)?,
            cpe_norm: dense_norm(&block.cpe.norm, eps)?,
            norm1: dense_norm(&block.norm1, eps)?,
            qkv: dense_linear(&block.attn.qkv)?,
            proj: dense_linear(&block.attn.proj)?,
            norm2: dense_norm(&block.norm2, eps)?,
            fc1: dense_linear(&block.mlp.fc1)?,
            fc2: dense_linear(&block.mlp.fc2)?,
            heads: block.attn.heads,
            order_index: block.order_index,
            channels: c,
        };
        for layer in [&mut fast.cpe_linear, &mut fast.qkv, &mut fast.proj, &mut fast.fc1, &mut fast.fc2] {
            precision.apply(layer);
        }
        Ok(fast)
    }

    /// x: [N, C] updated in place on the voxels of `geo`; `rope` holds the stage's angles;
    /// `ws` the intermediate buffers (reused from block to block).
    pub fn forward(&self, x: &mut [f32], geo: &StageGeometry, rope: &RopeTable, ws: &mut Workspace) {
        let c = self.channels;
        sparse_conv_into(x, c, &self.conv_weight, &self.conv_bias, &geo.neighbours, ws);
        self.cpe_linear.forward_into(&ws.conv, &mut ws.normed);
        self.cpe_norm.forward_into(&ws.normed, &mut ws.conv);
        add_assign(x, &ws.conv);

        self.norm1.forward_into(x, &mut ws.normed);
        self.qkv.forward_into(&ws.normed, &mut ws.qkv);
        rope.apply(&mut ws.qkv, self.heads);
        let layout = &geo.layouts[self.order_index % geo.layouts.len()];
        gather_rows_into(&ws.qkv, 3 * c, &layout.gather, &mut ws.padded);
        patch_attention_into(Kernel::Auto, &ws.padded, self.heads, c / self.heads, &layout.groups, &mut ws.attended);
        gather_rows_into(&ws.attended, c, &layout.scatter, &mut ws.normed);
        self.proj.forward_add(&ws.normed, x);

        self.norm2.forward_into(x, &mut ws.normed);
        self.fc1.forward_into(&ws.normed, &mut ws.hidden);
        gelu_inplace(&mut ws.hidden);
        self.fc2.forward_add(&ws.hidden, x);
    }
}

/// Intermediate buffers of [`FastBlock::forward`].
#[derive(Debug, Default)]
pub struct Workspace {
    conv: Vec<f32>,
    gathered: Vec<f32>,
    product: Vec<f32>,
    normed: Vec<f32>,
    qkv: Vec<f32>,
    padded: Vec<f32>,
    attended: Vec<f32>,
    hidden: Vec<f32>,
}

/// Submanifold 3x3x3 convolution: `y[p] = b + sum_k W_k x[p + offset_k]`.
/// x: [N, C_in], weight `[27, C_in, C_out]` -> [N, C_out]
pub fn sparse_conv(x: &[f32], c_in: usize, weight: &[f32], bias: &[f32], neighbours: &NeighbourMap) -> Vec<f32> {
    let mut ws = Workspace::default();
    sparse_conv_into(x, c_in, weight, bias, neighbours, &mut ws);
    ws.conv
}

/// [`sparse_conv`] into `ws.conv`, with `ws.gathered` and `ws.product` as scratch.
fn sparse_conv_into(
    x: &[f32],
    c_in: usize,
    weight: &[f32],
    bias: &[f32],
    neighbours: &NeighbourMap,
    ws: &mut Workspace,
) {
    use rayon::prelude::*;
    let c_out = bias.len();
    let n = x.len() / c_in;
    let w = |k: usize| &weight[k * c_in * c_out..(k + 1) * c_in * c_out];
    linear_bias_into(x, w(CENTRE), bias, &mut ws.conv);
    let y = &mut ws.conv;
    let (gathered, product) = (&mut ws.gathered, &mut ws.product);
    for (k, pairs) in neighbours.offsets.iter().enumerate() {
        if k == CENTRE || pairs.input.is_empty() {
            continue;
        }
        gather_rows_into(x, c_in, &pairs.input, gathered);
        sized(product, pairs.input.len() * c_out);
        matmul_into(gathered, w(k), product, pairs.input.len(), c_in, c_out);
        // Within one offset every output row appears at most once, so rows can be added
        // in parallel without two tasks touching the same row.
        let ptr = SharedMut::new(y);
        product.par_chunks(c_out * 64).zip(pairs.output.par_chunks(64)).for_each(|(rows, outs)| {
            for (src, &o) in rows.chunks_exact(c_out).zip(outs) {
                assert!(o < n, "neighbour row {o} out of {n}");
                // SAFETY: o < n (checked), and output rows are unique within the offset,
                // so no other task writes row o while this one does.
                let dst = unsafe { std::slice::from_raw_parts_mut(ptr.get().add(o * c_out), c_out) };
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += s;
                }
            }
        });
    }
}
