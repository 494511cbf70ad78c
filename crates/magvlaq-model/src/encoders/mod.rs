//! Token encoders.

pub mod dinov2;
pub mod image;
pub mod utonia;

pub use image::ImageEncoder;
