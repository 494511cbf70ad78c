//! The statistics of `head.standardise_inputs` (see `magvlaq_model::head::InputNorm`):
//! before the first step of a fresh run, the raw encoder outputs of a seeded sample of
//! training queries and tiles give each head input its per-channel mean and standard
//! deviation over tokens (ground image tokens per scale, LiDAR features per stage, aerial
//! tokens per map type). They stay fixed for the run and are saved with the weights.

use burn::tensor::Device;
use magvlaq_data::SplitView;
use magvlaq_model::head::input_norm::channel_stats;
use magvlaq_model::head::InputNorm;
use magvlaq_model::lidar_cache::Scan;
use magvlaq_model::magvlaq::{aerial_scales_of, BranchCaches, MagVlaq};

use crate::config::RunConfig;
use crate::error::{Result, TrainError};
use crate::sample::{rows_of, Sample};

/// Random stream of the sample.
const STREAM_INPUT_STATS: u64 = 13;
/// Training queries and tiles whose tokens give the statistics.
pub const STATS_ITEMS: usize = 64;

/// Token rows `[M, C]` gathered per head input: image scales, LiDAR stages, aerial map types (x scales, type-major, with `head.aerial_all_scales`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InputRows {
    pub image: Vec<Vec<f32>>,
    pub lidar: Vec<Vec<f32>>,
    pub aerial: Vec<Vec<f32>>,
}

/// The raw encoder rows of a seeded sample of `view` (the sensors the run trains with),
/// the frozen encoders' outputs served from `caches` when given.
pub fn sample_input_rows(
    model: &MagVlaq,
    cfg: &RunConfig,
    view: &SplitView,
    mut caches: Option<&mut BranchCaches>,
    device: &Device,
) -> Result<InputRows> {
    let sample = Sample::draw(cfg, view, STREAM_INPUT_STATS, STATS_ITEMS);
    let h = &cfg.model.head;
    let mut rows = InputRows {
        image: vec![Vec::new(); h.scales()],
        lidar: vec![Vec::new(); h.scales()],
        aerial: vec![Vec::new(); h.map_types * h.aerial_scales()],
    };
    for &q in &sample.queries {
        let (img, scan) = sample.ground_scan(view, q, model, caches.as_deref_mut(), device)?;
        if let Some(img) = img {
            let tokens = match caches.as_deref_mut() {
                Some(c) => model.image.tokens_cached(img, &mut c.image)?,
                None => model.image.tokens(img)?,
            };
            for (acc, t) in rows.image.iter_mut().zip(tokens) {
                acc.extend(rows_of(t)?);
            }
        }
        if let Some(scan) = scan {
            let stages = match (caches.as_deref_mut(), &scan) {
                (Some(c), s) => c.lidar.tokens_for(&model.lidar, &[s.as_ref()], device, None)?,
                (None, Scan::Loaded { cloud, .. }) => model.lidar.tokens(std::slice::from_ref(cloud), device)?,
                (None, Scan::Cached(_)) => return Err(TrainError::Invalid("a found scan without its cache".into())),
            };
            for (acc, s) in rows.lidar.iter_mut().zip(stages) {
                acc.extend(rows_of(s.feat)?);
            }
        }
    }
    let per_type = h.aerial_scales();
    for &t in &sample.tiles {
        for (m, x) in sample.tile(view, t, device)?.into_iter().enumerate() {
            // The scales the head reads, type-major like its projectors.
            let tokens = model.aerial_type_tokens(m, x, caches.as_deref_mut())?;
            let read = aerial_scales_of(tokens, per_type)?;
            for (s, block) in read.into_iter().enumerate() {
                let acc = rows.aerial.get_mut(m * per_type + s).ok_or_else(|| {
                    TrainError::Invalid(format!("tile {t} has map type {m}; the head reads {} map types", h.map_types))
                })?;
                acc.extend(rows_of(block)?);
            }
        }
    }
    Ok(rows)
}

/// `norms` with the statistics of `rows` (an input without rows, a dropped sensor, keeps
/// the identity).
fn with_rows(norms: Vec<InputNorm>, rows: &[Vec<f32>]) -> Result<Vec<InputNorm>> {
    norms
        .into_iter()
        .zip(rows)
        .map(|(n, r)| match channel_stats(r, n.dim()) {
            Some((mean, std)) => Ok(n.with_stats(&mean, &std)?),
            None => Ok(n),
        })
        .collect()
}

/// `model` with its input statistics measured when its config standardises the head's
/// inputs (unchanged otherwise); the frozen encoders' outputs come from `caches` when
/// given (the same numbers, without running the encoders again).
pub fn init_input_stats(
    model: MagVlaq,
    cfg: &RunConfig,
    view: &SplitView,
    caches: Option<&mut BranchCaches>,
    device: &Device,
) -> Result<MagVlaq> {
    if !cfg.model.head.standardise_inputs {
        return Ok(model);
    }
    let rows = sample_input_rows(&model, cfg, view, caches, device)?;
    let mut model = model;
    model.head.image_input = with_rows(std::mem::take(&mut model.head.image_input), &rows.image)?;
    model.head.lidar_input = with_rows(std::mem::take(&mut model.head.lidar_input), &rows.lidar)?;
    model.head.aerial_input = with_rows(std::mem::take(&mut model.head.aerial_input), &rows.aerial)?;
    Ok(model)
}
