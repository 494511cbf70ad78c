//! Utonia (Point Transformer V3 "mode 3", encoder only), the LiDAR encoder of MAG-VLAQ,
//! in pure Rust (REFERENCE section 4): serialisation along z / Hilbert curves, patch
//! attention with a 3D RoPE, submanifold sparse convolution as the positional encoding,
//! grid pooling between stages.
//!
//! Flow: [`UtoniaBatch::new`] batches `magvlaq_data::lidar::UtoniaInput`s and computes the
//! geometry of every stage (no gradient); [`Utonia::forward`] runs the network on it and
//! returns the features of the chosen stages; [`UtoniaEncoder`] adds an adaptation mode
//! that runs the frozen stages without a graph.

pub mod attention;
pub mod block;
pub mod clusters;
pub mod config;
pub mod drop_path;
pub mod encoder;
pub mod fast;
pub mod geometry;
pub mod model;
pub mod neighbours;
pub mod patches;
pub mod pooling;
pub mod rope;
pub mod serialize;
pub mod sparse_conv;
pub mod weights;

pub use config::{CurveOrder, UtoniaConfig, UtoniaPreset, MAGVLAQ_OUT_STAGES};
pub use drop_path::DropPathDraw;
pub use encoder::{UtoniaAdapt, UtoniaEncoder};
pub use geometry::{StageGeometry, UtoniaBatch};
pub use model::{StageOutput, Utonia};
pub use patches::PatchRule;
pub use serialize::Curve;
pub use weights::load_utonia;
