//! MAG-VLAQ burn modules: the DINOv2 and Utonia encoders, adaptation modes and the
//! frozen-prefix cache, Neural-ODE fusion, the aggregators (GeM, BoQ, VLAQ, ODE-C VLAQ),
//! the MAG-VLAQ head and whole model, checkpoints, configs, split embedding, and weight
//! import (safetensors, torch `.pth`, ONNX).

pub mod adapt;
pub mod aggregate;
pub mod cache;
pub mod checkpoint;
pub mod config;
pub mod embed;
pub mod encoders;
pub mod error;
pub mod explain;
pub mod fusion;
pub mod head;
pub mod init;
pub mod kernels;
pub mod lidar_cache;
pub mod magvlaq;
pub mod memory;
pub mod ops;
pub mod params;
pub mod preprocess;
pub mod scan_source;
pub mod trained;
pub mod weights;

pub use burn;
pub use error::{ModelError, Result};
