//! Collapse diagnostics of an evaluation (see `magvlaq_retrieval::collapse`) and, for VLAQ
//! heads, how the ground side's aggregation mass splits between the camera and the LiDAR.
//!
//! VLAQ's assignment `alpha[n, s]` is a softmax over all ground tokens (image patches
//! first, then LiDAR tokens), so each query s spends a total weight of 1; the image share
//! is `sum over image tokens and queries of alpha / S`. A share near 0 means the camera
//! barely reaches the descriptor (the demo's untrained model: thousands of LiDAR tokens
//! against 64 patches in one softmax).

use burn::tensor::Device;
use magvlaq_data::SplitView;
use magvlaq_model::config::ModelConfig;
use magvlaq_model::embed::{cloud_of, load_ground_raw, SensorDrop};
use magvlaq_model::explain::{ground_attention, vlaq_of};
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_retrieval::CollapseReport;
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// Queries whose attention mass is measured (evenly spaced over the split).
pub const SENSOR_MASS_QUERIES: usize = 16;

/// Share of the ground side's aggregation mass per sensor, over a few queries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorMass {
    /// Queries measured.
    pub queries: usize,
    /// Mean share of the image tokens, in [0, 1].
    pub image: f64,
    /// Mean share of the LiDAR tokens, in [0, 1] (`1 - image` when both are present).
    pub lidar: f64,
    /// Mean LiDAR tokens per query at the aggregated stage(s).
    pub lidar_tokens: f64,
    /// Mean image tokens per query (every scale's with `head.ground_all_scales`).
    pub image_tokens: f64,
}

/// What `results.json` carries beside the recall.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    #[serde(flatten)]
    pub collapse: CollapseReport,
    /// VLAQ heads only (None for GeM and BoQ).
    pub sensor_mass: Option<SensorMass>,
    /// Recall@K (percent) of a random ranking of the same database with the same
    /// positives: the number each recall is to be read against (a split with more tiles
    /// has a lower chance).
    #[serde(default)]
    pub chance_recall_at: std::collections::BTreeMap<String, f64>,
}

/// Evenly spaced picks of `k` out of `n`.
fn pick(n: usize, k: usize) -> Vec<usize> {
    let k = k.min(n);
    (0..k).map(|i| i * n / k.max(1)).collect()
}

/// The image / LiDAR split of the ground aggregation mass over `n` queries of `view`
/// (None when the head is not VLAQ).
pub fn sensor_mass(
    model: &MagVlaq,
    view: &SplitView,
    cfg: &ModelConfig,
    drop: Option<SensorDrop>,
    n: usize,
    device: &Device,
) -> Result<Option<SensorMass>> {
    if vlaq_of(model).is_err() || view.queries.is_empty() {
        return Ok(None);
    }
    let pre = cfg.image.preprocess();
    let lidar_cfg = cfg.lidar.input_config(Default::default());
    let picks = pick(view.queries.len(), n);
    let (mut image, mut lidar, mut n_img, mut n_pts) = (0.0, 0.0, 0.0, 0.0);
    for &q in &picks {
        let raw = load_ground_raw(view, q, drop, Some(cfg.lidar.colours))?;
        let img = raw.image.as_ref().map(|i| pre.image(i, device)).transpose()?;
        let cloud = cloud_of(&raw, &lidar_cfg)?;
        let att = ground_attention(model, img, cloud.as_ref(), device)?;
        let (i, l) = (f64::from(att.image_total()), f64::from(att.lidar_total()));
        let total = (i + l).max(f64::MIN_POSITIVE);
        image += i / total;
        lidar += l / total;
        n_img += att.image_tokens as f64;
        n_pts += att.lidar.as_ref().map_or(0, |(c, _)| c.len()) as f64;
    }
    let m = picks.len() as f64;
    Ok(Some(SensorMass {
        queries: picks.len(),
        image: image / m,
        lidar: lidar / m,
        lidar_tokens: n_pts / m,
        image_tokens: n_img / m,
    }))
}

/// One Markdown paragraph of the diagnostics.
pub fn markdown(d: &Diagnostics) -> String {
    let c = &d.collapse;
    let mut s = format!(
        "Collapse check: {} distinct top-1 tiles ({:.0}% of the possible); k-occurrence (k = {}) skewness {:.2}, \
         most frequent tile in {} top-{} lists, {:.0}% of tiles never retrieved; mean pairwise cosine \
         ground {:.3} / aerial {:.3}; effective rank ground {:.1} / aerial {:.1}.",
        c.distinct_top1,
        100.0 * c.distinct_top1_share,
        c.hubness.k,
        c.hubness.skewness,
        c.hubness.max_occurrence,
        c.hubness.k,
        100.0 * c.hubness.never_retrieved,
        c.queries.mean_pairwise_cosine,
        c.database.mean_pairwise_cosine,
        c.queries.effective_rank,
        c.database.effective_rank,
    );
    if !d.chance_recall_at.is_empty() {
        let mut ks: Vec<(&String, &f64)> = d.chance_recall_at.iter().collect();
        ks.sort_by_key(|(k, _)| k.parse::<usize>().unwrap_or(usize::MAX));
        let parts: Vec<String> = ks.iter().map(|(k, v)| format!("R@{k} {v:.1}")).collect();
        s.push_str(&format!(" Chance (a random ranking of these tiles): {}.", parts.join(", ")));
    }
    if let Some(m) = &d.sensor_mass {
        s.push_str(&format!(
            " Ground aggregation mass ({} queries): image {:.0}% over {:.0} tokens, LiDAR {:.0}% over {:.0} tokens.",
            m.queries,
            100.0 * m.image,
            m.image_tokens,
            100.0 * m.lidar,
            m.lidar_tokens
        ));
    }
    s
}

/// A short line for logs: distinct top-1 tiles, cosines, the image share.
pub fn summary(d: &Diagnostics) -> String {
    let c = &d.collapse;
    let mut s = format!(
        "{} distinct top-1, hub skew {:.1}, cos ground {:.3} aerial {:.3}, rank {:.1}/{:.1}",
        c.distinct_top1,
        c.hubness.skewness,
        c.queries.mean_pairwise_cosine,
        c.database.mean_pairwise_cosine,
        c.queries.effective_rank,
        c.database.effective_rank
    );
    if let Some(m) = &d.sensor_mass {
        s.push_str(&format!(", image mass {:.0}%", 100.0 * m.image));
    }
    s
}
