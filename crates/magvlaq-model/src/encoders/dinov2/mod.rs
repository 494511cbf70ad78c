//! DINOv2 (ViT-S/B/L/G with patch 14, optional registers), written for burn.

pub mod bicubic;
pub mod block;
pub mod config;
pub mod embed;
pub mod fast;
pub mod model;
pub mod train_op;

pub use config::{Dinov2Config, Dinov2Preset, FfnKind, FinalNorm, PosInterpolation, PosResize};
pub use model::{Dinov2, FastBlocks};

/// Token layout of one input size: `prefix` CLS/register tokens, then an `h x w` patch grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TokenGrid {
    /// CLS + register tokens.
    pub prefix: usize,
    /// Patch rows.
    pub h: usize,
    /// Patch columns.
    pub w: usize,
}

impl TokenGrid {
    /// All tokens.
    pub fn tokens(&self) -> usize {
        self.prefix + self.h * self.w
    }
}
