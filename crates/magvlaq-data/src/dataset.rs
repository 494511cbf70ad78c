//! One split of a dataset: its queries and tiles, and loading of their contents.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::calib::Kitti360Calib;
use crate::error::{DataError, Result};
use crate::imageio::{read_rgb, RgbImage};
use crate::kitti360::{self, KittiOptions};
use crate::nuscenes::{self, NuscenesOptions};
use crate::points::{read_points, PointCloud};
use crate::split::SplitConfig;
use crate::types::{DatasetKind, MapSelection, MapType, QueryRecord, Split, TileRecord};

/// Everything that decides what a split holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    pub maps: MapSelection,
    pub split: SplitConfig,
    pub kitti: KittiOptions,
    pub nuscenes: NuscenesOptions,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self {
            maps: MapSelection::Satellite,
            split: SplitConfig::default(),
            kitti: KittiOptions::default(),
            nuscenes: NuscenesOptions::default(),
        }
    }
}

/// A ground observation: camera images (reference order), LiDAR (None when the sensor
/// failed or is not used), calibration, position. A missing modality is `None`, never a
/// zero-filled placeholder.
#[derive(Debug, Clone)]
pub struct GroundObservation {
    pub images: Vec<RgbImage>,
    pub points: Option<PointCloud>,
    pub calib: Option<Kitti360Calib>,
    pub utm: [f64; 2],
}

/// An aerial tile: one image per selected map type.
#[derive(Debug, Clone)]
pub struct AerialTile {
    pub images: Vec<(MapType, RgbImage)>,
    pub utm: [f64; 2],
}

/// Which modalities to load for a query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Modalities {
    pub camera: bool,
    pub lidar: bool,
}

impl Modalities {
    pub const ALL: Modalities = Modalities { camera: true, lidar: true };
}

/// One split of a dataset root.
#[derive(Debug, Clone)]
pub struct SplitView {
    pub kind: DatasetKind,
    pub root: PathBuf,
    pub split: Split,
    pub maps: MapSelection,
    pub queries: Vec<QueryRecord>,
    pub tiles: Vec<TileRecord>,
    pub calib: Option<Kitti360Calib>,
    /// Sequences under the root this view leaves out (KITTI360-AG: not among the paper's
    /// seven; see [`KittiOptions::all_sequences`]); callers should say so.
    pub skipped_sequences: Vec<String>,
}

impl SplitView {
    /// Opens and validates one split; an empty split (no queries or no tiles) is an error.
    pub fn open(kind: DatasetKind, root: &Path, split: Split, config: &DatasetConfig) -> Result<Self> {
        let view = Self::open_allow_empty(kind, root, split, config)?;
        if view.queries.is_empty() || view.tiles.is_empty() {
            return Err(DataError::EmptySplit {
                split: split.to_string(),
                root: root.to_path_buf(),
                detail: format!("{} queries and {} tiles", view.queries.len(), view.tiles.len()),
            });
        }
        Ok(view)
    }

    /// Opens one split, which may be empty (inspection of a whole root).
    pub fn open_allow_empty(kind: DatasetKind, root: &Path, split: Split, config: &DatasetConfig) -> Result<Self> {
        if !root.is_dir() {
            return Err(DataError::MissingDir { path: root.to_path_buf(), hint: "dataset root".into() });
        }
        let (queries, tiles, calib, skipped_sequences) = match kind {
            DatasetKind::Kitti360Ag => {
                let s = kitti360::read_split(root, split, config.maps, &config.split, &config.kitti)?;
                (s.queries, s.tiles, kitti360::read_calibration(root)?, s.skipped_sequences)
            }
            DatasetKind::NuscenesAg => {
                let (q, t) = nuscenes::read_split(root, split, config.maps, &config.split, &config.nuscenes)?;
                (q, t, None, Vec::new())
            }
        };
        Ok(Self { kind, root: root.to_path_buf(), split, maps: config.maps, queries, tiles, calib, skipped_sequences })
    }

    /// Query positions `[N][e, n]`.
    pub fn query_utm(&self) -> Vec<[f64; 2]> {
        self.queries.iter().map(|q| q.utm).collect()
    }

    /// Tile positions `[M][e, n]`.
    pub fn tile_utm(&self) -> Vec<[f64; 2]> {
        self.tiles.iter().map(|t| t.utm).collect()
    }

    /// Loads query `i` with the chosen modalities. Images are in reference order
    /// (nuScenes: six views, concatenate with [`crate::imageio::hconcat`] if wanted).
    pub fn load_query(&self, i: usize, modalities: Modalities) -> Result<GroundObservation> {
        let q = self
            .queries
            .get(i)
            .ok_or_else(|| DataError::BadConfig(format!("query {i} out of range ({})", self.queries.len())))?;
        let images = if modalities.camera {
            q.images.iter().map(|p| read_rgb(p)).collect::<Result<Vec<_>>>()?
        } else {
            Vec::new()
        };
        let points = if modalities.lidar { Some(read_points(&q.lidar, q.point_format)?) } else { None };
        Ok(GroundObservation { images, points, calib: self.calib.clone(), utm: q.utm })
    }

    /// Loads tile `i` (every selected map type).
    pub fn load_tile(&self, i: usize) -> Result<AerialTile> {
        let t = self
            .tiles
            .get(i)
            .ok_or_else(|| DataError::BadConfig(format!("tile {i} out of range ({})", self.tiles.len())))?;
        let images = t.images.iter().map(|(m, p)| Ok((*m, read_rgb(p)?))).collect::<Result<Vec<_>>>()?;
        Ok(AerialTile { images, utm: t.utm })
    }
}
