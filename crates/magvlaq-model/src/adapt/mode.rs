//! Adaptation modes: which parameters of a pretrained DINOv2 train.

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::adapters::{AdapterConfig, AdapterKind, MlpAdapter, MultiConvAdapter};
use super::lora::LoraConfig;
use crate::encoders::dinov2::Dinov2;
use crate::error::{ModelError, Result};
use crate::init::SeededRng;

/// Trainable blocks of the paper's default setting.
pub const DEFAULT_TRAINABLE_BLOCKS: usize = 2;

/// How the encoder is adapted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum AdaptMode {
    /// Nothing trains.
    Frozen,
    /// The last k blocks and the final norm train (default k = 2).
    LastK(usize),
    /// LoRA on qkv, proj, fc1 and fc2 of the chosen blocks; the backbone is frozen.
    Lora(LoraConfig),
    /// A bottleneck adapter after each chosen block; the backbone is frozen.
    Adapter(AdapterConfig),
}

impl Default for AdaptMode {
    fn default() -> Self {
        AdaptMode::LastK(DEFAULT_TRAINABLE_BLOCKS)
    }
}

fn chosen(blocks: &[usize], depth: usize) -> Result<Vec<usize>> {
    if blocks.iter().any(|&b| b >= depth) {
        return Err(ModelError::Config(format!("blocks {blocks:?} out of range 0..{depth}")));
    }
    Ok(if blocks.is_empty() { (0..depth).collect() } else { blocks.to_vec() })
}

impl AdaptMode {
    /// Index of the first block with trainable parameters (depth when none): blocks
    /// before it form the frozen prefix that can be cached.
    pub fn first_trainable_block(&self, depth: usize) -> usize {
        match self {
            AdaptMode::Frozen => depth,
            AdaptMode::LastK(k) => depth.saturating_sub(*k),
            AdaptMode::Lora(c) if c.blocks.is_empty() => 0,
            AdaptMode::Lora(c) => c.blocks.iter().copied().min().unwrap_or(depth),
            AdaptMode::Adapter(c) if c.blocks.is_empty() => 0,
            AdaptMode::Adapter(c) => c.blocks.iter().copied().min().unwrap_or(depth),
        }
    }

    /// Whether the final LayerNorm trains (only in [`AdaptMode::LastK`] with k > 0).
    pub fn norm_trainable(&self) -> bool {
        matches!(self, AdaptMode::LastK(k) if *k > 0)
    }

    /// Freezes `model` and adds/unfreezes what this mode trains. New LoRA and adapter
    /// parameters are drawn from `seed` and created on `device` (use an autodiff device
    /// for training).
    pub fn apply(&self, model: Dinov2, seed: u64, device: &Device) -> Result<Dinov2> {
        let mut model = model.no_grad();
        let mut rng = SeededRng::new(seed);
        let rng = &mut rng;
        let depth = model.blocks.len();
        match self {
            AdaptMode::Frozen => {}
            AdaptMode::LastK(k) => {
                if *k > depth {
                    return Err(ModelError::Config(format!("last {k} of {depth} blocks")));
                }
                let blocks = std::mem::take(&mut model.blocks);
                model.blocks = blocks
                    .into_iter()
                    .enumerate()
                    .map(|(i, b)| if i >= depth - k { b.set_require_grad(true) } else { b })
                    .collect();
                if *k > 0 {
                    model.norm = model.norm.set_require_grad(true);
                }
            }
            AdaptMode::Lora(config) => {
                for i in chosen(&config.blocks, depth)? {
                    let block = &mut model.blocks[i];
                    let attn = &mut block.attn;
                    attn.qkv = attn.qkv.clone().with_lora(config, rng, device);
                    attn.proj = attn.proj.clone().with_lora(config, rng, device);
                    block.mlp.fc1 = block.mlp.fc1.clone().with_lora(config, rng, device);
                    block.mlp.fc2 = block.mlp.fc2.clone().with_lora(config, rng, device);
                }
            }
            AdaptMode::Adapter(config) => {
                let dim = model.config.dim;
                for i in chosen(&config.blocks, depth)? {
                    let block = &mut model.blocks[i];
                    match config.kind {
                        AdapterKind::Mlp => {
                            block.mlp_adapter = Some(MlpAdapter::new(dim, config.bottleneck, rng, device))
                        }
                        AdapterKind::MultiConv => {
                            block.conv_adapter = Some(MultiConvAdapter::new(dim, config.bottleneck, rng, device))
                        }
                    }
                }
            }
        }
        Ok(model)
    }
}
