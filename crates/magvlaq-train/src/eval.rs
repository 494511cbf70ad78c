//! Recall@K of a model on one split: embed the queries (optionally without a sensor) and
//! the tiles, exact k-NN, positives by position (25 m), the report.

use burn::tensor::Device;
use magvlaq_data::{MapSelection, Split, SplitView};
use magvlaq_model::config::ModelConfig;
use magvlaq_model::embed::{embed_rows, EmbedOptions, Embeddings, SensorDrop, Side};
use magvlaq_model::magvlaq::{BranchCaches, MagVlaq};
use magvlaq_retrieval::{recall_from_positions, DescriptorStore, KnnConfig, KnnResult, RecallOptions, RecallReport};
use serde::{Deserialize, Serialize};

use crate::diagnostics::{Diagnostics, SENSOR_MASS_QUERIES};
use crate::error::Result;

/// One evaluation setting, as the paper's tables name them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalSetting {
    pub split: Split,
    pub maps: MapSelection,
    pub drop: Option<SensorDrop>,
}

impl EvalSetting {
    /// "test, satellite", "test, road map, LiDAR fails", ...
    pub fn label(&self) -> String {
        let maps = match self.maps {
            MapSelection::Satellite => "satellite",
            MapSelection::Roadmap => "road map",
            MapSelection::Both => "satellite + road map",
        };
        let drop = match self.drop {
            None => String::new(),
            Some(SensorDrop::Camera) => ", camera fails".into(),
            Some(SensorDrop::Lidar) => ", LiDAR fails".into(),
        };
        format!("{}, {maps}{drop}", self.split)
    }

    /// A file-name slug: `test-satellite`, `test-roadmap-no-lidar`.
    pub fn slug(&self) -> String {
        let maps = match self.maps {
            MapSelection::Satellite => "satellite",
            MapSelection::Roadmap => "roadmap",
            MapSelection::Both => "both",
        };
        let drop = match self.drop {
            None => "",
            Some(SensorDrop::Camera) => "-no-camera",
            Some(SensorDrop::Lidar) => "-no-lidar",
        };
        format!("{}-{maps}{drop}", self.split)
    }
}

/// What an evaluation produced: the report and everything needed to draw it.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub setting: EvalSetting,
    pub report: RecallReport,
    pub queries: Embeddings,
    pub tiles: Embeddings,
    /// Top-k tiles per query (k = the largest K), distances are squared L2.
    pub ranked: KnnResult,
    /// Collapse, hubness and sensor-mass diagnostics of this retrieval.
    pub diagnostics: Diagnostics,
}

/// The tiles' descriptors with their positions, for search and ground truth.
fn tile_store(tiles: &Embeddings) -> Result<DescriptorStore> {
    Ok(DescriptorStore::with_zones(
        tiles.dim,
        tiles.data.clone(),
        tiles.ids.clone(),
        tiles.utm.clone(),
        tiles.zones.clone(),
    )?)
}

/// Recall@K and the collapse diagnostics of one ranking of `tiles` for `queries`.
fn score(
    ranked: &KnnResult,
    queries: &Embeddings,
    tiles: &Embeddings,
    store: &DescriptorStore,
    ks: &[usize],
    radius_m: f64,
) -> Result<(RecallReport, magvlaq_retrieval::CollapseReport)> {
    let options = RecallOptions { ks: ks.to_vec(), ..RecallOptions::default() };
    let report = recall_from_positions(&ranked.indices, &queries.utm, Some(&queries.zones), store, radius_m, &options)?;
    let collapse = magvlaq_retrieval::collapse_report(&ranked.indices, &queries.data, &tiles.data, queries.dim)?;
    Ok((report, collapse))
}

/// [`evaluate`] with a run's settings: `cfg.train`'s Recall@K list, negative radius
/// (ground truth) and evaluation batch.
pub fn evaluate_run(
    model: &MagVlaq,
    cfg: &crate::config::RunConfig,
    view: &SplitView,
    setting: EvalSetting,
    caches: Option<&mut BranchCaches>,
    device: &Device,
    progress: &dyn Fn(usize, usize),
) -> Result<Evaluation> {
    let t = &cfg.train;
    evaluate(model, &cfg.model, view, setting, &t.recall_at, t.negative_radius, t.eval_batch, caches, device, progress)
}

/// Evaluates `model` on `view` (opened with the setting's maps).
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    model: &MagVlaq,
    cfg: &ModelConfig,
    view: &SplitView,
    setting: EvalSetting,
    ks: &[usize],
    radius_m: f64,
    batch: usize,
    caches: Option<&mut BranchCaches>,
    device: &Device,
    progress: &dyn Fn(usize, usize),
) -> Result<Evaluation> {
    let opts = EmbedOptions { batch, drop: setting.drop, ..EmbedOptions::default() };
    let nq = view.queries.len();
    let nt = view.tiles.len();
    let total = nq + nt;
    let q_rows: Vec<usize> = (0..nq).collect();
    let t_rows: Vec<usize> = (0..nt).collect();
    let mut caches = caches;
    let tiles = embed_rows(model, cfg, view, Side::Aerial, &t_rows, &opts, caches.as_deref_mut(), device, &|d, _| {
        progress(d, total)
    })?;
    let queries =
        embed_rows(model, cfg, view, Side::Ground, &q_rows, &opts, caches, device, &|d, _| progress(nt + d, total))?;
    let store = tile_store(&tiles)?;
    let k = ks.iter().copied().max().unwrap_or(1);
    let descriptors = magvlaq_retrieval::Descriptors::new(&queries.data, queries.dim)?;
    let ranked = store.search(descriptors, k, &KnnConfig::default())?;
    let (report, collapse) = score(&ranked, &queries, &tiles, &store, ks, radius_m)?;
    let sensor_mass = crate::diagnostics::sensor_mass(model, view, cfg, setting.drop, SENSOR_MASS_QUERIES, device)?;
    let chance_recall_at = chance_recall(view, ks, radius_m)?.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    let diagnostics = Diagnostics { collapse, sensor_mass, chance_recall_at };
    Ok(Evaluation { setting, report, queries, tiles, ranked, diagnostics })
}

/// `eval` re-ranked with the CSLS hubness correction (`magvlaq_retrieval::hubness`): each
/// tile's penalty is the mean cosine to its `k_csls` nearest `reference` queries (held-out
/// ground descriptors of the same model, e.g. the validation split, never the evaluated
/// queries); recall and the collapse diagnostics are recomputed, the sensor mass kept.
/// Not part of MAG-VLAQ (which ranks by L2 alone): an evaluation option.
pub fn with_csls(
    eval: &Evaluation,
    reference: &Embeddings,
    k_csls: usize,
    ks: &[usize],
    radius_m: f64,
) -> Result<Evaluation> {
    let tiles = &eval.tiles;
    let queries = &eval.queries;
    let t = magvlaq_retrieval::Descriptors::new(&tiles.data, tiles.dim)?;
    let q = magvlaq_retrieval::Descriptors::new(&queries.data, queries.dim)?;
    let penalty = magvlaq_retrieval::csls_penalty(
        t,
        magvlaq_retrieval::Descriptors::new(&reference.data, reference.dim)?,
        k_csls,
    )?;
    let k = ks.iter().copied().max().unwrap_or(1);
    let ranked = magvlaq_retrieval::search_penalised(t, q, &penalty, k)?;
    let (report, collapse) = score(&ranked, queries, tiles, &tile_store(tiles)?, ks, radius_m)?;
    let diagnostics = Diagnostics { collapse, ..eval.diagnostics.clone() };
    Ok(Evaluation { report, ranked, diagnostics, ..eval.clone() })
}

/// The validation score used for model selection and the LR plateau: R@1 + R@5 + R@10
/// (the reference's selection metric, here on the validation split).
pub fn selection_score(report: &RecallReport) -> f64 {
    ["1", "5", "10"].iter().filter_map(|k| report.recall_at.get(k)).sum()
}

/// Recall@K (percent) of a random ranking of `view`'s tiles: for a query with p tiles
/// within `radius_m` among M, P(hit in the top K) = 1 - C(M - p, K) / C(M, K); queries
/// without a positive count as misses (as in the reports).
pub fn chance_recall(view: &SplitView, ks: &[usize], radius_m: f64) -> Result<Vec<(usize, f64)>> {
    let q_utm: Vec<[f64; 2]> = view.queries.iter().map(|q| q.utm).collect();
    let q_zones: Vec<_> = view.queries.iter().map(|q| q.zone).collect();
    let t_utm: Vec<[f64; 2]> = view.tiles.iter().map(|t| t.utm).collect();
    let t_zones: Vec<_> = view.tiles.iter().map(|t| t.zone).collect();
    let positives = magvlaq_retrieval::positives_within_radius_zoned(&q_utm, &q_zones, &t_utm, &t_zones, radius_m)?;
    Ok(chance_from_positives(&positives, view.tiles.len(), ks))
}

/// Chance Recall@K (percent) from each query's positive rows over `m` tiles.
pub fn chance_from_positives(positives: &[Vec<usize>], m: usize, ks: &[usize]) -> Vec<(usize, f64)> {
    let n = positives.len().max(1) as f64;
    ks.iter()
        .map(|&k| {
            let kk = k.min(m);
            let total: f64 = positives
                .iter()
                .map(|p| {
                    let p = p.len().min(m);
                    // C(M - p, K) / C(M, K) = prod_{i < K} (M - p - i) / (M - i); zero once M - p < K.
                    let miss: f64 =
                        (0..kk).map(|i| if m < p + i { 0.0 } else { (m - p - i) as f64 / (m - i) as f64 }).product();
                    1.0 - miss
                })
                .sum();
            (k, 100.0 * total / n)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::chance_from_positives;

    /// Brute force: the fraction of all orderings' top-K sets that hold a positive.
    fn brute(p: usize, m: usize, k: usize) -> f64 {
        let mut hit = 0usize;
        let mut all = 0usize;
        for mask in 0u32..(1 << m) {
            if mask.count_ones() as usize == k.min(m) {
                all += 1;
                if (0..p).any(|i| mask & (1 << i) != 0) {
                    hit += 1;
                }
            }
        }
        hit as f64 / all as f64
    }

    #[test]
    fn chance_matches_hand_values_and_brute_force() {
        // M = 4, one positive: top-1 1/4, top-2 1 - (3/4)(2/3) = 1/2.
        let r = chance_from_positives(&[vec![0]], 4, &[1, 2]);
        assert!((r[0].1 - 25.0).abs() < 1e-9 && (r[1].1 - 50.0).abs() < 1e-9, "{r:?}");
        // Queries without a positive are misses; K beyond M finds every positive.
        let r = chance_from_positives(&[vec![], vec![1, 2]], 3, &[5]);
        assert!((r[0].1 - 50.0).abs() < 1e-9, "{r:?}");
        for m in 1..8 {
            for p in 0..=m {
                for k in 1..=m {
                    let pos: Vec<usize> = (0..p).collect();
                    let got = chance_from_positives(&[pos], m, &[k])[0].1 / 100.0;
                    assert!((got - brute(p, m, k)).abs() < 1e-9, "m {m} p {p} k {k}");
                }
            }
        }
    }
}
