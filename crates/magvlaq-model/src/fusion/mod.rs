//! RGB-LiDAR fusion.

pub mod ode;

pub use ode::{OdeBlock, OdeFusion, OdeFusionConfig, OdeSolver};
