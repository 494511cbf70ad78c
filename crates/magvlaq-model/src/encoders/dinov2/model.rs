//! The DINOv2 vision transformer.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::tensor::{Device, Tensor, TensorData};

use super::block::Block;
use super::config::{Dinov2Config, FinalNorm};
use super::embed::Embeddings;
use super::fast::{FastBlock, Workspace};
use super::train_op;
use super::TokenGrid;
use crate::encoders::FrozenPrecision;
use crate::error::{ModelError, Result};
use crate::init::SeededRng;
use crate::kernels::autodiff::{layer_norm_tracked, on_flex};
use crate::kernels::dense::tensor_values;
use crate::kernels::needs_grad;

/// The fused snapshots of frozen blocks, by block index, made on first use: one
/// conversion of the weights per caller instead of one per forward call (on DINOv2-S at
/// 112 px, converting took four times as long as running the block on one image).
#[derive(Debug, Default)]
pub struct FastBlocks {
    /// Block index -> its snapshot (None: the block has no fused path).
    blocks: std::collections::HashMap<usize, Option<FastBlock>>,
}

impl FastBlocks {
    fn get(&mut self, i: usize, block: &Block, eps: f64, precision: FrozenPrecision) -> Option<&FastBlock> {
        self.blocks.entry(i).or_insert_with(|| FastBlock::new(block, eps, precision).ok().flatten()).as_ref()
    }
}

/// DINOv2 ViT: embeddings, `depth` blocks, final LayerNorm.
#[derive(Module, Debug)]
pub struct Dinov2 {
    /// Patch, CLS, register and position embeddings.
    pub embeddings: Embeddings,
    /// Transformer blocks.
    pub blocks: Vec<Block>,
    /// Final LayerNorm (HF `layernorm`, hub `norm`).
    pub norm: LayerNorm,
    /// The architecture.
    #[module(skip)]
    pub config: Dinov2Config,
    /// The arithmetic of frozen blocks on the fused path (f32 unless set).
    #[module(skip)]
    pub frozen_precision: FrozenPrecision,
}

impl Dinov2 {
    /// A randomly initialised model of `config`, its weights drawn from `seed` (the same
    /// seed gives the same model).
    pub fn new(config: &Dinov2Config, seed: u64, device: &Device) -> Result<Self> {
        config.validate()?;
        let mut rng = SeededRng::new(seed);
        let embeddings = Embeddings::new(config, &mut rng, device);
        Ok(Self {
            embeddings,
            blocks: (0..config.depth).map(|_| Block::new(config, &mut rng, device)).collect(),
            norm: LayerNormConfig::new(config.dim).with_epsilon(config.layer_norm_eps).init(device),
            config: config.clone(),
            frozen_precision: FrozenPrecision::default(),
        })
    }

    /// The model with its frozen blocks' dense layers computing in `precision`.
    pub fn with_frozen_precision(mut self, precision: FrozenPrecision) -> Self {
        self.frozen_precision = precision;
        self
    }

    /// The token grid of an input batch, checking its shape.
    pub fn grid(&self, dims: [usize; 4]) -> Result<TokenGrid> {
        self.embeddings.grid(dims, self.config.num_prefix_tokens())
    }

    /// images: [B, 3, H, W] -> [B, T, C], T = 1 + R + (H/14)(W/14), before any block.
    pub fn embed(&self, images: Tensor<4>) -> Result<(Tensor<3>, TokenGrid)> {
        let grid = self.grid(images.dims())?;
        Ok((self.embeddings.forward(images, grid), grid))
    }

    /// Runs blocks `range`, pushing the raw (pre-norm) output of each block in `keep`.
    /// x: [B, T, C] -> [B, T, C]
    pub fn run_blocks(
        &self,
        x: Tensor<3>,
        grid: TokenGrid,
        range: std::ops::Range<usize>,
        keep: &[usize],
        kept: &mut Vec<(usize, Tensor<3>)>,
    ) -> Tensor<3> {
        self.run_blocks_with(x, grid, range, keep, kept, &mut FastBlocks::default())
    }

    /// As [`run_blocks`](Self::run_blocks), the fused blocks taken from (and added to)
    /// `fast`, so that a caller running the same frozen blocks on many inputs converts
    /// their weights once (`fast` must only ever serve this model, unchanged).
    /// x: [B, T, C] -> [B, T, C]
    pub fn run_blocks_with(
        &self,
        mut x: Tensor<3>,
        grid: TokenGrid,
        range: std::ops::Range<usize>,
        keep: &[usize],
        kept: &mut Vec<(usize, Tensor<3>)>,
        fast_blocks: &mut FastBlocks,
    ) -> Tensor<3> {
        // Runs of blocks with nothing to differentiate take the fused path on a plain
        // buffer, converted once per run (and for each kept output). While `buffer` is
        // Some it holds the current activations and `x` is stale.
        let [b, t, c] = x.dims();
        let device = x.device();
        let to_tensor = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [b, t, c]), &device);
        let mut buffer: Option<Vec<f32>> = None;
        let mut workspace = Workspace::default();
        for i in range {
            let block = &self.blocks[i];
            let untracked = buffer.is_some() || (!x.is_tracked() && on_flex(&x));
            let fast = match untracked && !needs_grad(block) {
                true => fast_blocks.get(i, block, self.config.layer_norm_eps, self.frozen_precision),
                false => None,
            };
            if let Some(fast) = fast {
                let values = match buffer.take() {
                    Some(v) => Ok(v),
                    None => tensor_values(x.clone()),
                };
                if let Ok(mut values) = values {
                    fast.forward(&mut values, b, t, &mut workspace);
                    if keep.contains(&i) {
                        kept.push((i, to_tensor(values.clone())));
                    }
                    buffer = Some(values);
                    continue;
                }
            }
            if let Some(v) = buffer.take() {
                x = to_tensor(v);
            }
            // Training: the block as one autodiff operation on the fused kernels where it
            // can be, else burn's composed operations.
            x = match train_op::forward_fused(block, x.clone(), self.config.layer_norm_eps) {
                Some(y) => y,
                None => block.forward(x, grid),
            };
            if keep.contains(&i) {
                kept.push((i, x.clone()));
            }
        }
        match buffer {
            Some(v) => to_tensor(v),
            None => x,
        }
    }

    /// Final norm, then drop CLS and registers.
    /// x: [B, T, C] -> [B, N, C], N = grid.h * grid.w
    pub fn patch_tokens(&self, x: Tensor<3>, grid: TokenGrid) -> Tensor<3> {
        let n = grid.h * grid.w;
        self.final_norm(x).narrow(1, grid.prefix, n)
    }

    /// The final LayerNorm: one fused autodiff operation when training on the CPU (flex)
    /// backend, burn's `LayerNorm` otherwise.
    /// x: [B, T, C] -> [B, T, C]
    fn final_norm(&self, x: Tensor<3>) -> Tensor<3> {
        let fused = (x.is_tracked() || needs_grad(&self.norm)) && on_flex(&x);
        match fused.then(|| layer_norm_tracked(x.clone(), &self.norm, self.config.layer_norm_eps)).flatten() {
            Some(y) => y,
            None => self.norm.forward(x),
        }
    }

    /// HF `last_hidden_state`: final-normed tokens of all positions.
    /// images: [B, 3, H, W] -> [B, T, C]
    pub fn last_hidden_state(&self, images: Tensor<4>) -> Result<Tensor<3>> {
        let (x, grid) = self.embed(images)?;
        let depth = self.blocks.len();
        let x = self.run_blocks(x, grid, 0..depth, &[], &mut Vec::new());
        Ok(self.final_norm(x))
    }

    /// Patch tokens (CLS and registers dropped) of each block in `out_blocks`, each passed
    /// through the final LayerNorm (as torch-hub `get_intermediate_layers(norm=True)` and
    /// HF `Dinov2Backbone` do), in the order of `out_blocks`.
    /// images: [B, 3, H, W] -> one [B, N, C] per entry, N = (H/14)(W/14)
    pub fn tokens(&self, images: Tensor<4>, out_blocks: &[usize]) -> Result<Vec<Tensor<3>>> {
        self.tokens_with(images, out_blocks, FinalNorm::EveryBlock)
    }

    /// As [`tokens`](Self::tokens), with `norm` choosing which blocks are final-normed.
    /// images: [B, 3, H, W] -> one [B, N, C] per entry
    pub fn tokens_with(&self, images: Tensor<4>, out_blocks: &[usize], norm: FinalNorm) -> Result<Vec<Tensor<3>>> {
        self.check_blocks(out_blocks)?;
        let (x, grid) = self.embed(images)?;
        let last = out_blocks.iter().copied().max().unwrap_or(0);
        let mut kept = Vec::new();
        self.run_blocks(x, grid, 0..last + 1, out_blocks, &mut kept);
        Ok(self.select_with(kept, grid, out_blocks, norm))
    }

    /// Orders and normalises kept raw block outputs.
    pub fn select(&self, kept: Vec<(usize, Tensor<3>)>, grid: TokenGrid, out_blocks: &[usize]) -> Vec<Tensor<3>> {
        self.select_with(kept, grid, out_blocks, FinalNorm::EveryBlock)
    }

    /// Orders kept raw block outputs and drops CLS and registers; `norm` says which pass
    /// through the final LayerNorm (every one, or only the network's last block when kept:
    /// the official `ImageFE.forward_dino` tests `i == len(blocks) - 1`).
    pub fn select_with(
        &self,
        kept: Vec<(usize, Tensor<3>)>,
        grid: TokenGrid,
        out_blocks: &[usize],
        norm: FinalNorm,
    ) -> Vec<Tensor<3>> {
        let network_last = self.blocks.len().checked_sub(1);
        out_blocks
            .iter()
            .filter_map(|b| kept.iter().find(|(i, _)| i == b))
            .map(|(b, x)| match norm {
                FinalNorm::LastBlock if Some(*b) != network_last => x.clone().narrow(1, grid.prefix, grid.h * grid.w),
                _ => self.patch_tokens(x.clone(), grid),
            })
            .collect()
    }

    /// Errors unless every index is a block of this model and the list is not empty.
    pub fn check_blocks(&self, out_blocks: &[usize]) -> Result<()> {
        let depth = self.blocks.len();
        if out_blocks.is_empty() || out_blocks.iter().any(|&b| b >= depth) {
            return Err(ModelError::Config(format!(
                "output blocks {out_blocks:?} must be a non-empty list of indices below {depth}"
            )));
        }
        Ok(())
    }
}
