//! Utonia (Point Transformer V3, mode 3, encoder only) presets and configuration
//! (REFERENCE section 4).

use serde::{Deserialize, Serialize};

use super::patches::PatchRule;
use super::serialize::Curve;
use crate::error::{ModelError, Result};

/// Input channels: scaled xyz, RGB, normal.
pub const IN_CHANNELS: usize = 9;
/// LayerNorm epsilon (PyTorch's default, used everywhere in Utonia).
pub const LAYER_NORM_EPS: f64 = 1e-5;
/// MLP hidden width as a multiple of the stage width.
pub const MLP_RATIO: usize = 4;
/// Base of the 3D RoPE frequencies.
pub const ROPE_BASE: f64 = 10.0;
/// Grid pooling stride between stages.
pub const POOL_STRIDE: i32 = 2;
/// Head dimension of every released stage (54/3 = 108/6 = ... = 576/32 = 18).
pub const HEAD_DIM: usize = 18;
/// RoPE splits a head into 3 axes, each rotated in two halves: the head dimension must be
/// a multiple of this.
pub const ROPE_HEAD_MULTIPLE: usize = 6;
/// The stages MAG-VLAQ reads features from.
pub const MAGVLAQ_OUT_STAGES: [usize; 3] = [0, 2, 4];

/// How the serialisation curves are assigned to the blocks of each stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", tag = "mode")]
pub enum CurveOrder {
    /// Block `i` of every stage uses `orders[i % orders.len()]` (deterministic).
    #[default]
    Fixed,
    /// Each stage permutes `orders` first, as the official code does (also at eval), with a
    /// permutation drawn from `seed` and the stage index.
    Shuffled {
        /// Seed of the per-stage permutations.
        seed: u64,
    },
}

/// Named presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UtoniaPreset {
    /// The released `utonia.pth` architecture (137,253,816 state-dict values), patch 1024.
    Base,
    /// `utonia-base` with MAG-VLAQ's patch sizes (256, 256, 512, 512, 1024).
    BaseMagVlaq,
    /// A small five-stage model for the demo: channels (18, 36, 54, 72, 108),
    /// depths (1, 1, 1, 2, 1), head dim 18.
    Small,
    /// A tiny three-stage model for tests (and tools/utonia_reference.py): channels
    /// (18, 18, 36), depths (4, 1, 1), patch (64, 32, 16).
    Tiny,
}

/// The architecture of one Utonia encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UtoniaConfig {
    /// Input feature channels (9).
    pub in_channels: usize,
    /// Width of each stage.
    pub channels: Vec<usize>,
    /// Blocks of each stage.
    pub depths: Vec<usize>,
    /// Attention heads of each stage.
    pub heads: Vec<usize>,
    /// Maximum patch size of each stage.
    pub patch_size: Vec<usize>,
    /// MLP hidden width / stage width.
    pub mlp_ratio: usize,
    /// qkv projection with bias.
    pub qkv_bias: bool,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// RoPE frequency base.
    pub rope_base: f64,
    /// Grid pooling stride.
    pub pool_stride: i32,
    /// The serialisation curves, block `i` using entry `i % len`.
    pub orders: Vec<Curve>,
    /// Fixed or shuffled curve assignment.
    pub curve_order: CurveOrder,
    /// How patch sizes follow the clouds of a batch.
    pub patch_rule: PatchRule,
    /// The state dict carries `embedding.mask_token` (unused at inference).
    pub mask_token: bool,
}

fn all_curves() -> Vec<Curve> {
    vec![Curve::Z, Curve::ZTrans, Curve::Hilbert, Curve::HilbertTrans]
}

impl UtoniaConfig {
    /// A preset.
    pub fn preset(preset: UtoniaPreset) -> Self {
        const BASE_PATCH: usize = 1024;
        match preset {
            UtoniaPreset::Base => Self::custom(&[54, 108, 216, 432, 576], &[3, 3, 3, 12, 3], &[BASE_PATCH; 5]),
            UtoniaPreset::BaseMagVlaq => {
                Self::custom(&[54, 108, 216, 432, 576], &[3, 3, 3, 12, 3], &[256, 256, 512, 512, 1024])
            }
            UtoniaPreset::Small => Self::custom(&[18, 36, 54, 72, 108], &[1, 1, 1, 2, 1], &[256, 256, 256, 256, 256]),
            UtoniaPreset::Tiny => Self::custom(&[18, 18, 36], &[4, 1, 1], &[64, 32, 16]),
        }
    }

    /// A custom architecture with head dim 18 (`heads = channels / 18`) and the released
    /// defaults for everything else; call [`validate`](Self::validate) before use.
    pub fn custom(channels: &[usize], depths: &[usize], patch_size: &[usize]) -> Self {
        Self {
            in_channels: IN_CHANNELS,
            channels: channels.to_vec(),
            depths: depths.to_vec(),
            heads: channels.iter().map(|c| (c / HEAD_DIM).max(1)).collect(),
            patch_size: patch_size.to_vec(),
            mlp_ratio: MLP_RATIO,
            qkv_bias: true,
            layer_norm_eps: LAYER_NORM_EPS,
            rope_base: ROPE_BASE,
            pool_stride: POOL_STRIDE,
            orders: all_curves(),
            curve_order: CurveOrder::Fixed,
            patch_rule: PatchRule::default(),
            mask_token: true,
        }
    }

    /// Number of stages.
    pub fn stages(&self) -> usize {
        self.channels.len()
    }

    /// Head dimension of stage `s`.
    pub fn head_dim(&self, s: usize) -> usize {
        self.channels[s] / self.heads[s]
    }

    /// Checks lengths, head divisibility and the RoPE head-dim rule.
    pub fn validate(&self) -> Result<()> {
        let n = self.channels.len();
        if n == 0 {
            return Err(ModelError::Config("utonia needs at least one stage".into()));
        }
        for (name, len) in
            [("depths", self.depths.len()), ("heads", self.heads.len()), ("patch_size", self.patch_size.len())]
        {
            if len != n {
                return Err(ModelError::Config(format!("utonia {name} has {len} entries for {n} stages")));
            }
        }
        if self.orders.is_empty() {
            return Err(ModelError::Config("utonia needs at least one serialisation curve".into()));
        }
        if self.pool_stride < 1 {
            return Err(ModelError::Config(format!("pool stride {} must be >= 1", self.pool_stride)));
        }
        for s in 0..n {
            let (c, h) = (self.channels[s], self.heads[s]);
            if h == 0 || c % h != 0 {
                return Err(ModelError::Config(format!("stage {s}: {c} channels not divisible by {h} heads")));
            }
            if (c / h) % ROPE_HEAD_MULTIPLE != 0 {
                return Err(ModelError::Config(format!(
                    "stage {s}: head dim {} must be a multiple of {ROPE_HEAD_MULTIPLE} for the 3D RoPE",
                    c / h
                )));
            }
            if self.patch_size[s] == 0 {
                return Err(ModelError::Config(format!("stage {s}: patch size 0")));
            }
        }
        Ok(())
    }

    /// The RoPE inverse frequencies of a head dim: `base^(-2j / (head_dim / 3))`,
    /// j = 0..head_dim/6 (for 18: `[1, 10^(-1/3), 10^(-2/3)]`).
    pub fn rope_inv_freq(&self, head_dim: usize) -> Vec<f32> {
        let chunk = head_dim / 3;
        (0..chunk / 2).map(|j| (1.0 / self.rope_base.powf((2 * j) as f64 / chunk as f64)) as f32).collect()
    }
}
