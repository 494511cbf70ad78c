//! MAG-VLAQ burn modules: the DINOv2 image encoder, its adaptation modes and
//! frozen-prefix cache, and weight import (safetensors, torch `.pth`, ONNX).

pub mod adapt;
pub mod cache;
pub mod encoders;
pub mod error;
pub mod weights;

pub use burn;
pub use error::{ModelError, Result};
