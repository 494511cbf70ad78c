//! BoQ, Bag-of-Queries (the ablation baseline, REFERENCE 2.4):
//! x = LN(P(tokens)); 2 blocks of { x = TransformerEncoderLayer(d, heads d/64, ff 4d)(x);
//! q = LN(Q + SelfAttn(Q)); out_i = LN(CrossAttn(q, x, x)) } with learned Q [n_q, d];
//! descriptor = L2(flatten(Linear over the concatenated query outputs' query axis)).
//!
//! One choice differs from BoQ's image version: P is a per-token Linear instead of a
//! 3x3 convolution over the feature map, because MAG-VLAQ's ground tokens include LiDAR
//! points, which lie on no grid. Padding tokens are masked in every attention; the
//! encoders' self-attention runs on the packed real tokens (`boq_encoder`), so its memory
//! no longer grows with B x N^2.

use burn::module::{Module, Param};
use burn::nn::activation::ActivationConfig;
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::boq_encoder::{encoder_layer, Packing};
use crate::error::{ModelError, Result};
use crate::init::{linear, linear_with, tensor, SeededRng};
use crate::ops::l2_normalize;

/// Head width of BoQ's attention (heads = d / 64).
pub const BOQ_HEAD_DIM: usize = 64;
/// LayerNorm epsilon (PyTorch default).
const BOQ_LN_EPS: f64 = 1e-5;

/// BoQ hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoqConfig {
    pub token_dim: usize,
    /// Working width d.
    pub dim: usize,
    pub n_queries: usize,
    pub n_blocks: usize,
    /// Output rows: descriptor = dim * row_dim.
    pub row_dim: usize,
}

impl Default for BoqConfig {
    fn default() -> Self {
        // d = 256, 64 queries, 2 blocks, 2 rows -> 512-d descriptors.
        Self { token_dim: 256, dim: 256, n_queries: 64, n_blocks: 2, row_dim: 2 }
    }
}

/// One BoQ block.
#[derive(Module, Debug)]
pub struct BoqBlock {
    pub encoder: TransformerEncoder,
    /// `[1, n_q, d]`.
    pub queries: Param<Tensor<3>>,
    pub self_attn: MultiHeadAttention,
    pub norm_q: LayerNorm,
    pub cross_attn: MultiHeadAttention,
    pub norm_out: LayerNorm,
}

/// Seeded weights for `m` as PyTorch's `nn.MultiheadAttention` initialises them (the
/// official BoQ is PyTorch): the packed in-projection `[3d, d]` Xavier-uniform, the output
/// projection with the Linear default, every bias zero. (burn's own init draws from the
/// device's unseeded generator: the same seed would not give the same model.)
fn seed_mha(m: &mut MultiHeadAttention, d: usize, rng: &mut SeededRng, device: &Device) {
    let in_bound = (6.0 / (d + 3 * d) as f64).sqrt();
    m.query = linear_with(d, d, in_bound, None, rng, device);
    m.key = linear_with(d, d, in_bound, None, rng, device);
    m.value = linear_with(d, d, in_bound, None, rng, device);
    m.output = linear_with(d, d, 1.0 / (d as f64).sqrt(), None, rng, device);
}

/// The BoQ aggregator.
#[derive(Module, Debug)]
pub struct Boq {
    pub proj: Linear,
    pub norm_input: LayerNorm,
    pub blocks: Vec<BoqBlock>,
    /// `[n_blocks * n_q, row_dim]`.
    pub fc: Linear,
}

impl Boq {
    pub fn new(cfg: &BoqConfig, seed: u64, device: &Device) -> Result<Self> {
        if cfg.dim == 0
            || !cfg.dim.is_multiple_of(BOQ_HEAD_DIM)
            || cfg.n_queries == 0
            || cfg.n_blocks == 0
            || cfg.row_dim == 0
        {
            return Err(ModelError::Config(format!(
                "BoQ needs d a positive multiple of {BOQ_HEAD_DIM} and positive sizes: {cfg:?}"
            )));
        }
        let heads = cfg.dim / BOQ_HEAD_DIM;
        let mut rng = SeededRng::new(seed);
        let norm = || LayerNormConfig::new(cfg.dim).with_epsilon(BOQ_LN_EPS).init(device);
        let mut blocks = Vec::with_capacity(cfg.n_blocks);
        for _ in 0..cfg.n_blocks {
            let q: Vec<f64> = (0..cfg.n_queries * cfg.dim).map(|_| rng.normal()).collect();
            let mut encoder = TransformerEncoderConfig::new(cfg.dim, 4 * cfg.dim, heads, 1)
                .with_dropout(0.0)
                .with_norm_first(false)
                .with_activation(ActivationConfig::Relu)
                .init(device);
            for layer in &mut encoder.layers {
                seed_mha(&mut layer.mha, cfg.dim, &mut rng, device);
                layer.pwff.linear_inner = linear(cfg.dim, 4 * cfg.dim, &mut rng, device);
                layer.pwff.linear_outer = linear(4 * cfg.dim, cfg.dim, &mut rng, device);
            }
            let mut self_attn = MultiHeadAttentionConfig::new(cfg.dim, heads).with_dropout(0.0).init(device);
            seed_mha(&mut self_attn, cfg.dim, &mut rng, device);
            let mut cross_attn = MultiHeadAttentionConfig::new(cfg.dim, heads).with_dropout(0.0).init(device);
            seed_mha(&mut cross_attn, cfg.dim, &mut rng, device);
            blocks.push(BoqBlock {
                encoder,
                queries: Param::from_tensor(tensor(q, [1, cfg.n_queries, cfg.dim], device)),
                self_attn,
                norm_q: norm(),
                cross_attn,
                norm_out: norm(),
            });
        }
        Ok(Self {
            proj: linear(cfg.token_dim, cfg.dim, &mut rng, device),
            norm_input: norm(),
            blocks,
            fc: linear(cfg.n_blocks * cfg.n_queries, cfg.row_dim, &mut rng, device),
        })
    }

    /// tokens: [B, N, C], mask: [B, N] (1 real, 0 padding) -> [B, d * row_dim], L2-normalised
    pub fn forward(&self, tokens: Tensor<3>, mask: Option<Tensor<2>>) -> Result<Tensor<2>> {
        let [b, n, _] = tokens.dims();
        let packing = Packing::new(b, n, mask.as_ref(), &tokens.device())?;
        let pad = mask.map(|m| m.lower_elem(0.5));
        // The encoders run on the packed real tokens; the cross-attention reads them back
        // in the padded layout, padding masked.
        let mut x = packing.pack(self.norm_input.forward(self.proj.forward(tokens)));
        let mut outs = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            for layer in &blk.encoder.layers {
                x = encoder_layer(layer, x, &packing);
            }
            let keys = packing.unpack(x.clone());
            let [_, nq, d] = blk.queries.val().dims();
            let q = blk.queries.val().expand([b, nq, d]);
            let sa = blk.self_attn.forward(MhaInput::new(q.clone(), q.clone(), q.clone())).context;
            let q = blk.norm_q.forward(q + sa);
            let mut cross = MhaInput::new(q, keys.clone(), keys);
            if let Some(p) = &pad {
                cross = cross.mask_pad(p.clone());
            }
            outs.push(blk.norm_out.forward(blk.cross_attn.forward(cross).context));
        }
        // [B, L*Q, d] -> Linear over the query axis -> [B, d, row] -> flatten.
        let out = Tensor::cat(outs, 1).swap_dims(1, 2);
        let out = self.fc.forward(out);
        let [_, d, r] = out.dims();
        Ok(l2_normalize(out.reshape([b, d * r])))
    }
}
