//! The image encoder used by the model: a DINOv2 with an adaptation mode and a list of
//! output blocks; optionally served through the frozen-prefix cache.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};

use super::dinov2::{Dinov2, FastBlocks, FinalNorm, TokenGrid};
use crate::adapt::AdaptMode;
use crate::cache::{CachedPrefix, PrefixCache};
use crate::error::{ModelError, Result};

/// DINOv2 + adaptation + selected blocks.
#[derive(Module, Debug)]
pub struct ImageEncoder {
    /// The ViT (with LoRA/adapters when the mode adds them).
    pub vit: Dinov2,
    /// 0-based blocks whose patch tokens are returned, in order.
    #[module(skip)]
    pub out_blocks: Vec<usize>,
    /// The adaptation mode that was applied.
    #[module(skip)]
    pub mode: AdaptMode,
    /// Which output blocks are final-normed (every one by default).
    #[module(skip)]
    pub final_norm: FinalNorm,
}

fn to_f32(t: Tensor<3>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(ModelError::readback)
}

impl ImageEncoder {
    /// Applies `mode` to `vit` (new LoRA or adapter weights drawn from `seed`);
    /// `out_blocks` defaults to the config's last-third ends.
    pub fn new(
        vit: Dinov2,
        mode: AdaptMode,
        out_blocks: Option<Vec<usize>>,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let out_blocks = out_blocks.unwrap_or_else(|| vit.config.default_out_blocks());
        vit.check_blocks(&out_blocks)?;
        let vit = mode.apply(vit, seed, device)?;
        Ok(Self { vit, out_blocks, mode, final_norm: FinalNorm::default() })
    }

    /// The encoder with `norm` choosing which output blocks pass the final LayerNorm.
    pub fn with_final_norm(mut self, norm: FinalNorm) -> Self {
        self.final_norm = norm;
        self
    }

    /// Blocks `0..frozen_prefix()` have no trainable parameters and are cacheable.
    pub fn frozen_prefix(&self) -> usize {
        let last = self.out_blocks.iter().copied().max().unwrap_or(0);
        self.mode.first_trainable_block(self.vit.blocks.len()).min(last + 1)
    }

    /// Patch tokens of each output block, final-normed (all, or only the network's last
    /// block with [`FinalNorm::LastBlock`]), CLS and registers dropped.
    /// images: [B, 3, H, W] -> one [B, N, C] per output block, N = (H/14)(W/14)
    pub fn tokens(&self, images: Tensor<4>) -> Result<Vec<Tensor<3>>> {
        self.vit.tokens_with(images, &self.out_blocks, self.final_norm)
    }

    /// As [`tokens`](Self::tokens), but the frozen prefix of each image comes from
    /// `cache` when present (computed and stored otherwise), so only the trainable blocks
    /// run. `cache` is rebound (and its stale entries ignored) when the prefix weights
    /// changed.
    /// images: [B, 3, H, W] -> one [B, N, C] per output block
    pub fn tokens_cached(&self, images: Tensor<4>, cache: &mut PrefixCache) -> Result<Vec<Tensor<3>>> {
        let b = images.dims()[0];
        let device = images.device();
        let mut images = Some(images);
        // No sources: every image is "missing", so `load` is asked for all of them.
        let mut load = |_: &[usize]| images.take().ok_or_else(|| ModelError::Internal("images asked for twice".into()));
        self.tokens_cached_sources(&vec![None; b], &mut load, cache, &device)
    }

    /// As [`tokens_cached`](Self::tokens_cached), each image named by its *source*
    /// (`sources[i]`: a string naming the file(s) it is read from, with their size and
    /// modification time, or None): an image whose source the cache remembers is served
    /// without being read. `load(rows)` reads and preprocesses the others, rows of the
    /// batch in increasing order, as one `[rows.len(), 3, H, W]` tensor; their sources
    /// are remembered with the entries they give.
    /// sources: B -> one [B, N, C] per output block
    pub fn tokens_cached_sources(
        &self,
        sources: &[Option<String>],
        load: &mut dyn FnMut(&[usize]) -> Result<Tensor<4>>,
        cache: &mut PrefixCache,
        device: &Device,
    ) -> Result<Vec<Tensor<3>>> {
        let prefix = self.frozen_prefix();
        cache.bind(self, prefix);
        let b = sources.len();
        let mut entries: Vec<Option<CachedPrefix>> =
            sources.iter().map(|s| s.as_deref().and_then(|s| cache.lookup_source(s))).collect();
        let missing: Vec<usize> = (0..b).filter(|&i| entries[i].is_none()).collect();
        let mut grid = entries.iter().flatten().map(|e| e.grid).next();
        if !missing.is_empty() || b == 0 {
            let images = load(&missing)?;
            let dims = images.dims();
            if dims[0] != missing.len() {
                return Err(ModelError::Shape {
                    expected: format!("{} images", missing.len()),
                    found: format!("{dims:?}"),
                });
            }
            let loaded = self.vit.grid(dims)?;
            grid = Some(loaded);
            let keys = cache.keys(images.clone().into_data())?;
            // One image at a time: an entry's values must not depend on which other
            // images happened to miss with it (a resumed run fills the cache in other
            // batches). The frozen blocks' weights are converted for the fused path once
            // per call.
            let mut fast = FastBlocks::default();
            for (j, (&i, key)) in missing.iter().zip(&keys).enumerate() {
                let entry = match cache.get(key)? {
                    Some(hit) => hit,
                    None => {
                        let one = images.clone().narrow(0, j, 1);
                        let (x, _) = self.vit.embed(one)?;
                        let mut kept = Vec::new();
                        let x = self.vit.run_blocks_with(x, loaded, 0..prefix, &self.out_blocks, &mut kept, &mut fast);
                        let entry = CachedPrefix {
                            grid: loaded,
                            hidden: to_f32(x)?,
                            kept: kept.into_iter().map(|(k, t)| Ok((k, to_f32(t)?))).collect::<Result<_>>()?,
                        };
                        cache.insert(key, entry.clone())?;
                        entry
                    }
                };
                if let Some(source) = &sources[i] {
                    cache.remember_source(source, key)?;
                }
                entries[i] = Some(entry);
            }
        }
        let grid = grid.ok_or_else(|| ModelError::Cache("no image and no cached entry".into()))?;
        let entries: Vec<CachedPrefix> = entries.into_iter().flatten().collect();
        if let Some(other) = entries.iter().find(|e| e.grid != grid) {
            return Err(ModelError::Shape {
                expected: format!("every image of the batch on one token grid {grid:?}"),
                found: format!("{:?}", other.grid),
            });
        }
        self.finish(entries, grid, prefix, device)
    }

    fn finish(
        &self,
        entries: Vec<CachedPrefix>,
        grid: TokenGrid,
        prefix: usize,
        device: &Device,
    ) -> Result<Vec<Tensor<3>>> {
        let b = entries.len();
        let (t, c) = (grid.tokens(), self.vit.config.dim);
        let stack = |rows: Vec<&[f32]>| -> Tensor<3> {
            let data: Vec<f32> = rows.concat();
            Tensor::from_data(TensorData::new(data, [b, t, c]), device)
        };
        let hidden = stack(entries.iter().map(|e| e.hidden.as_slice()).collect());
        let mut kept = Vec::new();
        for &blk in self.out_blocks.iter().filter(|&&k| k < prefix) {
            let rows: Option<Vec<&[f32]>> =
                entries.iter().map(|e| e.kept.iter().find(|(k, _)| *k == blk).map(|(_, v)| v.as_slice())).collect();
            let rows = rows.ok_or_else(|| ModelError::Cache(format!("cache lacks block {blk}")))?;
            kept.push((blk, stack(rows)));
        }
        let last = self.out_blocks.iter().copied().max().unwrap_or(0);
        self.vit.run_blocks(hidden, grid, prefix..last + 1, &self.out_blocks, &mut kept);
        Ok(self.vit.select_with(kept, grid, &self.out_blocks, self.final_norm))
    }
}
