//! The demo's hand-made row: `magvlaq_synth::baseline` (north-up LiDAR occupancy against
//! the road map's building outlines; no learning, the GNSS heading given) on the test
//! split, scored exactly like the models (exact k-NN, positives within the test radius).

use std::path::Path;

use anyhow::{Context, Result};
use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Modalities, Split, SplitConfig, SplitView};
use magvlaq_retrieval::{recall_from_positions, DescriptorStore, Descriptors, KnnConfig, RecallOptions, RecallReport};
use magvlaq_synth::baseline::{bev_query_descriptor, roadmap_tile_descriptor, BEV_GRID};
use rayon::prelude::*;

/// Field of the KITTI oxts line that holds the heading (yaw, rad).
const OXTS_YAW_FIELD: usize = 5;

/// The world's facts the baseline needs, from its `synth.json`.
struct WorldFacts {
    tile_extent_m: f64,
    sensor_height_m: f64,
}

fn world_facts(root: &Path) -> Result<WorldFacts> {
    let path = root.join("synth.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let num = |p: &str| {
        v.pointer(p)
            .and_then(serde_json::Value::as_f64)
            .with_context(|| format!("{}: no number at {p}", path.display()))
    };
    Ok(WorldFacts {
        tile_extent_m: num("/ground_resolution_m_per_px")? * num("/config/aerial/tile_px")?,
        sensor_height_m: num("/config/lidar/height_m")?,
    })
}

fn yaw_of(pose: &Path) -> Result<f64> {
    let text = std::fs::read_to_string(pose).with_context(|| format!("reading {}", pose.display()))?;
    text.split_whitespace()
        .nth(OXTS_YAW_FIELD)
        .and_then(|s| s.parse().ok())
        .with_context(|| format!("{}: no yaw in field {OXTS_YAW_FIELD}", pose.display()))
}

/// Recall of the hand-made baseline on the test split of a synthetic KITTI360-AG world.
pub fn bev_baseline(root: &Path, split: SplitConfig, ks: &[usize], radius_m: f64) -> Result<RecallReport> {
    let facts = world_facts(root)?;
    let cfg = DatasetConfig { maps: MapSelection::Roadmap, split, ..DatasetConfig::default() };
    let view = SplitView::open(DatasetKind::Kitti360Ag, root, Split::Test, &cfg)?;
    let dim = BEV_GRID * BEV_GRID;
    let tiles: Vec<Vec<f32>> = (0..view.tiles.len())
        .into_par_iter()
        .map(|i| {
            let t = view.load_tile(i)?;
            let img = t.images.first().map(|(_, im)| im).context("a tile without a road map")?;
            Ok(roadmap_tile_descriptor(img))
        })
        .collect::<Result<_>>()?;
    let queries: Vec<Vec<f32>> = (0..view.queries.len())
        .into_par_iter()
        .map(|i| {
            let obs = view.load_query(i, Modalities { camera: false, lidar: true })?;
            let pts = obs.points.context("a query without a LiDAR scan")?;
            let yaw = yaw_of(&view.queries[i].pose_source)?;
            Ok(bev_query_descriptor(&pts.xyz, facts.sensor_height_m, yaw, facts.tile_extent_m))
        })
        .collect::<Result<_>>()?;
    let store = DescriptorStore::with_zones(
        dim,
        tiles.concat(),
        view.tiles.iter().map(|t| t.name.clone()).collect(),
        view.tiles.iter().map(|t| t.utm).collect(),
        view.tiles.iter().map(|t| t.zone).collect(),
    )?;
    let q = queries.concat();
    let k = ks.iter().copied().max().unwrap_or(1);
    let ranked = store.search(Descriptors::new(&q, dim)?, k, &KnnConfig::default())?;
    let utm: Vec<[f64; 2]> = view.queries.iter().map(|q| q.utm).collect();
    let zones: Vec<_> = view.queries.iter().map(|q| q.zone).collect();
    let options = RecallOptions { ks: ks.to_vec(), ..RecallOptions::default() };
    Ok(recall_from_positions(&ranked.indices, &utm, Some(&zones), &store, radius_m, &options)?)
}
