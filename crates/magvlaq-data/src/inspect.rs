//! Statistics of a dataset root: counts per sequence and split, coverage (queries with no
//! tile within the test radius), extents.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magvlaq_geo::RadiusIndex;
use serde::{Deserialize, Serialize};

use crate::dataset::{DatasetConfig, SplitView};
use crate::error::{DataError, Result};
use crate::types::{DatasetKind, Split};

/// The test radius of the protocol: a tile within 25 m is a correct retrieval.
pub const COVERAGE_RADIUS_M: f64 = 25.0;

/// Bounding box in UTM metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Extent {
    pub min_e: f64,
    pub min_n: f64,
    pub max_e: f64,
    pub max_n: f64,
}

impl Extent {
    fn of(points: impl Iterator<Item = [f64; 2]>) -> Option<Self> {
        points.fold(None, |acc: Option<Extent>, p| {
            Some(match acc {
                None => Extent { min_e: p[0], min_n: p[1], max_e: p[0], max_n: p[1] },
                Some(e) => Extent {
                    min_e: e.min_e.min(p[0]),
                    min_n: e.min_n.min(p[1]),
                    max_e: e.max_e.max(p[0]),
                    max_n: e.max_n.max(p[1]),
                },
            })
        })
    }
}

/// Counts of one sequence (or nuScenes location) within a split.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SequenceStats {
    pub queries: usize,
    pub tiles: usize,
    /// Queries with no tile of the split within 25 m (they can never be retrieved).
    pub queries_without_tile: usize,
    /// Extents in the sequence's UTM zone.
    pub query_extent: Option<Extent>,
    pub tile_extent: Option<Extent>,
}

/// Statistics of one split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitStats {
    pub split: Split,
    pub queries: usize,
    pub tiles: usize,
    pub queries_without_tile: usize,
    pub sequences: BTreeMap<String, SequenceStats>,
}

/// A whole inspection.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InspectReport {
    pub dataset: DatasetKind,
    pub root: PathBuf,
    pub coverage_radius_m: f64,
    pub calibration: bool,
    /// Sequences found under the root but not read (KITTI360-AG: not among the paper's
    /// seven, see `KittiOptions::all_sequences`).
    #[serde(default)]
    pub skipped_sequences: Vec<String>,
    pub splits: Vec<SplitStats>,
}

/// Statistics of one opened split.
pub fn split_stats(view: &SplitView) -> Result<SplitStats> {
    let tile_pos = view.tile_utm();
    let zones: Vec<_> = view.tiles.iter().map(|t| t.zone).collect();
    let index =
        RadiusIndex::new_zoned(&tile_pos, &zones).map_err(|e| DataError::Geo { path: view.root.clone(), source: e })?;
    let qzones: Vec<_> = view.queries.iter().map(|q| q.zone).collect();
    let hits = index
        .radius_neighbours(&view.query_utm(), Some(&qzones), COVERAGE_RADIUS_M)
        .map_err(|e| DataError::Geo { path: view.root.clone(), source: e })?;
    let mut sequences: BTreeMap<String, SequenceStats> = BTreeMap::new();
    for (q, h) in view.queries.iter().zip(&hits) {
        let s = sequences.entry(q.sequence.clone()).or_default();
        s.queries += 1;
        s.queries_without_tile += usize::from(h.is_empty());
    }
    for t in &view.tiles {
        sequences.entry(t.sequence.clone()).or_default().tiles += 1;
    }
    for (name, s) in sequences.iter_mut() {
        s.query_extent = Extent::of(view.queries.iter().filter(|q| &q.sequence == name).map(|q| q.utm));
        s.tile_extent = Extent::of(view.tiles.iter().filter(|t| &t.sequence == name).map(|t| t.utm));
    }
    Ok(SplitStats {
        split: view.split,
        queries: view.queries.len(),
        tiles: view.tiles.len(),
        queries_without_tile: hits.iter().filter(|h| h.is_empty()).count(),
        sequences,
    })
}

/// Opens every split of a root and gathers their statistics, with the opened views
/// (for plotting).
pub fn inspect(kind: DatasetKind, root: &Path, config: &DatasetConfig) -> Result<(InspectReport, Vec<SplitView>)> {
    let mut splits = Vec::new();
    let mut views = Vec::new();
    for split in Split::ALL {
        let view = SplitView::open_allow_empty(kind, root, split, config)?;
        splits.push(split_stats(&view)?);
        views.push(view);
    }
    let calibration = views.iter().any(|v| v.calib.is_some());
    Ok((
        InspectReport {
            dataset: kind,
            root: root.to_path_buf(),
            coverage_radius_m: COVERAGE_RADIUS_M,
            calibration,
            skipped_sequences: views.first().map(|v| v.skipped_sequences.clone()).unwrap_or_default(),
            splits,
        },
        views,
    ))
}

/// Decodes every image and point file of a view (a deep check; slow on real data).
/// Returns the number of files checked.
pub fn deep_check(view: &SplitView) -> Result<usize> {
    use rayon::prelude::*;
    let q: usize = view
        .queries
        .par_iter()
        .map(|q| -> Result<usize> {
            for p in &q.images {
                crate::imageio::read_rgb(p)?;
            }
            crate::points::read_points(&q.lidar, q.point_format)?;
            Ok(q.images.len() + 1)
        })
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .sum();
    let t: usize = view
        .tiles
        .par_iter()
        .map(|t| -> Result<usize> {
            for (_, p) in &t.images {
                crate::imageio::read_rgb(p)?;
            }
            Ok(t.images.len())
        })
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .sum();
    Ok(q + t)
}
