//! The one entry point to `gemm` for the fused kernels: strided views, and the split of
//! large products into column strips, one per thread.
//!
//! `gemm`'s own rayon parallelism scales a product of the sizes here (M = 2056 tokens,
//! K and N = 384 ... 1536) by only 1.5-1.7x on two cores. Splitting the output's columns
//! into one strip per thread and running each strip single-threaded measured ~8% faster
//! on average over the seven products of a ViT-S block's forward and backward (best of
//! 10 interleaved runs each on the 2-core AVX-512 VM, 2026-12-16; 3-25% faster on five,
//! 2-6% slower on two), and 3-4% faster on whole steps (paired old/new medians: the
//! cached ViT-S training step 0.968, the ViT-S forward 0.956). The strips depend only on
//! N and the pool's size, so results stay deterministic for a given thread count.

/// Below this many multiply-adds a product runs on one thread.
pub const PARALLEL_MACS: usize = 1 << 21;
/// Narrowest column strip worth a thread of its own; narrower, `gemm` splits instead.
const MIN_STRIP_COLS: usize = 128;
/// Strip widths are multiples of this (a whole number of 16-float AVX-512 vectors).
const STRIP_ALIGN: usize = 16;

/// A strided matrix view: element (i, j) at `ptr + i * rs + j * cs`.
#[derive(Clone, Copy)]
pub struct View {
    pub ptr: *const f32,
    pub rs: isize,
    pub cs: isize,
}

impl View {
    /// A row-major `[rows, cols]` matrix.
    pub fn rows(ptr: *const f32, cols: usize) -> Self {
        Self { ptr, rs: cols as isize, cs: 1 }
    }

    /// The transpose of a row-major `[cols, rows]` matrix, seen as `[rows, cols]`.
    pub fn transposed(ptr: *const f32, rows: usize) -> Self {
        Self { ptr, rs: 1, cs: rows as isize }
    }

    /// The view from column `j` on.
    ///
    /// # Safety
    /// Column `j` is inside the viewed matrix.
    unsafe fn at_col(self, j: usize) -> Self {
        // SAFETY: forwarded from the caller.
        Self { ptr: unsafe { self.ptr.offset(j as isize * self.cs) }, ..self }
    }
}

/// An output view (as [`View`], writable).
#[derive(Clone, Copy)]
pub struct ViewMut {
    pub ptr: *mut f32,
    pub rs: isize,
    pub cs: isize,
}

// SAFETY: a strip task reads its operands and writes the columns of `dst` that are its
// own; no two tasks write the same element (see `product`).
unsafe impl Send for View {}
// SAFETY: as above.
unsafe impl Sync for View {}
// SAFETY: as above.
unsafe impl Send for ViewMut {}
// SAFETY: as above.
unsafe impl Sync for ViewMut {}

/// How a product may use threads.
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Threads {
    /// On the calling thread (the caller is itself one of many parallel tasks).
    One,
    /// Column strips (or `gemm`'s own split) on the rayon pool, for large products.
    Pool,
}

/// `dst (m x n) = [dst +] scale * lhs (m x k) rhs (k x n)` on strided views.
///
/// # Safety
/// Every element addressed through the views is inside its buffer; `dst` aliases neither
/// operand.
#[allow(clippy::too_many_arguments)]
pub unsafe fn product(
    m: usize,
    n: usize,
    k: usize,
    dst: ViewMut,
    accumulate: bool,
    lhs: View,
    rhs: View,
    scale: f32,
    threads: Threads,
) {
    if m == 0 || n == 0 {
        return;
    }
    let large = threads == Threads::Pool && m * n * k >= PARALLEL_MACS;
    let strips = rayon::current_num_threads();
    if large && strips > 1 && n / strips >= MIN_STRIP_COLS {
        let width = (n / strips).div_ceil(STRIP_ALIGN) * STRIP_ALIGN;
        rayon::scope(|s| {
            for j in (0..n).step_by(width) {
                let cols = width.min(n - j);
                s.spawn(move |_| {
                    // Whole views move in (not their raw-pointer fields, which are not Send).
                    let (dst, lhs, rhs) = (dst, lhs, rhs);
                    // SAFETY: columns j .. j + cols are inside dst and rhs; the strips
                    // are disjoint, so each dst element has one writer.
                    unsafe {
                        let out = ViewMut { ptr: dst.ptr.offset(j as isize * dst.cs), ..dst };
                        call(m, cols, k, out, accumulate, lhs, rhs.at_col(j), scale, gemm::Parallelism::None)
                    }
                });
            }
        });
        return;
    }
    let parallelism = if large { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
    // SAFETY: forwarded from the caller.
    unsafe { call(m, n, k, dst, accumulate, lhs, rhs, scale, parallelism) }
}

/// `scores[i * n + j] = queries[i] . rows[j]` for `queries` `[m, dim]` and `rows` `[n, dim]`
/// (both row-major), `scores` `[m, n]` row-major: the product `Q R^T` of a k-NN block, on
/// `threads` rayon threads (`gemm`'s own split; 0 or 1: the calling thread).
///
/// # Panics
/// When the slice lengths do not match `m`, `n` and `dim`: an internal invariant of the
/// callers, checked here because it guards the unchecked product.
pub fn inner_products(queries: &[f32], rows: &[f32], dim: usize, scores: &mut [f32], threads: usize) {
    assert!(dim > 0 && queries.len().is_multiple_of(dim) && rows.len().is_multiple_of(dim), "block shapes");
    let m = queries.len() / dim;
    let n = rows.len() / dim;
    assert_eq!(scores.len(), m * n, "score block shape");
    if m == 0 || n == 0 {
        return;
    }
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    let dst = ViewMut { ptr: scores.as_mut_ptr(), rs: n as isize, cs: 1 };
    // SAFETY: dst is m x n with row stride n and column stride 1 inside `scores`
    // (m * n elements); lhs is m x dim with row stride dim inside `queries`; rhs is
    // dim x n with row stride 1 and column stride dim, i.e. R^T inside `rows` (n * dim
    // elements). The lengths were checked above, the buffers do not alias (one is &mut),
    // and accumulate = false so the destination's prior content is never read.
    unsafe {
        call(
            m,
            n,
            dim,
            dst,
            false,
            View::rows(queries.as_ptr(), dim),
            View::transposed(rows.as_ptr(), dim),
            1.0,
            parallelism,
        )
    }
}

/// One `gemm` call (`gemm` names column strides before row strides).
///
/// # Safety
/// As [`product`].
#[allow(clippy::too_many_arguments)]
unsafe fn call(
    m: usize,
    n: usize,
    k: usize,
    dst: ViewMut,
    accumulate: bool,
    lhs: View,
    rhs: View,
    scale: f32,
    parallelism: gemm::Parallelism,
) {
    // SAFETY: forwarded from the caller.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.ptr,
            dst.cs,
            dst.rs,
            accumulate,
            lhs.ptr,
            lhs.cs,
            lhs.rs,
            rhs.ptr,
            rhs.cs,
            rhs.rs,
            1.0,
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force `scale * a b` (+ `init` when accumulating) of row-major a [m, k], b [k, n].
    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize, init: &[f32], scale: f32) -> Vec<f32> {
        let mut out = init.to_vec();
        for i in 0..m {
            for j in 0..n {
                let dot: f64 = (0..k).map(|p| a[i * k + p] as f64 * b[p * n + j] as f64).sum();
                out[i * n + j] += scale * dot as f32;
            }
        }
        out
    }

    #[test]
    fn inner_products_match_loops() {
        let dim = 3;
        let q = [1.0, 2.0, 3.0, -1.0, 0.0, 1.0];
        let r = [1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.5, 0.0, -1.0];
        for threads in [1, 2] {
            let mut s = vec![0.0; 8];
            inner_products(&q, &r, dim, &mut s, threads);
            assert_eq!(s, vec![1.0, 5.0, 12.0, -2.5, -1.0, 1.0, 0.0, -1.5]);
        }
    }

    fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| (((i * 31 + seed * 17) % 97) as f32 - 48.0) / 48.0).collect()
    }

    /// Large enough for strips on two and three threads (n / threads >= MIN_STRIP_COLS),
    /// with a ragged last strip, and on one thread (`gemm` alone); every layout, with and
    /// without accumulation.
    #[test]
    fn strip_products_equal_brute_force() {
        let (m, k, n) = (67, 129, 3 * MIN_STRIP_COLS + 37);
        assert!(m * n * k >= PARALLEL_MACS, "test too small to split");
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let at: Vec<f32> = (0..k * m).map(|idx| a[(idx % m) * k + idx / m]).collect(); // [k, m]
        let bt: Vec<f32> = (0..n * k).map(|idx| b[(idx % k) * n + idx / k]).collect(); // [n, k]
        let init = values(m * n, 3);
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool");
            pool.install(|| check_layouts(&a, &b, &at, &bt, &init, m, k, n));
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn check_layouts(a: &[f32], b: &[f32], at: &[f32], bt: &[f32], init: &[f32], m: usize, k: usize, n: usize) {
        for (lhs, rhs) in [
            (View::rows(a.as_ptr(), k), View::rows(b.as_ptr(), n)),
            (View::transposed(at.as_ptr(), m), View::rows(b.as_ptr(), n)),
            (View::rows(a.as_ptr(), k), View::transposed(bt.as_ptr(), k)),
        ] {
            for accumulate in [false, true] {
                let mut out = init.to_vec();
                let dst = ViewMut { ptr: out.as_mut_ptr(), rs: n as isize, cs: 1 };
                // SAFETY: every view addresses its own buffer of the right size.
                unsafe { product(m, n, k, dst, accumulate, lhs, rhs, 0.5, Threads::Pool) };
                let zeros = vec![0f32; m * n];
                let want = naive(a, b, m, k, n, if accumulate { init } else { &zeros }, 0.5);
                let err = out.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
                assert!(err < 1e-3, "max error {err} (accumulate {accumulate})");
            }
        }
    }
}
