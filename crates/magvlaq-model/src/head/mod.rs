//! The MAG-VLAQ head (REFERENCE 2): projectors per modality and scale, Neural-ODE fusion,
//! the aggregator, and the descriptors both branches and the losses need. The encoders
//! (DINOv2, Utonia) feed it tokens; it never sees pixels or points.
//!
//! - Ground: LN(proj(image tokens of the last scale)) ++ LN(proj(LiDAR tokens of the last
//!   stage)) -> aggregator, with the queries shifted by DeltaQ(e_fuse) for ODE-C VLAQ.
//! - Aerial: per map type proj -> LN -> aggregator with the shared queries -> mean -> L2.
//! - Modality-only ground descriptors (for the distance-consistency loss): GeM pooling of
//!   each modality's last-scale tokens, as the reference's image / voxel pooling heads.
//!
//! - With `head.standardise_inputs` every encoder feature is first standardised per
//!   channel with fixed training statistics ([`InputNorm`]).
//! - With `head.lidar_position_octaves` the LiDAR features gain Fourier features of
//!   their horizontal positions before the projector ([`positions`]).
//!
//! A missing modality (sensor failure) contributes no tokens and no fusion term.

pub mod aggregator;
pub mod config;
pub mod input_norm;
pub mod model;
pub mod positions;
pub mod tokens;

pub use aggregator::Aggregator;
pub use config::{AggregatorKind, HeadConfig};
pub use input_norm::InputNorm;
pub use model::{GroundOutput, MagVlaqHead};
pub use tokens::PointTokens;
