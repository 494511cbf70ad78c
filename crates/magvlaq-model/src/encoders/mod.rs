//! Token encoders.

pub mod dinov2;
pub mod image;
pub mod precision;
pub mod utonia;

pub use image::ImageEncoder;
pub use precision::FrozenPrecision;
