//! A DINOv2 block as one differentiable operation for training on the CPU (flex) backend:
//! the forward runs on the fused kernels and keeps its activations (LayerNorm statistics,
//! qkv, attention probabilities, pre-GELU values, ...); the backward computes the gradient
//! of the input and of all 14 parameters with `gemm` products and row-parallel kernels.
//! burn's autodiff graph sees a single node with 15 parents, so a training step no longer
//! pays for dozens of single-threaded elementwise nodes per block.
//!
//! Plain blocks only (MLP feed-forward with biases, no LoRA, no adapter); other blocks
//! take burn's composed operations. Tested against burn's own gradients of the same block
//! (`tests/dinov2_train_op.rs`) and by the finite-difference checks of `tests/adapt_cache.rs`.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{DispatchTensor, Flex, GradientCheckpointingStrategy};
use burn::tensor::Tensor;

use super::block::Block;
use crate::encoders::utonia::patches::PatchGroup;
use crate::kernels::add;
use crate::kernels::autodiff::{autodiff_flex, contiguous_f32, f32_slice, flex, flex_values, strategy, wrap, AdTensor};
use crate::kernels::dense::{add_scaled_cols, gelu, linear_bias, scale_cols};
use crate::kernels::grad::{
    attention_backward, attention_with_probs, col_sums, col_sums_prod, gelu_backward, layer_norm_backward,
    layer_norm_stats, matmul_nt, matmul_tn,
};

/// Input + 14 parameters.
const PARENTS: usize = 15;

/// Parameter order (after the input at index 0).
const N1G: usize = 1;
const N1B: usize = 2;
const QKV_W: usize = 3;
const QKV_B: usize = 4;
const PROJ_W: usize = 5;
const PROJ_B: usize = 6;
const LS1: usize = 7;
const N2G: usize = 8;
const N2B: usize = 9;
const FC1_W: usize = 10;
const FC1_B: usize = 11;
const FC2_W: usize = 12;
const FC2_B: usize = 13;
const LS2: usize = 14;

/// What the backward pass needs.
#[derive(Debug)]
struct Saved {
    /// The 15 inputs (shared handles, contiguous f32: no copy) and their shapes.
    inputs: Vec<(FlexTensor, Vec<usize>)>,
    xhat1: Vec<f32>,
    rstd1: Vec<f32>,
    /// norm1's output; empty when the block's input keeps no gradient (the backward then
    /// takes the `norm_qkv_grads` shortcut, which does not read it).
    h1: Vec<f32>,
    qkv: Vec<f32>,
    probs: Vec<f32>,
    attended: Vec<f32>,
    proj_raw: Vec<f32>,
    xhat2: Vec<f32>,
    rstd2: Vec<f32>,
    h2: Vec<f32>,
    u: Vec<f32>,
    gl: Vec<f32>,
    f: Vec<f32>,
    batch: usize,
    tokens: usize,
}

/// The backward step of the operation.
#[derive(Debug)]
struct FusedBlock {
    heads: usize,
}

/// The forward pass, keeping what the backward needs (norm1's output only when
/// `input_tracked`). Returns (output, saved).
fn forward(inputs: Vec<(FlexTensor, Vec<usize>)>, heads: usize, eps: f64, input_tracked: bool) -> (Vec<f32>, Saved) {
    let v = |i: usize| f32_slice(&inputs[i].0);
    let [batch, tokens, c] = [inputs[0].1[0], inputs[0].1[1], inputs[0].1[2]];
    let x = v(0);
    let (xhat1, rstd1, h1) = layer_norm_stats(x, v(N1G), v(N1B), eps);
    let qkv = linear_bias(&h1, v(QKV_W), v(QKV_B));
    let groups = [PatchGroup { len: tokens, count: batch }];
    let (attended, probs) = attention_with_probs(&qkv, heads, c / heads, &groups);
    let proj_raw = linear_bias(&attended, v(PROJ_W), v(PROJ_B));
    let x_mid = add_scaled_cols(x, &proj_raw, v(LS1));
    let (xhat2, rstd2, h2) = layer_norm_stats(&x_mid, v(N2G), v(N2B), eps);
    let u = linear_bias(&h2, v(FC1_W), v(FC1_B));
    let gl = gelu(&u);
    let f = linear_bias(&gl, v(FC2_W), v(FC2_B));
    let out = add_scaled_cols(&x_mid, &f, v(LS2));
    let h1 = if input_tracked { h1 } else { Vec::new() };
    let saved =
        Saved { inputs, xhat1, rstd1, h1, qkv, probs, attended, proj_raw, xhat2, rstd2, h2, u, gl, f, batch, tokens };
    (out, saved)
}

/// Gradients of the 15 inputs from the output gradient `dy` [B, T, C]. Without
/// `need_dx` (the block's input keeps no gradient: the first trainable block) the input
/// gradient is left empty, and norm1's gradients come from `xhat1^T dqkv` instead of the
/// `[rows, C]` gradient of its output, which saves one of the block's six large products.
fn backward(s: &Saved, dy: &[f32], heads: usize, need_dx: bool) -> Vec<Vec<f32>> {
    let v = |i: usize| f32_slice(&s.inputs[i].0);
    let c = s.inputs[0].1[2];
    let hidden = v(FC1_B).len();
    let rows = s.batch * s.tokens;
    // FFN branch: out = x_mid + ls2 * (gelu(h2 W1 + b1) W2 + b2). The LayerScale is
    // applied to the small results (columns of dW, db, and W2 for dgl) instead of
    // materialising dy * ls2.
    let d_ls2 = col_sums_prod(dy, &s.f, c);
    let mut d_fc2_w = matmul_tn(&s.gl, dy, rows, hidden, c);
    scale_cols(&mut d_fc2_w, v(LS2));
    let d_fc2_b = mul(&col_sums(dy, c), v(LS2));
    let dgl = matmul_nt(dy, &scaled_cols(v(FC2_W), v(LS2)), rows, c, hidden);
    let du = gelu_backward(&s.u, &dgl);
    drop(dgl);
    let d_fc1_w = matmul_tn(&s.h2, &du, rows, c, hidden);
    let d_fc1_b = col_sums(&du, hidden);
    let dh2 = matmul_nt(&du, v(FC1_W), rows, hidden, c);
    drop(du);
    let (dx_ln2, d_n2g, d_n2b) = layer_norm_backward(&dh2, &s.xhat2, &s.rstd2, v(N2G));
    let dxm = add(dy, &dx_ln2);
    // Attention branch: x_mid = x + ls1 * (attn(h1) Wp + bp).
    let d_ls1 = col_sums_prod(&dxm, &s.proj_raw, c);
    let mut d_proj_w = matmul_tn(&s.attended, &dxm, rows, c, c);
    scale_cols(&mut d_proj_w, v(LS1));
    let d_proj_b = mul(&col_sums(&dxm, c), v(LS1));
    let d_att = matmul_nt(&dxm, &scaled_cols(v(PROJ_W), v(LS1)), rows, c, c);
    let groups = [PatchGroup { len: s.tokens, count: s.batch }];
    let dqkv = attention_backward(&s.qkv, Some(&s.probs), &d_att, heads, c / heads, &groups);
    drop(d_att);
    let d_qkv_b = col_sums(&dqkv, 3 * c);
    let (dx, d_n1g, d_n1b, d_qkv_w) = if need_dx {
        assert!(!s.h1.is_empty() || rows * c == 0, "fused block: input gradient wanted but norm1 output not kept");
        let d_qkv_w = matmul_tn(&s.h1, &dqkv, rows, c, 3 * c);
        let dh1 = matmul_nt(&dqkv, v(QKV_W), rows, 3 * c, c);
        let (dx_ln1, d_n1g, d_n1b) = layer_norm_backward(&dh1, &s.xhat1, &s.rstd1, v(N1G));
        (add(&dxm, &dx_ln1), d_n1g, d_n1b, d_qkv_w)
    } else {
        let (d_n1g, d_n1b, d_qkv_w) = norm_qkv_grads(&s.xhat1, &dqkv, &d_qkv_b, v(N1G), v(N1B), v(QKV_W), rows);
        (Vec::new(), d_n1g, d_n1b, d_qkv_w)
    };
    vec![
        dx, d_n1g, d_n1b, d_qkv_w, d_qkv_b, d_proj_w, d_proj_b, d_ls1, d_n2g, d_n2b, d_fc1_w, d_fc1_b, d_fc2_w,
        d_fc2_b, d_ls2,
    ]
}

/// Gradients of norm1 (gamma, beta) and of the qkv weight from `G = xhat1^T dqkv`
/// `[C, 3C]` alone, for a block whose input needs no gradient. With h1 = xhat1 gamma +
/// beta, qkv = h1 W + b and s = colsum(dqkv):
/// `dW[j, k] = gamma_j G[j, k] + beta_j s_k`, `dgamma_j = sum_k W[j, k] G[j, k]`,
/// `dbeta_j = sum_k W[j, k] s_k` (the column sums of `dh1 = dqkv W^T` and of `dh1 xhat1`,
/// without forming dh1).
fn norm_qkv_grads(
    xhat1: &[f32],
    dqkv: &[f32],
    s: &[f32],
    gamma: &[f32],
    beta: &[f32],
    w: &[f32],
    rows: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (c, c3) = (gamma.len(), s.len());
    let mut g = matmul_tn(xhat1, dqkv, rows, c, c3);
    let (mut d_gamma, mut d_beta) = (vec![0f32; c], vec![0f32; c]);
    for (j, (g_row, w_row)) in g.chunks_exact_mut(c3).zip(w.chunks_exact(c3)).enumerate() {
        let (mut dg, mut db) = (0f32, 0f32);
        for ((gv, &wv), &sv) in g_row.iter_mut().zip(w_row).zip(s) {
            dg += wv * *gv;
            db += wv * sv;
            *gv = gamma[j] * *gv + beta[j] * sv;
        }
        d_gamma[j] = dg;
        d_beta[j] = db;
    }
    (d_gamma, d_beta, g)
}

/// `x * scale` row by row (scale [C]).
fn scaled_cols(x: &[f32], scale: &[f32]) -> Vec<f32> {
    let mut out = x.to_vec();
    scale_cols(&mut out, scale);
    out
}

/// `a * b` elementwise.
fn mul(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x * y).collect()
}

impl Backward<Flex, PARENTS> for FusedBlock {
    type State = Arc<Saved>;

    fn backward(self, ops: Ops<Self::State, PARENTS>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let Some(dy) = flex_values(dy) else {
            return;
        };
        let need_dx = ops.parents[0].is_some();
        let all = backward(&ops.state, &dy, self.heads, need_dx);
        for ((parent, grad), (_, shape)) in ops.parents.iter().zip(all).zip(&ops.state.inputs) {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, flex(grad, shape));
            }
        }
    }
}

fn run<C: CheckpointStrategy>(tensors: Vec<AdTensor>, heads: usize, eps: f64) -> Option<AdTensor> {
    let nodes: [_; PARENTS] = std::array::from_fn(|i| tensors[i].node());
    // The backward's parent 0 exists exactly when the input requires a gradient.
    let input_tracked = tensors[0].is_tracked();
    let inputs: Option<Vec<(FlexTensor, Vec<usize>)>> = tensors
        .iter()
        .map(|t| {
            let p = t.primitive().clone();
            let shape = p.layout().shape().to_vec();
            contiguous_f32(p).map(|p| (p, shape))
        })
        .collect();
    let inputs = inputs?;
    let shape = inputs[0].1.clone();
    Some(match (FusedBlock { heads }).prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (out, saved) = forward(inputs, heads, eps, input_tracked);
            prep.finish(Arc::new(saved), flex(out, &shape))
        }
        OpsKind::UnTracked(prep) => prep.finish(flex(forward(inputs, heads, eps, false).0, &shape)),
    })
}

/// The block as one differentiable operation, when it is a plain block on the flex
/// backend with autodiff; None otherwise (the caller runs the composed burn path).
/// x: [B, T, C] -> [B, T, C]
pub fn forward_fused(block: &Block, x: Tensor<3>, eps: f64) -> Option<Tensor<3>> {
    let plain = block.mlp_adapter.is_none()
        && block.conv_adapter.is_none()
        && !block.mlp.swiglu
        && [&block.attn.qkv, &block.attn.proj, &block.mlp.fc1, &block.mlp.fc2].iter().all(|p| p.lora.is_none());
    if !plain {
        return None;
    }
    let bias = |p: &crate::adapt::lora::Projection| p.base.bias.as_ref().map(|b| b.val().into_dispatch());
    let beta = |n: &burn::nn::LayerNorm| n.beta.as_ref().map(|b| b.val().into_dispatch());
    let dispatch: Vec<Option<DispatchTensor>> = vec![
        Some(x.into_dispatch()),
        Some(block.norm1.gamma.val().into_dispatch()),
        beta(&block.norm1),
        Some(block.attn.qkv.base.weight.val().into_dispatch()),
        bias(&block.attn.qkv),
        Some(block.attn.proj.base.weight.val().into_dispatch()),
        bias(&block.attn.proj),
        Some(block.ls1.val().into_dispatch()),
        Some(block.norm2.gamma.val().into_dispatch()),
        beta(&block.norm2),
        Some(block.mlp.fc1.base.weight.val().into_dispatch()),
        bias(&block.mlp.fc1),
        Some(block.mlp.fc2.base.weight.val().into_dispatch()),
        bias(&block.mlp.fc2),
        Some(block.ls2.val().into_dispatch()),
    ];
    let dispatch: Vec<DispatchTensor> = dispatch.into_iter().collect::<Option<_>>()?;
    let strategy = strategy(&dispatch)?;
    let tensors: Vec<AdTensor> = dispatch.into_iter().map(autodiff_flex).collect::<Option<_>>()?;
    let heads = block.attn.heads;
    let out = match strategy {
        GradientCheckpointingStrategy::Disabled => run::<NoCheckpointing>(tensors, heads, eps)?,
        GradientCheckpointingStrategy::Balanced => run::<BalancedCheckpointing>(tensors, heads, eps)?,
    };
    Some(wrap(out, strategy))
}
