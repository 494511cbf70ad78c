//! magvlaq-synth: a procedural aerial-ground world written as KITTI360-AG or nuScenes-AG.
//!
//! A car drives through a generated city (jittered street grid with diagonal avenues,
//! lane markings, sidewalks, building blocks with correlated facade and roof colours,
//! trees, parked cars, parks). Its forward camera, side fisheyes and 64-beam LiDAR are
//! ray-cast against the same geometry (a BVH over boxes, cylinders and ellipsoids,
//! parallel with rayon); satellite and road-map tiles show the same places from above;
//! oxts records carry noisy lat/lon in UTM zone 32 North (Karlsruhe).
//!
//! - [`generate`]: write a tree for a [`SynthConfig`] (see [`SynthConfig::preset`] and
//!   [`SynthConfig::preset_for`]) in its [`Layout`]: [`layout_kitti`] (KITTI360-AG, UTM 32U)
//!   or [`layout_nuscenes`] (devkit tables, six cameras, LIDAR_TOP, per-version and
//!   per-location tiles at the Singapore and Boston map origins; test drives are separate
//!   areas from the trainval drives).
//! - [`write_preview`]: a contact sheet of a written tree (camera, LiDAR bird's-eye view,
//!   satellite and road-map tile per row).
//! - [`World`]: one sequence's geometry, for tests and tools that need the ground truth.
//!
//! Same config and seed give byte-identical files.

pub mod aerial;
pub mod baseline;
pub mod bvh;
pub mod calib;
pub mod camera;
pub mod city;
pub mod color;
pub mod config;
pub mod error;
pub mod ground;
pub mod io;
pub mod layout_kitti;
pub mod layout_nuscenes;
pub mod lidar;
pub mod math;
pub mod noise;
pub mod oxts;
pub mod presets;
pub mod preview;
pub mod raycast;
pub mod rig;
pub mod rng;
pub mod roads;
pub mod shading;
pub mod trajectory;
pub mod world;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use config::{
    AerialConfig, CameraConfig, CityConfig, GnssConfig, Layout, LidarConfig, NuscenesConfig, OriginConfig, SynthConfig,
    TrajectoryConfig,
};
pub use error::SynthError;
pub use presets::Preset;
pub use preview::write_preview;
pub use world::{HitKind, World};

/// The generator's stage, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Stage {
    /// Building the worlds (streets, routes, cities).
    World,
    /// Rendering frames (LiDAR, cameras, oxts).
    Frames,
    /// Rendering aerial tiles.
    Tiles,
    /// Finished.
    Done,
}

/// A progress report: `done` of `total` work items (frames + tiles over all sequences).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    pub stage: Stage,
    pub sequence: usize,
    pub done: usize,
    pub total: usize,
}

/// What was written for one sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceSummary {
    pub name: String,
    pub frames: usize,
    pub tiles: usize,
    pub buildings: usize,
    pub primitives: usize,
    /// Mean LiDAR points per written scan.
    pub mean_points: f64,
    pub origin_easting: f64,
    pub origin_northing: f64,
    pub path_length_m: f64,
    /// nuScenes-AG only: location, zone and the trainval / test drives of this sequence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nuscenes: Option<layout_nuscenes::NuscenesSequence>,
}

/// What [`generate`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthSummary {
    pub root: PathBuf,
    pub ground_resolution_m_per_px: f64,
    pub sequences: Vec<SequenceSummary>,
}

impl SynthSummary {
    /// Frames over all sequences.
    pub fn frames(&self) -> usize {
        self.sequences.iter().map(|s| s.frames).sum()
    }
    /// Tiles over all sequences.
    pub fn tiles(&self) -> usize {
        self.sequences.iter().map(|s| s.tiles).sum()
    }
}

/// Generates a synthetic world under `out` in the config's layout.
///
/// `out` must be missing, empty, or a previous output of this generator (its layout
/// folders are then replaced). `progress` is called from the calling thread.
pub fn generate(config: &SynthConfig, out: &Path, progress: &dyn Fn(Progress)) -> Result<SynthSummary, SynthError> {
    match config.layout {
        Layout::Kitti360Ag => layout_kitti::generate(config, out, progress),
        Layout::NuscenesAg => layout_nuscenes::generate(config, out, progress),
    }
}
