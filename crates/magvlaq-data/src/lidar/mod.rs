//! LiDAR preprocessing for the Utonia encoder (REFERENCE section 4), as plain arrays:
//!
//! - [`normals`]: PCA normals over k = 30 neighbours, oriented toward the sensor.
//! - [`colour`]: per-point RGB from the ground camera through the calibration.
//! - [`grid`]: scale by 0.2 and grid-sample at 0.01 (5 cm voxels), one point per voxel.
//! - [`features`]: the 9 input channels (scaled xyz, RGB, normals); a missing channel
//!   group is zeros, as in the reference.

pub mod augment;
pub mod colour;
pub mod eigen;
pub mod features;
pub mod grid;
pub mod normals;

pub use features::{utonia_input, UtoniaInput, UtoniaInputConfig};
pub use grid::{grid_sample, grid_sample_voxel, GridSampleMode, GridSampled, UTONIA_VOXEL_M};
