//! MAG-VLAQ burn modules: the DINOv2 image encoder, its adaptation modes and
//! frozen-prefix cache, and weight import (safetensors, torch `.pth`, ONNX).

pub mod adapt;
pub mod aggregate;
pub mod cache;
pub mod checkpoint;
pub mod config;
pub mod encoders;
pub mod embed;
pub mod error;
pub mod fusion;
pub mod head;
pub mod init;
pub mod magvlaq;
pub mod ops;
pub mod preprocess;
pub mod weights;

pub use burn;
pub use error::{ModelError, Result};
