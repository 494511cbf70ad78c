//! Token encoders.

pub mod dinov2;
pub mod image;

pub use image::ImageEncoder;
