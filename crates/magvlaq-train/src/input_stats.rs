//! The statistics of `head.standardise_inputs` (see `magvlaq_model::head::InputNorm`):
//! before the first step of a fresh run, the raw encoder outputs of a seeded sample of
//! training queries and tiles give each head input its per-channel mean and standard
//! deviation over tokens (ground image tokens per scale, LiDAR features per stage, aerial
//! tokens per map type). They stay fixed for the run and are saved with the weights.

use burn::tensor::{Device, Tensor};
use magvlaq_data::SplitView;
use magvlaq_model::embed::{cloud_of, load_ground_raw, tile_batch};
use magvlaq_model::head::input_norm::channel_stats;
use magvlaq_model::head::InputNorm;
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_model::preprocess::Preprocess;

use crate::config::RunConfig;
use crate::error::{Result, TrainError};
use crate::rng::Rng;

/// Random stream of the sample.
const STREAM_INPUT_STATS: u64 = 13;
/// Training queries and tiles whose tokens give the statistics.
pub const STATS_ITEMS: usize = 64;

fn rows_of<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| TrainError::Invalid(format!("readback: {e:?}")))
}

/// Token rows `[M, C]` gathered per head input: image scales, LiDAR stages, aerial map types.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InputRows {
    pub image: Vec<Vec<f32>>,
    pub lidar: Vec<Vec<f32>>,
    pub aerial: Vec<Vec<f32>>,
}

/// The raw encoder rows of a seeded sample of `view` (the sensors the run trains with).
pub fn sample_input_rows(model: &MagVlaq, cfg: &RunConfig, view: &SplitView, device: &Device) -> Result<InputRows> {
    let drop = cfg.train.sensors.dropped();
    let gpre = Preprocess::square(cfg.model.image.input_size);
    let apre = Preprocess::square(cfg.model.aerial.input_size);
    let lidar_cfg = cfg.model.lidar.input_config(Default::default());
    let h = &cfg.model.head;
    let mut rows = InputRows {
        image: vec![Vec::new(); h.scales()],
        lidar: vec![Vec::new(); h.scales()],
        aerial: vec![Vec::new(); h.map_types],
    };
    let mut rng = Rng::derive(cfg.train.seed, &[STREAM_INPUT_STATS]);
    for q in rng.sample(view.queries.len(), STATS_ITEMS) {
        let raw = load_ground_raw(view, q, drop, true)?;
        if let Some(img) = raw.image.as_ref() {
            let tokens = model.image.tokens(gpre.image(img, device)?)?;
            for (acc, t) in rows.image.iter_mut().zip(tokens) {
                acc.extend(rows_of(t)?);
            }
        }
        if let Some(cloud) = cloud_of(&raw, &lidar_cfg)? {
            let stages = model.lidar.tokens(std::slice::from_ref(&cloud), device)?;
            for (acc, s) in rows.lidar.iter_mut().zip(stages) {
                acc.extend(rows_of(s.feat)?);
            }
        }
    }
    for t in rng.sample(view.tiles.len(), STATS_ITEMS) {
        for (acc, x) in rows.aerial.iter_mut().zip(tile_batch(view, &[t], &apre, device)?) {
            let mut tokens = model.aerial.tokens(x)?;
            acc.extend(rows_of(tokens.remove(tokens.len() - 1))?);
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
/// inputs (unchanged otherwise).
pub fn init_input_stats(model: MagVlaq, cfg: &RunConfig, view: &SplitView, device: &Device) -> Result<MagVlaq> {
    if !cfg.model.head.standardise_inputs {
        return Ok(model);
    }
    let rows = sample_input_rows(&model, cfg, view, device)?;
    let mut model = model;
    model.head.image_input = with_rows(std::mem::take(&mut model.head.image_input), &rows.image)?;
    model.head.lidar_input = with_rows(std::mem::take(&mut model.head.lidar_input), &rows.lidar)?;
    model.head.aerial_input = with_rows(std::mem::take(&mut model.head.aerial_input), &rows.aerial)?;
    Ok(model)
}
