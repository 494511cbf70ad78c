//! Localisation: one ground query (camera image and/or LiDAR scan) -> the top-k aerial
//! tiles of an index and a position estimate. [`Localizer`] holds the model and the
//! index; `magvlaq localize` and `magvlaq serve` are thin shells around it, and
//! [`build`] makes the index (`magvlaq index build`).
//!
//! ```no_run
//! use magvlaq_localize::{Localizer, LocalizerOptions, QueryInput};
//! // No weights resolver: the checkpoint must hold every tensor (`train.compact_checkpoints
//! // = false`); the CLI passes one that finds pretrained files in the weights cache.
//! let loc = Localizer::load("index".as_ref(), "runs/a".as_ref(), None, LocalizerOptions::default())?;
//! let query = QueryInput { images: vec![image::open("q.png").unwrap().to_rgb8()], points: None, heading: None };
//! let answer = loc.localize(&query, 10)?;
//! println!("{:.1} {:.1}", answer.estimate.east, answer.estimate.north);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod build;
pub mod error;
mod estimate;
pub mod evaluate;
mod model;
mod types;

use std::path::Path;
use std::time::Instant;

use burn::tensor::Device;
use magvlaq_data::calib::Kitti360Calib;
use magvlaq_data::imageio::hconcat;
use magvlaq_data::lidar::UtoniaInputConfig;
use magvlaq_geo::{utm_to_latlon, Utm};
use magvlaq_model::embed::{colour_from_camera, scan_input};
use magvlaq_model::encoders::FrozenPrecision;
use magvlaq_model::magvlaq::WeightsResolver;
use magvlaq_retrieval::index::{zone_label, Index, SearchMode};
use magvlaq_retrieval::Descriptors;

pub use estimate::{estimate_position, DEFAULT_CONSENSUS_RADIUS_M, DEFAULT_WEIGHT_TEMPERATURE};
pub use model::{checkpoint_stamp, model_hash, resolve_checkpoint, TrainedModel};
pub use types::{
    DecodeLimits, Hit, Localization, LocalizeError, PositionEstimate, QueryInput, Timing, DEFAULT_MAX_IMAGES,
    DEFAULT_MAX_PIXELS,
};

pub use crate::error::{Error, Result};

/// Largest k a query may ask for.
pub const MAX_K: usize = 1000;

/// How the camera that took the query images relates to the LiDAR.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CameraModel {
    /// The rectified perspective camera 00 (KITTI-360 `image_00`).
    #[default]
    Perspective,
    /// The fisheye pair 02 | 03, given as one side-by-side image or two images.
    FisheyePair,
}

/// Settings of a localiser.
#[derive(Debug, Clone)]
pub struct LocalizerOptions {
    pub search: SearchMode,
    /// HNSW search breadth (None: the index's default).
    pub ef: Option<usize>,
    pub consensus_radius_m: f64,
    pub weight_temperature: f64,
    /// Calibration used to colour the points from the camera; without it the RGB
    /// channels are zeros (as for a failed camera).
    pub calib: Option<Kitti360Calib>,
    pub camera: CameraModel,
    /// Sampling and channels; the voxel size is always the model's (`lidar.voxel_m`).
    pub lidar: UtoniaInputConfig,
    /// The frozen encoders' arithmetic, applied by [`Localizer::load`] (None: the
    /// checkpoint config's).
    pub frozen_precision: Option<FrozenPrecision>,
}

impl Default for LocalizerOptions {
    fn default() -> Self {
        Self {
            search: SearchMode::Auto,
            ef: None,
            consensus_radius_m: DEFAULT_CONSENSUS_RADIUS_M,
            weight_temperature: DEFAULT_WEIGHT_TEMPERATURE,
            calib: None,
            camera: CameraModel::Perspective,
            lidar: UtoniaInputConfig::default(),
            frozen_precision: None,
        }
    }
}

/// A model and the aerial index it built, ready to answer ground queries.
pub struct Localizer {
    model: TrainedModel,
    index: Index,
    opts: LocalizerOptions,
}

impl Localizer {
    /// Opens (and verifies) the index, refuses a checkpoint of another model before
    /// loading it, then loads the model (`resolve`: see [`TrainedModel::load`]) with
    /// `opts.frozen_precision` applied.
    pub fn load(
        index: &Path,
        checkpoint: &Path,
        resolve: Option<WeightsResolver<'_>>,
        opts: LocalizerOptions,
    ) -> Result<Self> {
        let index = Index::open(index)?;
        let (_, stamp) = checkpoint_stamp(checkpoint)?;
        index.require_model(&stamp.hash)?;
        let mut model = TrainedModel::load(checkpoint, resolve, &Device::flex())?;
        if let Some(precision) = opts.frozen_precision {
            model = model.with_frozen_precision(precision);
        }
        Self::new(model, index, opts)
    }

    /// A localiser from a loaded model and index; refuses a model the index was not
    /// built with, or one of another descriptor size.
    pub fn new(model: TrainedModel, index: Index, opts: LocalizerOptions) -> Result<Self> {
        index.require_model(&model.stamp.hash)?;
        if model.config.head.descriptor_dim != index.dim() {
            return Err(Error::Invalid(format!(
                "the model makes {}-d descriptors, the index {} holds {}-d ones",
                model.config.head.descriptor_dim,
                index.dir().display(),
                index.dim()
            )));
        }
        Ok(Self { model, index, opts })
    }

    pub fn index(&self) -> &Index {
        &self.index
    }
    pub fn model(&self) -> &TrainedModel {
        &self.model
    }
    pub fn options(&self) -> &LocalizerOptions {
        &self.opts
    }

    /// The ground descriptor of a query: `[D]`, L2-normalised.
    pub fn embed(&self, query: &QueryInput) -> std::result::Result<Vec<f32>, LocalizeError> {
        query.check()?;
        let cfg = &self.model.config;
        let device = &self.model.device;
        let internal = |e: magvlaq_model::ModelError| LocalizeError::Internal(e.to_string());
        let panels = cfg.image.panels;
        if panels > 1 && !query.images.is_empty() && query.images.len() != panels {
            return Err(LocalizeError::bad(
                "images",
                format!(
                    "this model resizes {panels} camera images one by one (image.panels); got {}",
                    query.images.len()
                ),
            ));
        }
        let image = match query.images.len() {
            0 => None,
            1 => Some(query.images[0].clone()),
            _ => Some(hconcat(&query.images)),
        };
        let clouds = match &query.points {
            None => None,
            Some(xyz) => {
                let colours = match (&self.opts.calib, &image) {
                    (Some(calib), Some(img)) => Some(
                        colour_from_camera(xyz, img, calib, self.opts.camera == CameraModel::FisheyePair)
                            .map_err(|e| LocalizeError::bad("points", e.to_string()))?,
                    ),
                    _ => None,
                };
                let lidar_cfg = self.model.config.lidar.input_config(self.opts.lidar);
                let heading = query.heading.ok_or(
                    "this model reads north-up scans: give the vehicle heading with the scan \
                     (rad, east = 0, counter-clockwise)",
                );
                let input = scan_input(xyz, colours.as_deref(), heading, &lidar_cfg)
                    .map_err(|e| LocalizeError::bad("points", e.to_string()))?;
                Some(vec![input])
            }
        };
        let images = match &image {
            Some(img) => {
                let pre = cfg.image.preprocess();
                Some(pre.batch(std::slice::from_ref(img), device).map_err(internal)?)
            }
            None => None,
        };
        let out = self.model.model.ground(images, clouds.as_deref(), device).map_err(internal)?;
        out.descriptor.into_data().try_to_vec::<f32>().map_err(|e| LocalizeError::Internal(format!("readback: {e:?}")))
    }

    /// The top-`k` tiles of a query and the position estimate.
    pub fn localize(&self, query: &QueryInput, k: usize) -> std::result::Result<Localization, LocalizeError> {
        if k == 0 || k > MAX_K {
            return Err(LocalizeError::bad("k", format!("{k} is not in 1..={MAX_K}")));
        }
        let t0 = Instant::now();
        let desc = self.embed(query)?;
        let embed_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let q = Descriptors::new(&desc, self.index.dim()).map_err(|e| LocalizeError::Internal(e.to_string()))?;
        let (found, kind) = self
            .index
            .search_with(q, k, self.opts.search, self.opts.ef)
            .map_err(|e| LocalizeError::Internal(e.to_string()))?;
        let search_ms = t1.elapsed().as_secs_f64() * 1e3;
        let tiles = self.index.tiles();
        let hits: Vec<Hit> = found.indices[0]
            .iter()
            .zip(&found.distances[0])
            .enumerate()
            .map(|(i, (&row, &distance))| {
                let t = &tiles[row];
                Hit {
                    rank: i + 1,
                    row,
                    id: t.id.clone(),
                    east: t.east,
                    north: t.north,
                    zone: zone_label(&t.zone),
                    lat: t.lat,
                    lon: t.lon,
                    distance,
                }
            })
            .collect();
        let (east, north, support, spread_m) =
            estimate_position(&hits, self.opts.consensus_radius_m, self.opts.weight_temperature)
                .ok_or_else(|| LocalizeError::Internal("the index is empty".into()))?;
        let zone = tiles[hits[0].row].zone;
        let ll = utm_to_latlon(&Utm { easting: east, northing: north, zone })
            .map_err(|e| LocalizeError::Internal(format!("estimate to lat/lon: {e}")))?;
        Ok(Localization {
            estimate: PositionEstimate {
                east,
                north,
                zone: zone_label(&zone),
                lat: ll.lat,
                lon: ll.lon,
                support,
                spread_m,
            },
            hits,
            search: kind.as_str().to_string(),
            camera: !query.images.is_empty(),
            lidar: query.points.is_some(),
            timing: Timing { embed_ms, search_ms },
        })
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn localizer_can_be_shared_between_threads() {
        fn shared<T: Send + Sync>() {}
        shared::<super::Localizer>();
    }
}
