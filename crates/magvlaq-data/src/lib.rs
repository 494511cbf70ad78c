//! magvlaq-data: files on disk -> validated samples.
//!
//! - [`kitti360`] and [`nuscenes`]: the KITTI360-AG and nuScenes-AG layouts, read as the
//!   AGPlace / MAG-VLAQ loaders read them, with errors that name the file at fault.
//! - [`split`]: the 85/15 split, train downsampling and the validation carve-out.
//! - [`dataset`]: one split as query / tile records, and loading of their contents.
//! - [`inspect`]: counts, extents and coverage statistics of a root.
//! - [`points`], [`imageio`], [`oxts`], [`calib`], [`tiles`]: the file formats;
//!   [`nuscenes_camera`]: where a nuScenes LiDAR point lands in each camera.
//! - [`fixtures`]: tiny, valid dataset trees written from code, for tests.

// Small fixed-size matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

pub mod atomic;
pub mod calib;
pub mod dataset;
pub mod error;
pub mod fixtures;
mod fsutil;
pub mod imageio;
pub mod inspect;
pub mod kitti360;
pub mod lidar;
pub mod nuscenes;
pub mod nuscenes_camera;
pub mod oxts;
pub mod points;
pub mod rng;
pub mod split;
pub mod tiles;
pub mod types;

pub use dataset::{AerialTile, DatasetConfig, GroundObservation, Modalities, SplitView};
pub use error::{DataError, Result};
pub use points::PointCloud;
pub use split::SplitConfig;
pub use types::{DatasetKind, MapSelection, MapType, PointFormat, QueryRecord, Split, TileRecord};
