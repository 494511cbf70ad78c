//! One DINOv2 transformer block: pre-norm attention and feed-forward, each scaled by a
//! LayerScale vector, plus the optional adapter of the ablation.

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::tensor::activation::{gelu, silu};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor};

use super::config::{Dinov2Config, FfnKind};
use super::TokenGrid;
use crate::adapt::adapters::{MlpAdapter, MultiConvAdapter};
use crate::adapt::lora::Projection;
use crate::init::SeededRng;

/// Multi-head self-attention with a fused qkv projection.
#[derive(Module, Debug)]
pub struct Attention {
    /// `[C, 3C]`: query, key, value stacked along the output axis.
    pub qkv: Projection,
    /// `[C, C]` output projection.
    pub proj: Projection,
    /// Number of heads.
    pub heads: usize,
}

impl Attention {
    /// x: [B, T, C] -> [B, T, C]
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, c] = x.dims();
        let d = c / self.heads;
        // [B, T, 3C] -> [B, T, 3, H, d] -> [3, B, H, T, d]
        let qkv = self.qkv.forward(x).reshape([b, t, 3, self.heads, d]).permute([2, 0, 3, 1, 4]);
        let q = qkv.clone().narrow(0, 0, 1).reshape([b, self.heads, t, d]);
        let k = qkv.clone().narrow(0, 1, 1).reshape([b, self.heads, t, d]);
        let v = qkv.narrow(0, 2, 1).reshape([b, self.heads, t, d]);
        let out = attention(q, k, v, None, None, AttentionModuleOptions::default());
        // [B, H, T, d] -> [B, T, C]
        self.proj.forward(out.swap_dims(1, 2).reshape([b, t, c]))
    }
}

/// Feed-forward: `fc1 -> GELU -> fc2` (Mlp) or `w12 -> silu(x1) * x2 -> w3` (SwiGLU), with
/// `fc1`/`w12` stored in `fc1` and `fc2`/`w3` in `fc2`.
#[derive(Module, Debug)]
pub struct FeedForward {
    /// `[C, hidden]` (Mlp) or `[C, 2 * hidden]` (SwiGLU).
    pub fc1: Projection,
    /// `[hidden, C]`.
    pub fc2: Projection,
    /// true for SwiGLU.
    pub swiglu: bool,
}

impl FeedForward {
    /// x: [B, T, C] -> [B, T, C]
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.fc1.forward(x);
        let h = if self.swiglu {
            let [_, _, two_hidden] = h.dims();
            let half = two_hidden / 2;
            let x1 = h.clone().narrow(2, 0, half);
            let x2 = h.narrow(2, half, half);
            silu(x1) * x2
        } else {
            gelu(h)
        };
        self.fc2.forward(h)
    }
}

/// One block: x += ls1 * attn(norm1(x)); x += ls2 * ffn(norm2(x)); then the adapter.
#[derive(Module, Debug)]
pub struct Block {
    /// Pre-attention norm.
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn: Attention,
    /// LayerScale after attention, `[C]`.
    pub ls1: Param<Tensor<1>>,
    /// Pre-FFN norm.
    pub norm2: LayerNorm,
    /// Feed-forward.
    pub mlp: FeedForward,
    /// LayerScale after the feed-forward, `[C]`.
    pub ls2: Param<Tensor<1>>,
    /// Optional MLP adapter after the block.
    pub mlp_adapter: Option<MlpAdapter>,
    /// Optional MultiConv adapter after the block.
    pub conv_adapter: Option<MultiConvAdapter>,
}

impl Block {
    /// A randomly initialised block (LayerScale 1, the reference's init before loading).
    pub fn new(config: &Dinov2Config, rng: &mut SeededRng, device: &Device) -> Self {
        let c = config.dim;
        let norm = || LayerNormConfig::new(c).with_epsilon(config.layer_norm_eps).init(device);
        let fc1_out = match config.ffn {
            FfnKind::Mlp => config.ffn_hidden,
            FfnKind::SwiGlu => 2 * config.ffn_hidden,
        };
        Self {
            norm1: norm(),
            attn: Attention {
                qkv: Projection::new(c, 3 * c, rng, device),
                proj: Projection::new(c, c, rng, device),
                heads: config.heads,
            },
            ls1: Param::from_tensor(Tensor::ones([c], device)),
            norm2: norm(),
            mlp: FeedForward {
                fc1: Projection::new(c, fc1_out, rng, device),
                fc2: Projection::new(config.ffn_hidden, c, rng, device),
                swiglu: config.ffn == FfnKind::SwiGlu,
            },
            ls2: Param::from_tensor(Tensor::ones([c], device)),
            mlp_adapter: None,
            conv_adapter: None,
        }
    }

    /// x: [B, T, C] with T = grid.prefix + grid.h * grid.w -> [B, T, C]
    pub fn forward(&self, x: Tensor<3>, grid: TokenGrid) -> Tensor<3> {
        let ls1 = self.ls1.val().unsqueeze::<3>();
        let ls2 = self.ls2.val().unsqueeze::<3>();
        let x = x.clone() + self.attn.forward(self.norm1.forward(x)) * ls1;
        let mut x = x.clone() + self.mlp.forward(self.norm2.forward(x)) * ls2;
        if let Some(adapter) = &self.mlp_adapter {
            x = adapter.forward(x);
        }
        if let Some(adapter) = &self.conv_adapter {
            x = adapter.forward(x, grid);
        }
        x
    }
}
