//! The fused inference path of DINOv2 blocks (no gradient): the same block as
//! [`Block::forward`](super::block::Block::forward) on row-major f32 buffers, with the
//! dense layers through `gemm` (biases pre-filled, LayerScale folded into the output
//! projections, the residual accumulated in place), the AVX-512 attention kernel over
//! each image's tokens and row-parallel LayerNorm / exact GELU. LoRA updates are merged
//! into the base weight. Blocks with an adapter take the burn path. Tested against the
//! burn path (`tests/dinov2_fast.rs`). With [`FrozenPrecision::Bf16`] the four dense
//! layers run in bf16 (`magvlaq_kernels::bf16`).

use burn::tensor::Tensor;

use super::block::Block;
use crate::adapt::lora::Projection;
use crate::encoders::utonia::patches::PatchGroup;
use crate::encoders::FrozenPrecision;
use crate::error::Result;
use crate::kernels::dense::{
    dense_linear_from, dense_norm, gelu_inplace, silu_gate_into, tensor_values, DenseLinear, DenseNorm,
};
use crate::kernels::{patch_attention_into, Kernel};

/// A snapshot of one block's weights for the fused path.
#[derive(Debug, Clone)]
pub struct FastBlock {
    norm1: DenseNorm,
    qkv: DenseLinear,
    /// Output projection with `ls1` folded in.
    proj: DenseLinear,
    norm2: DenseNorm,
    fc1: DenseLinear,
    /// Second FFN layer with `ls2` folded in.
    fc2: DenseLinear,
    heads: usize,
    swiglu: bool,
}

/// The effective weight of a projection: `W + (alpha / r) A B` when it has LoRA.
fn dense(p: &Projection) -> Result<DenseLinear> {
    let weight: Tensor<2> = match &p.lora {
        Some(l) => p.base.weight.val() + l.a.val().matmul(l.b.val()) * l.scale,
        None => p.base.weight.val(),
    };
    dense_linear_from(weight, p.base.bias.as_ref().map(|b| b.val()))
}

impl FastBlock {
    /// The current weights of `block`, or None when it has an adapter (which the fused
    /// path does not implement). `eps`: the LayerNorm epsilon; `precision`: the dense
    /// layers' arithmetic.
    pub fn new(block: &Block, eps: f64, precision: FrozenPrecision) -> Result<Option<Self>> {
        if block.mlp_adapter.is_some() || block.conv_adapter.is_some() {
            return Ok(None);
        }
        let mut proj = dense(&block.attn.proj)?;
        proj.scale_outputs(&tensor_values(block.ls1.val())?);
        let mut fc2 = dense(&block.mlp.fc2)?;
        fc2.scale_outputs(&tensor_values(block.ls2.val())?);
        let (mut qkv, mut fc1) = (dense(&block.attn.qkv)?, dense(&block.mlp.fc1)?);
        for layer in [&mut qkv, &mut proj, &mut fc1, &mut fc2] {
            precision.apply(layer);
        }
        Ok(Some(Self {
            norm1: dense_norm(&block.norm1, eps)?,
            qkv,
            proj,
            norm2: dense_norm(&block.norm2, eps)?,
            fc1,
            fc2,
            heads: block.attn.heads,
            swiglu: block.mlp.swiglu,
        }))
    }

    /// x: [B, T, C] (row-major) updated in place; `ws` holds the intermediate buffers
    /// (reused from block to block, so large activations are not re-allocated).
    pub fn forward(&self, x: &mut [f32], batch: usize, tokens: usize, ws: &mut Workspace) {
        let c = self.qkv.d_in;
        self.norm1.forward_into(x, &mut ws.normed);
        self.qkv.forward_into(&ws.normed, &mut ws.qkv);
        let groups = [PatchGroup { len: tokens, count: batch }];
        patch_attention_into(Kernel::Auto, &ws.qkv, self.heads, c / self.heads, &groups, &mut ws.attended);
        self.proj.forward_add(&ws.attended, x);
        self.norm2.forward_into(x, &mut ws.normed);
        self.fc1.forward_into(&ws.normed, &mut ws.hidden);
        if self.swiglu {
            silu_gate_into(&ws.hidden, self.fc2.d_in, &mut ws.gated);
            self.fc2.forward_add(&ws.gated, x);
        } else {
            gelu_inplace(&mut ws.hidden);
            self.fc2.forward_add(&ws.hidden, x);
        }
    }
}

/// Intermediate buffers of [`FastBlock::forward`].
#[derive(Debug, Default)]
pub struct Workspace {
    normed: Vec<f32>,
    qkv: Vec<f32>,
    attended: Vec<f32>,
    hidden: Vec<f32>,
    gated: Vec<f32>,
}
