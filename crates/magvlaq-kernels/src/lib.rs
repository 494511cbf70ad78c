//! magvlaq's CPU kernels, on plain row-major `f32` slices: no tensor library below this
//! line. The model crate wraps them in burn operations (autodiff, `DenseLinear` snapshots
//! of burn layers); the retrieval crate runs its exact k-NN on them.
//!
//! - [`cpu`]: the one feature probe every kernel dispatches on (AVX-512, AVX2 + FMA,
//!   portable), and the feature list `magvlaq doctor` prints.
//! - [`gemm`]: strided matrix views over the `gemm` crate, split into column strips per
//!   thread for large products; the inner products of a k-NN block.
//! - [`attention`]: fused multi-head attention over equal-length groups of rows
//!   ([`attention::PatchGroup`]), AVX-512 / AVX2 + FMA / portable.
//! - [`grad`]: the backward pieces of training (attention, LayerNorm, GELU, products).
//! - [`rows`]: row operations (LayerNorm, exact GELU, SiLU gate, column scaling) and the
//!   dense layer [`rows::DenseLinear`].
//! - [`knn`]: register-tiled dot blocks of queries against database rows (f32 and f16).
//! - [`bf16`]: bf16 matrix products for frozen inference (AVX512-BF16, or emulated).
//! - [`packed`]: f32 products against a weight packed once (frozen layers, AVX2 + FMA).
//!
//! The `unsafe` surface: the `#[target_feature]` kernels (each called only after
//! [`cpu::isa`] found its features), raw views into buffers (each block states the
//! bounds it relies on), and [`SharedMut`] for parallel tasks writing disjoint parts of
//! one buffer.

#[macro_use]
pub mod cpu;
pub mod attention;
pub mod bf16;
pub mod gemm;
pub mod grad;
pub mod knn;
pub mod packed;
pub mod rows;

pub use attention::{patch_attention, patch_attention_into, patch_attention_with, Kernel, PatchGroup};

use rayon::prelude::*;

/// Elements per rayon task of the elementwise operations below.
const TASK: usize = 16 * 1024;
/// Rows per rayon task of [`gather_rows_into`].
const TASK_ROWS: usize = 256;

/// The code path each kernel family takes on this CPU (for `magvlaq doctor` and bug
/// reports): (family, path).
pub fn paths() -> Vec<(&'static str, &'static str)> {
    let path = cpu::isa().path();
    vec![
        ("row operations (LayerNorm, GELU, softmax)", path),
        ("attention", attention::path_name()),
        ("k-NN dot blocks", knn::Kernel::detect().name()),
        ("f32 dense layers (frozen)", packed::path_name()),
        ("bf16 dense layers (frozen_precision = \"bf16\")", bf16::path_name()),
    ]
}

/// A raw output pointer shared by parallel tasks that write disjoint parts of one buffer
/// (each kernel using it states why its parts are disjoint).
#[derive(Clone, Copy)]
pub struct SharedMut(*mut f32);
// SAFETY: users write disjoint elements only (see each use).
unsafe impl Send for SharedMut {}
// SAFETY: as above.
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// The start of `buffer`.
    #[inline]
    pub fn new(buffer: &mut [f32]) -> Self {
        Self(buffer.as_mut_ptr())
    }

    /// From a raw pointer (a buffer's spare capacity that the tasks fill).
    #[inline]
    pub fn from_ptr(ptr: *mut f32) -> Self {
        Self(ptr)
    }

    /// The pointer (a method, so closures capture the whole Send + Sync wrapper).
    #[inline]
    pub fn get(self) -> *mut f32 {
        self.0
    }
}

/// `dst[i] += src[i]`, parallel.
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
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
pub unsafe fn fresh(n: usize, fill: impl FnOnce(&mut [std::mem::MaybeUninit<f32>])) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    fill(&mut out.spare_capacity_mut()[..n]);
    // SAFETY: the caller's `fill` initialised all n values.
    unsafe { out.set_len(n) };
    out
}

/// `a + b` elementwise, into a fresh buffer.
pub fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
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
    rows::sized(out, index.len() * c);
    out.par_chunks_mut(TASK_ROWS * c).zip(index.par_chunks(TASK_ROWS)).for_each(|(o, idx)| {
        for (row, &i) in o.chunks_exact_mut(c).zip(idx) {
            row.copy_from_slice(&x[i * c..(i + 1) * c]);
        }
    });
}
