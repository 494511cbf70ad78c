//! The k-means start of the VLAQ queries (`head.vlaq.query_init = "kmeans"`, see
//! `magvlaq_model::aggregate::query_init` for why): before the first step of a fresh run,
//! the aggregator's input tokens of a seeded sample of training queries and tiles are
//! projected into query space, an equal share is taken from each token source (ground
//! image, LiDAR, aerial: LiDAR tokens outnumber the others twentyfold and would otherwise
//! own every centroid), and the queries become the k-means centroids of those rows.

use burn::tensor::Device;
use magvlaq_data::SplitView;
use magvlaq_model::aggregate::query_init::{kmeans, spread_rows, KMEANS_ITERS};
use magvlaq_model::aggregate::QueryInit;
use magvlaq_model::explain::{aerial_alpha_cached, ground_alpha_cached};
use magvlaq_model::lidar_cache::Scan;
use magvlaq_model::magvlaq::{BranchCaches, MagVlaq};

use crate::config::RunConfig;
use crate::error::{Result, TrainError};
use crate::sample::{rows_of, Sample};

/// Random stream of the sample.
const STREAM_QUERY_INIT: u64 = 12;
/// Training queries and tiles whose tokens are clustered.
pub const INIT_ITEMS: usize = 48;
/// Rows kept per token source.
pub const ROWS_PER_SOURCE: usize = 4096;

/// `model` with k-means queries when its config asks for them (unchanged otherwise).
/// `model` runs on `device` for the sample; the returned model keeps its parameters' ids.
pub fn init_queries(
    model: MagVlaq,
    cfg: &RunConfig,
    view: &SplitView,
    caches: Option<&mut BranchCaches>,
    device: &Device,
) -> Result<MagVlaq> {
    let Some(vlaq) = model.head.aggregator.vlaq() else { return Ok(model) };
    if cfg.model.head.vlaq.query_init != QueryInit::Kmeans {
        return Ok(model);
    }
    let rows = sample_rows(&model, cfg, view, caches, device)?;
    let centres = kmeans(&rows, vlaq.query_dim, vlaq.n_queries, KMEANS_ITERS, cfg.train.seed)?;
    let mut model = model;
    model.head.aggregator = model.head.aggregator.with_queries(&centres)?;
    Ok(model)
}

/// The rows k-means clusters: query-space projections `[M, D]` of the aggregator's input
/// tokens of a seeded sample of `view`, at most [`ROWS_PER_SOURCE`] per token source.
pub fn sample_rows(
    model: &MagVlaq,
    cfg: &RunConfig,
    view: &SplitView,
    mut caches: Option<&mut BranchCaches>,
    device: &Device,
) -> Result<Vec<f32>> {
    let vlaq =
        model.head.aggregator.vlaq().ok_or_else(|| TrainError::Config("k-means queries need a VLAQ head".into()))?;
    let dim = vlaq.query_dim;
    let sample = Sample::draw(cfg, view, STREAM_QUERY_INIT, INIT_ITEMS);
    let (mut image, mut lidar, mut aerial) = (Vec::new(), Vec::new(), Vec::new());
    for &q in &sample.queries {
        let (img, scan) = sample.ground_scan(view, q, model, caches.as_deref_mut(), device)?;
        let ga = ground_alpha_cached(model, img, scan.as_ref().map(Scan::as_ref), caches.as_deref_mut(), device)?;
        let [_, n, c] = ga.tokens.tokens.dims();
        let z = rows_of(vlaq.project_rows(ga.tokens.tokens.reshape([n, c]))?)?;
        let split = ga.tokens.n_image * dim;
        image.extend_from_slice(&z[..split]);
        lidar.extend_from_slice(&z[split..]);
    }
    for &t in &sample.tiles {
        for a in aerial_alpha_cached(model, &sample.tile(view, t, device)?, caches.as_deref_mut())? {
            let [_, n, c] = a.tokens.dims();
            aerial.extend(rows_of(vlaq.project_rows(a.tokens.reshape([n, c]))?)?);
        }
    }
    let mut rows = Vec::new();
    for source in [&image, &lidar, &aerial] {
        rows.extend(spread_rows(source, dim, ROWS_PER_SOURCE));
    }
    Ok(rows)
}
