//! Small tensor functions shared by the aggregators and the fusion.

use burn::tensor::activation::softmax;
use burn::tensor::Tensor;

/// Denominator floor of `F.normalize` (PyTorch's default eps).
pub const L2_EPS: f64 = 1e-12;
/// Score given to masked tokens before a softmax (finite, so an all-masked row stays
/// finite instead of NaN).
pub const MASKED_SCORE: f64 = -1e30;

/// `x / max(||x||_2, 1e-12)` along the last axis, as `F.normalize(x, p=2, dim=-1)`.
/// x: [..., C] -> [..., C]
pub fn l2_normalize<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let norm = x.clone().powf_scalar(2.0).sum_dim(D - 1).sqrt().clamp_min(L2_EPS);
    x / norm
}

/// LayerNorm without affine parameters over the last axis.
/// x: [..., C] -> [..., C]
pub fn layer_norm_plain<const D: usize>(x: Tensor<D>, eps: f64) -> Tensor<D> {
    let mean = x.clone().mean_dim(D - 1);
    let centred = x - mean;
    let var = centred.clone().powf_scalar(2.0).mean_dim(D - 1);
    centred / (var + eps).sqrt()
}

/// Softmax over the token axis 1 of `scores` [B, N, S], with tokens where `mask` [B, N] is
/// 0 excluded. mask: 1.0 for real tokens, 0.0 for padding.
pub fn masked_softmax_tokens(scores: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<3> {
    let scores = match mask {
        Some(m) => {
            let [b, n, s] = scores.dims();
            let pad = m.lower_elem(0.5).unsqueeze_dim::<3>(2).expand([b, n, s]);
            scores.mask_fill(pad, MASKED_SCORE)
        }
        None => scores,
    };
    softmax(scores, 1)
}

/// Mean over the token axis of x [B, N, C] counting only tokens with mask 1.
/// -> [B, C]
pub fn masked_mean_tokens(x: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<2> {
    match mask {
        None => x.mean_dim(1).squeeze_dim(1),
        Some(m) => {
            let w = m.unsqueeze_dim::<3>(2);
            let count = w.clone().sum_dim(1).clamp_min(1.0);
            (x * w).sum_dim(1).div(count).squeeze_dim(1)
        }
    }
}
