//! BoQ, Bag-of-Queries (the ablation baseline, REFERENCE 2.4):
//! x = LN(P(tokens)); 2 blocks of { x = TransformerEncoderLayer(d, heads d/64, ff 4d)(x);
//! q = LN(Q + SelfAttn(Q)); out_i = LN(CrossAttn(q, x, x)) } with learned Q [n_q, d];
//! descriptor = L2(flatten(Linear over the concatenated query outputs' query axis)).
//!
//! One choice differs from BoQ's image version: P is a per-token Linear instead of a
//! 3x3 convolution over the feature map, because MAG-VLAQ's ground tokens include LiDAR
//! points, which lie on no grid. Padding tokens are masked in every attention.

use burn::module::{Module, Param};
use burn::nn::activation::ActivationConfig;
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::init::{linear, tensor, SeededRng};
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
        let mha = || MultiHeadAttentionConfig::new(cfg.dim, heads).with_dropout(0.0).init(device);
        let blocks = (0..cfg.n_blocks)
            .map(|_| {
                let q: Vec<f64> = (0..cfg.n_queries * cfg.dim).map(|_| rng.normal()).collect();
                BoqBlock {
                    encoder: TransformerEncoderConfig::new(cfg.dim, 4 * cfg.dim, heads, 1)
                        .with_dropout(0.0)
                        .with_norm_first(false)
                        .with_activation(ActivationConfig::Relu)
                        .init(device),
                    queries: Param::from_tensor(tensor(q, [1, cfg.n_queries, cfg.dim], device)),
                    self_attn: mha(),
                    norm_q: norm(),
                    cross_attn: mha(),
                    norm_out: norm(),
                }
            })
            .collect();
        Ok(Self {
            proj: linear(cfg.token_dim, cfg.dim, &mut rng, device),
            norm_input: norm(),
            blocks,
            fc: linear(cfg.n_blocks * cfg.n_queries, cfg.row_dim, &mut rng, device),
        })
    }

    /// tokens: [B, N, C], mask: [B, N] (1 real, 0 padding) -> [B, d * row_dim], L2-normalised
    pub fn forward(&self, tokens: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<2> {
        let [b, _, _] = tokens.dims();
        let pad = mask.map(|m| m.lower_elem(0.5));
        let mut x = self.norm_input.forward(self.proj.forward(tokens));
        let mut outs = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            let mut input = TransformerEncoderInput::new(x);
            if let Some(p) = &pad {
                input = input.mask_pad(p.clone());
            }
            x = blk.encoder.forward(input);
            let [_, nq, d] = blk.queries.val().dims();
            let q = blk.queries.val().expand([b, nq, d]);
            let sa = blk.self_attn.forward(MhaInput::new(q.clone(), q.clone(), q.clone())).context;
            let q = blk.norm_q.forward(q + sa);
            let mut cross = MhaInput::new(q, x.clone(), x.clone());
            if let Some(p) = &pad {
                cross = cross.mask_pad(p.clone());
            }
            outs.push(blk.norm_out.forward(blk.cross_attn.forward(cross).context));
        }
        // [B, L*Q, d] -> Linear over the query axis -> [B, d, row] -> flatten.
        let out = Tensor::cat(outs, 1).swap_dims(1, 2);
        let out = self.fc.forward(out);
        let [_, d, r] = out.dims();
        l2_normalize(out.reshape([b, d * r]))
    }
}
