//! One pre-norm Utonia block: conditional positional encoding
//! (`x += LN(Linear(SubMConv3d(x)))`), `x += Attn(LN1(x))`, `x += MLP(LN2(x))`.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};

use super::attention::SerializedAttention;
use super::config::UtoniaConfig;
use super::drop_path::{mask, Branch, DropPathDraw};
use super::geometry::StageGeometry;
use super::sparse_conv::SubMConv3d;
use crate::init::{linear, SeededRng};

/// Conditional positional encoding: state-dict `cpe.0` (conv), `cpe.1` (linear), `cpe.2`
/// (norm).
#[derive(Module, Debug)]
pub struct Cpe {
    /// Submanifold 3x3x3 convolution.
    pub conv: SubMConv3d,
    /// Linear C -> C.
    pub linear: Linear,
    /// LayerNorm.
    pub norm: LayerNorm,
}

/// `fc1 -> exact GELU -> fc2`, hidden `ratio * C`.
#[derive(Module, Debug)]
pub struct Mlp {
    /// `[C, hidden]`.
    pub fc1: Linear,
    /// `[hidden, C]`.
    pub fc2: Linear,
}

/// One block.
#[derive(Module, Debug)]
pub struct Block {
    /// Conditional positional encoding.
    pub cpe: Cpe,
    /// Pre-attention norm.
    pub norm1: LayerNorm,
    /// Patch attention.
    pub attn: SerializedAttention,
    /// Pre-MLP norm.
    pub norm2: LayerNorm,
    /// Feed-forward.
    pub mlp: Mlp,
    /// Order slot (the curve is `stage.curves[order_index]`).
    pub order_index: usize,
}

impl Block {
    /// Block `index` of stage `stage`, randomly initialised.
    pub fn new(config: &UtoniaConfig, stage: usize, index: usize, rng: &mut SeededRng, device: &Device) -> Self {
        let c = config.channels[stage];
        let norm = || LayerNormConfig::new(c).with_epsilon(config.layer_norm_eps).init(device);
        let hidden = c * config.mlp_ratio;
        let inv_freq = config.rope_inv_freq(config.head_dim(stage));
        Self {
            cpe: Cpe { conv: SubMConv3d::new(c, c, rng, device), linear: linear(c, c, rng, device), norm: norm() },
            norm1: norm(),
            attn: SerializedAttention::new(c, config.heads[stage], config.qkv_bias, inv_freq, rng, device),
            norm2: norm(),
            mlp: Mlp { fc1: linear(c, hidden, rng, device), fc2: linear(hidden, c, rng, device) },
            order_index: index % config.orders.len(),
        }
    }

    /// x: [N, C] -> [N, C] on the voxels of `geo`.
    pub fn forward(&self, x: Tensor<2>, geo: &StageGeometry) -> Tensor<2> {
        self.forward_dropping(x, geo, None)
    }

    /// As [`forward`](Self::forward), in a training forward with stochastic depth:
    /// `drop` = (the draw, this block's index over all stages, its rate) drops points of
    /// the attention and MLP branches (not of the positional encoding, as the official
    /// block). x: [N, C] -> [N, C]
    pub fn forward_dropping(
        &self,
        x: Tensor<2>,
        geo: &StageGeometry,
        drop: Option<(DropPathDraw, usize, f32)>,
    ) -> Tensor<2> {
        let branch = |h: Tensor<2>, which: Branch| match drop {
            Some((draw, index, rate)) if rate > 0.0 => {
                let n = h.dims()[0];
                let device = h.device();
                h * mask(draw, index, which, rate, n, &device)
            }
            _ => h,
        };
        let cpe = self.cpe.conv.forward(x.clone(), &geo.offset_tensors);
        let x = x + self.cpe.norm.forward(self.cpe.linear.forward(cpe));
        let slot = self.order_index % geo.layout_tensors.len();
        let a = self.attn.forward(self.norm1.forward(x.clone()), &geo.coord_tensor, &geo.layout_tensors[slot]);
        let x = x + branch(a, Branch::Attention);
        let h = self.mlp.fc2.forward(gelu(self.mlp.fc1.forward(self.norm2.forward(x.clone()))));
        x + branch(h, Branch::Mlp)
    }
}
