//! Adaptation of pretrained encoders: freezing, LoRA, adapters.

pub mod adapters;
pub mod lora;
pub mod mode;

pub use mode::AdaptMode;
