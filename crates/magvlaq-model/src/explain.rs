//! Where the VLAQ aggregator looks: per-token assignment weights of one ground observation
//! or one aerial tile, for attention heatmaps.
//!
//! VLAQ (REFERENCE 2.2) assigns every token n to every query s with
//! `alpha[n, s] = softmax_n(z_n . q_s / sqrt(D))`, the softmax running over all the tokens
//! the aggregator sees (on the ground side: the image tokens, then the LiDAR tokens, in one
//! axis; the queries there are shifted by DeltaQ for ODE-C VLAQ). The **importance of a
//! token** is `sum_s alpha[n, s]`: each query spends a total weight of 1, so the importances
//! of all tokens together total `S` (the number of queries), and the image and LiDAR shares
//! of that total say how much of the aggregation each sensor received.
//!
//! The functions here reproduce exactly the tokens [`MagVlaq::ground`] and
//! [`MagVlaq::aerial`] aggregate (through [`MagVlaqHead::ground_tokens`] and
//! [`MagVlaqHead::aerial_tokens`]) and the weights [`Vlaq::forward`] uses (through
//! [`Vlaq::attention`]). GeM and BoQ heads have no per-token query weights: every function
//! returns a [`ModelError::Unsupported`] for them.
//!
//! [`MagVlaqHead::ground_tokens`]: crate::head::MagVlaqHead::ground_tokens
//! [`MagVlaqHead::aerial_tokens`]: crate::head::MagVlaqHead::aerial_tokens

use burn::tensor::{Device, Tensor};
use magvlaq_data::lidar::UtoniaInput;

use crate::aggregate::Vlaq;
use crate::encoders::ImageEncoder;
use crate::error::{ModelError, Result};
use crate::head::model::GroundTokens;
use crate::lidar_cache::ScanRef;
use crate::magvlaq::{aerial_scales_of, coord_metres, point_tokens, BranchCaches, MagVlaq};

/// Observations one explanation covers (one query or one tile).
const EXPLAIN_BATCH: usize = 1;

/// Token importances of one ground observation (plain data, for plotting).
#[derive(Debug, Clone, PartialEq)]
pub struct GroundAttention {
    /// Importance of each image patch, row-major over `grid`, `[gh * gw]` (summed over
    /// the scales with `head.ground_all_scales`; None without a camera).
    pub image: Option<Vec<f32>>,
    /// Image tokens the aggregator weighed (`gh * gw` per scale read; 0 without a camera).
    pub image_tokens: usize,
    /// The image patch grid `(gh, gw)` = `(H / 14, W / 14)` of the input (`(0, 0)` without
    /// a camera).
    pub grid: (usize, usize),
    /// LiDAR tokens of the aggregated Utonia stage (the last; every stage, in order, with
    /// `head.ground_all_scales`): their coordinates in metres in
    /// the sensor frame (Utonia's 0.2 input scale undone; pooled stages: the mean of the
    /// merged points) and their importances, `[N_pts]` each (None without a LiDAR).
    pub lidar: Option<(Vec<[f32; 3]>, Vec<f32>)>,
}

impl GroundAttention {
    /// Total importance of the image tokens (0 without a camera).
    pub fn image_total(&self) -> f32 {
        self.image.as_ref().map_or(0.0, |v| v.iter().sum())
    }

    /// Total importance of the LiDAR tokens (0 without a LiDAR).
    pub fn lidar_total(&self) -> f32 {
        self.lidar.as_ref().map_or(0.0, |(_, v)| v.iter().sum())
    }
}

/// The ground side's assignment weights with the tokens they weigh, for one observation.
#[derive(Debug, Clone)]
pub struct GroundAlpha {
    /// `alpha[0, n, s]`, `[1, N, S]`: for each query s a softmax over the N tokens.
    pub alpha: Tensor<3>,
    /// The aggregator's input (tokens `[1, N, C]`, image tokens first, mask, query shift).
    pub tokens: GroundTokens,
    /// The image patch grid `(gh, gw)` (`(0, 0)` without a camera).
    pub grid: (usize, usize),
    /// Coordinates of the LiDAR tokens in metres, sensor frame, `[tokens.n_lidar]`.
    pub lidar_coord: Vec<[f32; 3]>,
}

/// The aerial side's assignment weights for one map type.
#[derive(Debug, Clone)]
pub struct TokenAlpha {
    /// `[1, N, S]`: for each query s a softmax over the N tokens.
    pub alpha: Tensor<3>,
    /// The aggregator's input tokens `[1, N, C]`.
    pub tokens: Tensor<3>,
}

/// The VLAQ aggregator of the head, or an error naming why there is none.
pub fn vlaq_of(model: &MagVlaq) -> Result<&Vlaq> {
    model.head.aggregator.vlaq().ok_or_else(|| {
        ModelError::Unsupported(
            "attention maps need a VLAQ aggregator (vlaq or odec-vlaq); this head aggregates with GeM or BoQ, \
             which have no per-token query weights"
                .into(),
        )
    })
}

/// The patch grid `(gh, gw)` an image encoder makes of an input of these dims.
/// dims: [B, 3, H, W] -> (H / patch, W / patch)
pub fn patch_grid(encoder: &ImageEncoder, dims: [usize; 4]) -> Result<(usize, usize)> {
    let g = encoder.vit.grid(dims)?;
    Ok((g.h, g.w))
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(ModelError::readback)
}

fn check_single(dims: [usize; 4], what: &str) -> Result<()> {
    if dims[0] != EXPLAIN_BATCH {
        return Err(ModelError::Shape {
            expected: format!("one {what} [{EXPLAIN_BATCH}, 3, H, W]"),
            found: format!("{dims:?}"),
        });
    }
    Ok(())
}

/// Importance per token: sum over the queries. alpha: [1, N, S] -> [N]
fn importance(alpha: Tensor<3>) -> Result<Vec<f32>> {
    to_vec(alpha.sum_dim(2))
}

/// Importances of tokens from several scales (scale-major, `patches` tokens each:
/// `head.ground_all_scales` / `aerial_all_scales`) summed per patch.
/// imp: [S_k * patches] -> [patches]
fn fold_scales(imp: Vec<f32>, patches: usize) -> Result<Vec<f32>> {
    if patches == 0 || !imp.len().is_multiple_of(patches) {
        return Err(ModelError::shape(format!("a multiple of {patches} patch tokens"), imp.len()));
    }
    if imp.len() == patches {
        return Ok(imp);
    }
    Ok((0..patches).map(|p| imp.iter().skip(p).step_by(patches).sum()).collect())
}

/// The assignment weights of one ground observation, with the tokens they weigh.
/// image: [1, 3, H, W] (None: camera failed); cloud: one Utonia input (None: LiDAR failed)
/// -> alpha [1, N_img + N_pts, S]
pub fn ground_alpha(
    model: &MagVlaq,
    image: Option<Tensor<4>>,
    cloud: Option<&UtoniaInput>,
    device: &Device,
) -> Result<GroundAlpha> {
    let scan = cloud.map(|cloud| ScanRef::Loaded { cloud, source: None });
    ground_alpha_cached(model, image, scan, None, device)
}

/// As [`ground_alpha`], the frozen encoders' outputs served from `caches` when given (a
/// scan found by source needs them).
/// image: [1, 3, H, W] (None: camera failed); scan: one (None: LiDAR failed)
/// -> alpha [1, N_img + N_pts, S]
pub fn ground_alpha_cached(
    model: &MagVlaq,
    image: Option<Tensor<4>>,
    scan: Option<ScanRef<'_>>,
    mut caches: Option<&mut BranchCaches>,
    device: &Device,
) -> Result<GroundAlpha> {
    let vlaq = vlaq_of(model)?;
    let (img, grid) = match image {
        Some(x) => {
            check_single(x.dims(), "ground image")?;
            let grid = patch_grid(&model.image, x.dims())?;
            let tokens = match caches.as_deref_mut() {
                Some(c) => model.image.tokens_cached(x, &mut c.image)?,
                None => model.image.tokens(x)?,
            };
            (Some(tokens), grid)
        }
        None => (None, (0, 0)),
    };
    let (pts, lidar_coord) = match scan {
        Some(s) => {
            if matches!(s, ScanRef::Loaded { cloud, .. } if cloud.is_empty()) {
                return Err(ModelError::Input("the LiDAR cloud is empty after grid sampling".into()));
            }
            let stages = match (s, caches) {
                (s, Some(c)) => c.lidar.tokens_for(&model.lidar, &[s], device, None)?,
                (ScanRef::Loaded { cloud, .. }, None) => model.lidar.tokens(std::slice::from_ref(cloud), device)?,
                (ScanRef::Cached(_), None) => {
                    return Err(ModelError::Cache("a scan found in a cache needs that cache".into()))
                }
            };
            let read = model.head.ground_scales(stages.len());
            let coord = stages[read].iter().flat_map(|s| coord_metres(&s.coord)).collect();
            let tokens = point_tokens(stages, model.head.lidar_position_octaves > 0)?;
            (Some(tokens), coord)
        }
        None => (None, Vec::new()),
    };
    let tokens = model.head.ground_tokens(img.as_deref(), pts.as_deref())?;
    if tokens.n_lidar != lidar_coord.len() {
        return Err(ModelError::shape(format!("{} LiDAR token coordinates", tokens.n_lidar), lidar_coord.len()));
    }
    let alpha = vlaq.attention_with_prior(
        tokens.tokens.clone(),
        Some(tokens.mask.clone()),
        tokens.query_shift.clone(),
        tokens.log_prior.clone(),
    )?;
    Ok(GroundAlpha { alpha, tokens, grid, lidar_coord })
}

/// Token importances (`sum_s alpha[n, s]`) of one ground observation, split into the image
/// patches and the LiDAR tokens; together they total S (the number of queries).
/// image: [1, 3, H, W] (None: camera failed); cloud: one Utonia input (None: LiDAR failed)
/// -> image [gh * gw], LiDAR [N_pts]
pub fn ground_attention(
    model: &MagVlaq,
    image: Option<Tensor<4>>,
    cloud: Option<&UtoniaInput>,
    device: &Device,
) -> Result<GroundAttention> {
    let has_image = image.is_some();
    let ga = ground_alpha(model, image, cloud, device)?;
    let mut all = importance(ga.alpha)?;
    let n_image = ga.tokens.n_image;
    if all.len() != n_image + ga.lidar_coord.len() {
        return Err(ModelError::shape(format!("{} tokens", n_image + ga.lidar_coord.len()), all.len()));
    }
    let lidar_part = all.split_off(n_image);
    let image = if has_image { Some(fold_scales(all, ga.grid.0 * ga.grid.1)?) } else { None };
    Ok(GroundAttention {
        image,
        image_tokens: n_image,
        grid: ga.grid,
        lidar: cloud.map(|_| (ga.lidar_coord, lidar_part)),
    })
}

/// The assignment weights of one aerial tile, one entry per map type.
/// tiles: one [1, 3, H, W] per map type -> T x alpha [1, N, S]
pub fn aerial_alpha(model: &MagVlaq, tiles: &[Tensor<4>]) -> Result<Vec<TokenAlpha>> {
    aerial_alpha_cached(model, tiles, None)
}

/// As [`aerial_alpha`], the frozen DINOv2 blocks served from `caches` when given.
/// tiles: one [1, 3, H, W] per map type -> T x alpha [1, N, S]
pub fn aerial_alpha_cached(
    model: &MagVlaq,
    tiles: &[Tensor<4>],
    mut caches: Option<&mut BranchCaches>,
) -> Result<Vec<TokenAlpha>> {
    let vlaq = vlaq_of(model)?;
    let mut read = Vec::with_capacity(tiles.len() * model.head.aerial_scales);
    for (k, t) in tiles.iter().enumerate() {
        check_single(t.dims(), "aerial tile")?;
        let tokens = model.aerial_type_tokens(k, t.clone(), caches.as_deref_mut())?;
        read.extend(aerial_scales_of(tokens, model.head.aerial_scales)?);
    }
    model
        .head
        .aerial_tokens(&read)?
        .into_iter()
        .map(|tokens| Ok(TokenAlpha { alpha: vlaq.attention(tokens.clone(), None, None)?, tokens }))
        .collect()
}

/// Patch importances (`sum_s alpha[n, s]`) of one aerial tile, averaged over the map
/// types (each type's importances total S; with `head.aerial_all_scales` a patch's
/// importance sums its scales).
/// tiles: one [1, 3, H, W] per map type (same size) -> [gh * gw], row-major over the grid
pub fn aerial_attention(model: &MagVlaq, tiles: &[Tensor<4>]) -> Result<Vec<f32>> {
    let dims: Vec<[usize; 4]> = tiles.iter().map(Tensor::dims).collect();
    if dims.windows(2).any(|w| w[0] != w[1]) {
        return Err(ModelError::shape("map types of one size", dims));
    }
    let per_type = aerial_alpha(model, tiles)?;
    let mut mean: Option<Vec<f32>> = None;
    for a in per_type {
        let all = importance(a.alpha)?;
        let imp = fold_scales(all.clone(), all.len() / model.head.aerial_scales.max(1))?;
        mean = Some(match mean {
            Some(m) => m.iter().zip(&imp).map(|(x, y)| x + y).collect(),
            None => imp,
        });
    }
    let sum = mean.ok_or_else(|| ModelError::Input("no aerial map type".into()))?;
    let n = tiles.len() as f32;
    Ok(sum.into_iter().map(|v| v / n).collect())
}
