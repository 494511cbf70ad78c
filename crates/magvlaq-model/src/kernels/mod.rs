//! Fused CPU kernels (flex backend). For inference (no gradient to track): attention,
//! dense layers through `gemm` with their bias folded in, row-parallel LayerNorm and GELU;
//! the encoders use them when neither the input nor the parameters of a block need a
//! gradient. For training: backward pieces (`grad`) and the plumbing (`autodiff`) of the
//! operations with a hand-written backward (a whole DINOv2 block, Utonia's patch
//! attention); everything else trains through burn's differentiable operations.

#[macro_use]
mod simd;
pub mod attention;
pub mod autodiff;
pub mod dense;
pub mod gather;
pub mod gem_pool;
mod gemm;
pub mod grad;
pub mod grouped;

pub use attention::{patch_attention, patch_attention_into, patch_attention_with, Kernel};

/// The code path each fused kernel family takes on this CPU (for `magvlaq doctor` and bug
/// reports): (family, path).
pub fn paths() -> Vec<(&'static str, &'static str)> {
    let rows = match simd::isa() {
        simd::Isa::Avx512 => "avx512 (16 lanes)",
        simd::Isa::Avx2 => "avx2+fma (8 lanes)",
        simd::Isa::Baseline => "portable",
    };
    vec![("row operations (LayerNorm, GELU, softmax)", rows), ("attention", attention::path_name())]
}

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;

/// A raw output pointer shared by parallel tasks that write disjoint parts of one buffer
/// (each kernel using it states why its parts are disjoint).
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(*mut f32);
// SAFETY: users write disjoint elements only (see each use).
unsafe impl Send for SharedMut {}
// SAFETY: as above.
unsafe impl Sync for SharedMut {}

impl SharedMut {
    pub(crate) fn new(buffer: &mut [f32]) -> Self {
        Self(buffer.as_mut_ptr())
    }

    /// From a raw pointer (a buffer's spare capacity that the tasks fill).
    pub(crate) fn from_ptr(ptr: *mut f32) -> Self {
        Self(ptr)
    }

    /// The pointer (a method, so closures capture the whole Send + Sync wrapper).
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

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

/// `dst[i] += src[i]`, parallel.
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
    use rayon::prelude::*;
    const TASK: usize = 16 * 1024;
    dst.par_chunks_mut(TASK).zip(src.par_chunks(TASK)).for_each(|(d, s)| {
        for (a, b) in d.iter_mut().zip(s) {
            *a += b;
        }
    });
}

/// `n` values written by `fill` into fresh, uninitialised memory: the large outputs of
/// the training kernels skip the zero-fill pass that `vec![0; n]` would spend on them.
///
/// # Safety
/// `fill` writes every element of the slice it is given.
pub(crate) unsafe fn fresh(n: usize, fill: impl FnOnce(&mut [std::mem::MaybeUninit<f32>])) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    fill(&mut out.spare_capacity_mut()[..n]);
    // SAFETY: the caller's `fill` initialised all n values.
    unsafe { out.set_len(n) };
    out
}

/// `a + b` elementwise, into a fresh buffer.
pub fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
    use rayon::prelude::*;
    const TASK: usize = 16 * 1024;
    assert_eq!(a.len(), b.len(), "add: operands differ in length");
    // SAFETY: the chunks of out, a and b pair up one to one (equal lengths, equal chunk
    // size) and each inner loop writes its whole chunk.
    unsafe {
        fresh(a.len(), |out| {
            out.par_chunks_mut(TASK).zip(a.par_chunks(TASK)).zip(b.par_chunks(TASK)).for_each(|((o, x), y)| {
                for ((o, &x), &y) in o.iter_mut().zip(x).zip(y) {
                    o.write(x + y);
                }
            })
        })
    }
}

/// Rows `index` of `x` (rows of `c` values), in that order. x: [N, C] -> [len(index), C]
pub fn gather_rows(x: &[f32], c: usize, index: &[usize]) -> Vec<f32> {
    let mut out = Vec::new();
    gather_rows_into(x, c, index, &mut out);
    out
}

/// As [`gather_rows`], into `out` (resized, every value overwritten).
pub fn gather_rows_into(x: &[f32], c: usize, index: &[usize], out: &mut Vec<f32>) {
    use rayon::prelude::*;
    const TASK_ROWS: usize = 256;
    dense::sized(out, index.len() * c);
    out.par_chunks_mut(TASK_ROWS * c).zip(index.par_chunks(TASK_ROWS)).for_each(|(o, idx)| {
        for (row, &i) in o.chunks_exact_mut(c).zip(idx) {
            row.copy_from_slice(&x[i * c..(i + 1) * c]);
        }
    });
}
