//! The whole MAG-VLAQ model: ground DINOv2 + Utonia + the head on one side, aerial DINOv2
//! + the head's shared queries on the other.
//!
//! Ground: images [B, 3, H, W] (None: camera failed) and B LiDAR clouds (None: LiDAR
//! failed) -> descriptor [B, out]. Aerial: one tile batch per map type -> [B, out].

use std::path::PathBuf;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_data::lidar::grid::UTONIA_GLOBAL_SCALE;
use magvlaq_data::lidar::UtoniaInput;

use crate::cache::PrefixCache;
use crate::config::{ImageBranchConfig, ModelConfig};
use crate::encoders::dinov2::{Dinov2, Dinov2Config};
use crate::encoders::utonia::DropPathDraw;
use crate::encoders::utonia::{load_utonia, StageOutput, Utonia, UtoniaConfig, UtoniaEncoder};
use crate::encoders::{FrozenPrecision, ImageEncoder};
use crate::error::{ModelError, Result};
use crate::head::{GroundOutput, MagVlaqHead, PointTokens};
use crate::lidar_cache::{LidarCache, ScanRef};
use crate::weights::{load_dinov2, read_state_dict};

/// Where named weights live: a resolver maps a config's `weights` entry to a file.
pub type WeightsResolver<'a> = &'a dyn Fn(&str) -> Result<PathBuf>;

/// Frozen-prefix caches of the two DINOv2 branches (see [`PrefixCache`]); one per branch
/// because their weights differ. Shared by training, mining and evaluation; clones share
/// the stored entries.
#[derive(Debug, Clone)]
pub struct BranchCaches {
    pub image: PrefixCache,
    /// The aerial encoder's (map type 0's, and every map type's when they share it).
    pub aerial: PrefixCache,
    /// With an encoder per map type: types 1.. each bind their own clone of `aerial`
    /// (sharing its entries: equal frozen weights give equal keys). Made on first use.
    aerial_by_type: Vec<PrefixCache>,
    /// Tokens of a frozen Utonia (unused when it trains).
    pub lidar: LidarCache,
    /// Preprocessing hashes (ground, aerial) the image caches were made for.
    preprocess: (String, String),
}

/// The hashes of the two image branches' preprocessing (size, crop, normalisation).
fn preprocess_hashes(cfg: &ModelConfig) -> (String, String) {
    (cfg.image.preprocess().hash(), cfg.aerial.preprocess().hash())
}

impl BranchCaches {
    /// In-memory caches for the model's two preprocessings.
    pub fn in_memory(cfg: &ModelConfig) -> Self {
        Self {
            image: PrefixCache::for_preprocess(&cfg.image.preprocess()),
            aerial: PrefixCache::for_preprocess(&cfg.aerial.preprocess()),
            aerial_by_type: Vec::new(),
            lidar: LidarCache::new(),
            preprocess: preprocess_hashes(cfg),
        }
    }

    /// Caches that also keep every entry under `dir` (`image/`, `aerial/`, `lidar/`), so
    /// a later process with the same weights and preprocessing reads instead of
    /// recomputing. Entries are keyed by content and weights: one directory can serve
    /// any number of configs and worlds.
    pub fn on_disk(cfg: &ModelConfig, dir: &std::path::Path) -> Result<Self> {
        Ok(Self {
            image: PrefixCache::on_disk_for(&cfg.image.preprocess(), &dir.join("image"))?,
            aerial: PrefixCache::on_disk_for(&cfg.aerial.preprocess(), &dir.join("aerial"))?,
            aerial_by_type: Vec::new(),
            lidar: LidarCache::on_disk(&dir.join("lidar"))?,
            preprocess: preprocess_hashes(cfg),
        })
    }

    /// `previous` when it was made for the same preprocessing as `cfg` (entries are keyed
    /// by weights, so other weights simply miss), else fresh caches.
    pub fn reuse_or_new(previous: Option<Self>, cfg: &ModelConfig) -> Self {
        match previous {
            Some(p) if p.preprocess == preprocess_hashes(cfg) => p,
            _ => Self::in_memory(cfg),
        }
    }

    /// The aerial prefix cache of map type `k`'s encoder (0: `aerial`).
    pub fn aerial_for(&mut self, k: usize) -> &mut PrefixCache {
        if k == 0 {
            return &mut self.aerial;
        }
        while self.aerial_by_type.len() < k {
            let mut own = self.aerial.clone();
            own.stats = Default::default();
            self.aerial_by_type.push(own);
        }
        &mut self.aerial_by_type[k - 1]
    }
}

/// The ground side of one training step: the fused descriptor, the query shift and the
/// modality-only descriptors of the distance-consistency loss.
#[derive(Debug, Clone)]
pub struct GroundForward {
    pub output: GroundOutput,
    /// `[B, out]`, present when the camera was.
    pub image_only: Option<Tensor<2>>,
    /// `[B, out]`, present when the LiDAR was.
    pub lidar_only: Option<Tensor<2>>,
}

/// The model.
#[derive(Module, Debug)]
pub struct MagVlaq {
    pub image: ImageEncoder,
    /// The aerial encoder (of map type 0, or of every type when they share one).
    pub aerial: ImageEncoder,
    /// With `aerial.encoder_per_map_type`: the encoders of map types 1.. (empty otherwise).
    pub aerial_by_type: Vec<ImageEncoder>,
    pub lidar: UtoniaEncoder,
    pub head: MagVlaqHead,
}

/// Seed offsets (from `head.seed`) of the random weights of each branch: the image
/// branches' ViTs (overwritten when weights load) and Utonia.
const SEED_IMAGE: u64 = 0x1A;
const SEED_AERIAL: u64 = 0x2A;
const SEED_UTONIA: u64 = 0x3A;
/// Seed offset of an image branch's new adaptation weights (LoRA, adapters) from its
/// branch seed.
const SEED_ADAPT: u64 = 0x100;
/// Seed stride between the aerial encoders of map types (`aerial.encoder_per_map_type`).
const SEED_MAP_TYPE: u64 = 0x1000;

fn image_branch(
    cfg: &ImageBranchConfig,
    resolve: Option<WeightsResolver<'_>>,
    seed: u64,
    device: &Device,
) -> Result<ImageEncoder> {
    let mut arch = Dinov2Config::preset(cfg.preset, cfg.registers);
    arch.pos_interpolation = cfg.pos_resize.interpolation(cfg.registers);
    let mut vit = Dinov2::new(&arch, seed, device)?.with_frozen_precision(cfg.frozen_precision);
    if let (Some(name), Some(resolve)) = (&cfg.weights, resolve) {
        let path = resolve(name)?;
        vit = load_dinov2(vit, read_state_dict(&path)?).map_err(|e| e.in_file(&path))?;
    }
    Ok(ImageEncoder::new(vit, cfg.adapt.clone(), Some(cfg.out_blocks.clone()), seed.wrapping_add(SEED_ADAPT), device)?
        .with_final_norm(cfg.final_norm))
}

/// The aerial encoder's blocks the head reads: the last `scales` of them (the last one
/// by default). blocks: [B, N, C] per out block -> `scales` of them
pub fn aerial_scales_of(mut blocks: Vec<Tensor<3>>, scales: usize) -> Result<Vec<Tensor<3>>> {
    if blocks.len() < scales.max(1) {
        return Err(ModelError::shape(format!("at least {} aerial blocks", scales.max(1)), blocks.len()));
    }
    Ok(blocks.split_off(blocks.len() - scales.max(1)))
}

/// Utonia's scaled stage coordinates in metres (the scan's frame, sensor at the origin).
pub(crate) fn coord_metres(coord: &[[f32; 3]]) -> Vec<[f32; 3]> {
    coord.iter().map(|p| p.map(|v| v / UTONIA_GLOBAL_SCALE)).collect()
}

/// Utonia stage outputs as head tokens (offsets gain the leading 0). With `positions`
/// (a head that encodes them) each stage's coordinates become the tokens' positions in
/// metres; the stages must carry them.
pub(crate) fn point_tokens(stages: Vec<StageOutput>, positions: bool) -> Result<Vec<PointTokens>> {
    stages
        .into_iter()
        .map(|s| {
            let mut offsets = Vec::with_capacity(s.offsets.len() + 1);
            offsets.push(0);
            offsets.extend(s.offsets.iter().copied());
            let [rows, _] = s.feat.dims();
            let device = s.feat.device();
            let tokens = PointTokens::new(s.feat, offsets)?;
            if !positions {
                return Ok(tokens);
            }
            if s.coord.len() != rows {
                return Err(ModelError::shape(format!("{rows} stage coordinates"), s.coord.len()));
            }
            let metres: Vec<f32> = coord_metres(&s.coord).into_iter().flatten().collect();
            tokens.with_positions(Tensor::from_data(TensorData::new(metres, [rows, 3]), &device))
        })
        .collect()
}

impl MagVlaq {
    /// The model with every branch's frozen blocks computing in `precision` (the config
    /// keys `image.frozen_precision`, `aerial.frozen_precision`, `lidar.frozen_precision`
    /// set after loading: no stored tensor depends on them).
    pub fn with_frozen_precision(mut self, precision: FrozenPrecision) -> Self {
        for enc in
            std::iter::once(&mut self.image).chain(std::iter::once(&mut self.aerial)).chain(&mut self.aerial_by_type)
        {
            enc.vit.frozen_precision = precision;
        }
        self.lidar.model.frozen_precision = precision;
        self
    }

    /// Builds the model. With a resolver, every branch whose config names weights loads
    /// them; without one, all weights are random (tests, from-scratch training).
    pub fn new(cfg: &ModelConfig, resolve: Option<WeightsResolver<'_>>, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let image = image_branch(&cfg.image, resolve, cfg.head.seed.wrapping_add(SEED_IMAGE), device)?;
        let aerial = image_branch(&cfg.aerial, resolve, cfg.head.seed.wrapping_add(SEED_AERIAL), device)?;
        // The same weights for each map type's encoder; their own adapters' draws.
        let per_type = if cfg.aerial.encoder_per_map_type { cfg.head.map_types } else { 1 };
        let aerial_by_type = (1..per_type)
            .map(|k| {
                let seed = cfg.head.seed.wrapping_add(SEED_AERIAL).wrapping_add(SEED_MAP_TYPE * k as u64);
                image_branch(&cfg.aerial, resolve, seed, device)
            })
            .collect::<Result<Vec<_>>>()?;
        let utonia_cfg = UtoniaConfig {
            patch_rule: cfg.lidar.patch_rule,
            curve_order: cfg.lidar.curve_order,
            ..UtoniaConfig::preset(cfg.lidar.preset)
        };
        let mut utonia = Utonia::new(&utonia_cfg, cfg.head.seed.wrapping_add(SEED_UTONIA), device)?
            .with_frozen_precision(cfg.lidar.frozen_precision);
        if let (Some(name), Some(resolve)) = (&cfg.lidar.weights, resolve) {
            let path = resolve(name)?;
            utonia = load_utonia(utonia, read_state_dict(&path)?).map_err(|e| e.in_file(&path))?;
        }
        let lidar = UtoniaEncoder::new(utonia, cfg.lidar.adapt, Some(cfg.lidar.out_stages.clone()))?
            .with_training(cfg.lidar.train_stem, cfg.lidar.drop_path)?;
        let head = MagVlaqHead::new(&cfg.head, device)?;
        Ok(Self { image, aerial, aerial_by_type, lidar, head })
    }

    /// The LiDAR tokens of `clouds`: from `cache` when it applies (a frozen Utonia), else
    /// a forward, a training one with stochastic depth when `draw` is given.
    fn lidar_tokens(
        &self,
        clouds: &[UtoniaInput],
        cache: Option<&mut LidarCache>,
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<Vec<PointTokens>> {
        if clouds.iter().any(|c| c.is_empty()) {
            return Err(ModelError::Input("a LiDAR cloud is empty after grid sampling".into()));
        }
        let stages = match cache {
            Some(c) => c.tokens(&self.lidar, clouds, device, draw)?,
            None => self.lidar.tokens_dropping(clouds, device, draw)?,
        };
        point_tokens(stages, self.head.lidar_position_octaves > 0)
    }

    /// As `lidar_tokens` for scans read or found in `cache` by source (see
    /// [`LidarCache::lookup_source`]).
    fn scan_tokens(
        &self,
        scans: &[ScanRef<'_>],
        cache: &mut LidarCache,
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<Vec<PointTokens>> {
        if scans.iter().any(|s| matches!(s, ScanRef::Loaded { cloud, .. } if cloud.is_empty())) {
            return Err(ModelError::Input("a LiDAR cloud is empty after grid sampling".into()));
        }
        let stages = cache.tokens_for(&self.lidar, scans, device, draw)?;
        point_tokens(stages, self.head.lidar_position_octaves > 0)
    }

    /// The ground descriptor. images: [B, 3, H, W]; clouds: B Utonia inputs -> [B, out]
    pub fn ground(
        &self,
        images: Option<Tensor<4>>,
        clouds: Option<&[UtoniaInput]>,
        device: &Device,
    ) -> Result<GroundOutput> {
        Ok(self.ground_forward(images, clouds, None, false, device, None)?.output)
    }

    /// The aerial descriptor. tiles: one [B, 3, H, W] per map type -> [B, out]
    pub fn aerial(&self, tiles: &[Tensor<4>]) -> Result<Tensor<2>> {
        self.aerial_cached(tiles, None)
    }

    /// As [`aerial`](Self::aerial), the frozen DINOv2 blocks served from `caches`.
    /// tiles: one [B, 3, H, W] per map type -> [B, out]
    pub fn aerial_cached(&self, tiles: &[Tensor<4>], mut caches: Option<&mut BranchCaches>) -> Result<Tensor<2>> {
        let mut tokens = Vec::with_capacity(tiles.len() * self.head.aerial_scales);
        for (k, t) in tiles.iter().enumerate() {
            let v = self.aerial_type_tokens(k, t.clone(), caches.as_deref_mut())?;
            tokens.extend(aerial_scales_of(v, self.head.aerial_scales)?);
        }
        self.head.aerial(&tokens)
    }

    /// As [`aerial_cached`](Self::aerial_cached), each tile named by its source
    /// (`sources[k][i]`: tile i's file of map type k, see
    /// [`ImageEncoder::tokens_cached_sources`]): tiles the caches hold by source are not
    /// read; `load(k, rows)` reads and preprocesses the others of map type k.
    /// sources: one list of B per map type -> [B, out]
    pub fn aerial_sources(
        &self,
        sources: &[Vec<Option<String>>],
        load: &mut dyn FnMut(usize, &[usize]) -> Result<Tensor<4>>,
        caches: &mut BranchCaches,
        device: &Device,
    ) -> Result<Tensor<2>> {
        let mut tokens = Vec::with_capacity(sources.len() * self.head.aerial_scales);
        for (k, of_type) in sources.iter().enumerate() {
            let encoder = self.aerial_encoder(k);
            let cache = caches.aerial_for(self.aerial_slot(k));
            let v = encoder.tokens_cached_sources(of_type, &mut |rows| load(k, rows), cache, device)?;
            tokens.extend(aerial_scales_of(v, self.head.aerial_scales)?);
        }
        self.head.aerial(&tokens)
    }

    /// The encoder of map type `k`: its own with `aerial.encoder_per_map_type`, else the
    /// shared one.
    pub fn aerial_encoder(&self, k: usize) -> &ImageEncoder {
        match self.aerial_slot(k) {
            0 => &self.aerial,
            slot => &self.aerial_by_type[slot - 1],
        }
    }

    /// Which aerial encoder (and prefix cache, [`BranchCaches::aerial_for`]) serves map
    /// type `k`: `k` itself with an encoder per type, else 0.
    fn aerial_slot(&self, k: usize) -> usize {
        if k <= self.aerial_by_type.len() {
            k
        } else {
            0
        }
    }

    /// The aerial encoder's output blocks for tiles of map type `k`, the frozen blocks
    /// from `caches` when given. tiles: [B, 3, H, W] -> one [B, N, C] per output block
    pub fn aerial_type_tokens(
        &self,
        k: usize,
        tiles: Tensor<4>,
        caches: Option<&mut BranchCaches>,
    ) -> Result<Vec<Tensor<3>>> {
        let encoder = self.aerial_encoder(k);
        match caches {
            Some(c) => encoder.tokens_cached(tiles, c.aerial_for(self.aerial_slot(k))),
            None => encoder.tokens(tiles),
        }
    }

    /// The ground side with everything training needs, each encoder run once; the frozen
    /// image blocks (and a frozen Utonia's tokens) come from `caches` when given. `draw`
    /// makes it a training forward (Utonia's stochastic depth; None: evaluation).
    /// images: [B, 3, H, W] (None: camera failed), clouds: B inputs (None: LiDAR failed)
    /// -> descriptors [B, out]
    pub fn ground_forward(
        &self,
        images: Option<Tensor<4>>,
        clouds: Option<&[UtoniaInput]>,
        caches: Option<&mut BranchCaches>,
        modality_only: bool,
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<GroundForward> {
        let (image_cache, lidar_cache) = match caches {
            Some(c) => (Some(&mut c.image), Some(&mut c.lidar)),
            None => (None, None),
        };
        let img = match (images, image_cache) {
            (Some(x), Some(c)) => Some(self.image.tokens_cached(x, c)?),
            (Some(x), None) => Some(self.image.tokens(x)?),
            (None, _) => None,
        };
        let pts = clouds.map(|c| self.lidar_tokens(c, lidar_cache, device, draw)).transpose()?;
        self.ground_from(img, pts, clouds.map(<[UtoniaInput]>::len), modality_only)
    }

    /// As [`ground_forward`](Self::ground_forward), the LiDAR side given as scans read or
    /// found by source in `caches.lidar` (a loader that found a scan's tokens did not
    /// read it). images: [B, 3, H, W] (None: camera failed), scans: B (None: LiDAR
    /// failed) -> descriptors [B, out]
    pub fn ground_forward_scans(
        &self,
        images: Option<Tensor<4>>,
        scans: Option<&[ScanRef<'_>]>,
        caches: &mut BranchCaches,
        modality_only: bool,
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<GroundForward> {
        let img = images.map(|x| self.image.tokens_cached(x, &mut caches.image)).transpose()?;
        let pts = scans.map(|s| self.scan_tokens(s, &mut caches.lidar, device, draw)).transpose()?;
        self.ground_from(img, pts, scans.map(<[ScanRef<'_>]>::len), modality_only)
    }

    /// The head's ground side on encoder outputs (`clouds`: how many scans gave `pts`).
    fn ground_from(
        &self,
        img: Option<Vec<Tensor<3>>>,
        pts: Option<Vec<PointTokens>>,
        clouds: Option<usize>,
        modality_only: bool,
    ) -> Result<GroundForward> {
        if let (Some(i), Some(c)) = (&img, clouds) {
            if i[0].dims()[0] != c {
                return Err(ModelError::shape(format!("{} clouds", i[0].dims()[0]), c));
            }
        }
        let output = self.head.ground(img.as_deref(), pts.as_deref())?;
        let (image_only, lidar_only) = if modality_only {
            (
                img.as_ref().and_then(|t| t.last()).map(|t| self.head.image_only(t.clone())),
                pts.as_ref().and_then(|t| t.last()).map(|t| self.head.lidar_only(t)).transpose()?,
            )
        } else {
            (None, None)
        };
        Ok(GroundForward { output, image_only, lidar_only })
    }

    /// Image-only and LiDAR-only ground descriptors (for the distance-consistency loss).
    /// images: [B, 3, H, W] -> [B, out]
    pub fn image_only(&self, images: Tensor<4>) -> Result<Tensor<2>> {
        let mut t = self.image.tokens(images)?;
        let last = t.remove(t.len() - 1);
        Ok(self.head.image_only(last))
    }

    /// clouds: B Utonia inputs -> [B, out]
    pub fn lidar_only(&self, clouds: &[UtoniaInput], device: &Device) -> Result<Tensor<2>> {
        let mut t = self.lidar_tokens(clouds, None, device, None)?;
        let last = t.remove(t.len() - 1);
        self.head.lidar_only(&last)
    }
}
