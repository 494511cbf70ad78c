//! The burn side of the fused CPU kernels (flex backend). The kernels themselves live in
//! `magvlaq-kernels` (plain f32 slices, no burn) and are re-exported here; this module
//! holds what needs burn: the autodiff operations with a hand-written backward (a whole
//! DINOv2 block, Utonia's patch attention, GeM pooling, row gathers), snapshots of burn
//! layers as dense kernels, and the grouped attention that falls back to burn's own on
//! other backends. Everything else trains through burn's differentiable operations.

pub use magvlaq_kernels::*;

pub mod autodiff;
pub mod dense;
pub mod gather;
pub mod gem_pool;
pub mod grouped;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;

/// Finds whether any float parameter keeps a gradient.
struct GradProbe(bool);

impl ModuleVisitor for GradProbe {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0 |= param.val().is_require_grad();
    }
}

/// Whether a module has a parameter that keeps its gradient (so its forward must build
/// the autodiff graph). False for every module on a device without autodiff.
pub fn needs_grad<M: Module>(module: &M) -> bool {
    let mut probe = GradProbe(false);
    module.visit(&mut probe);
    probe.0
}
