//! One block of inner products by a matrix product (the `gemm` crate).

use gemm::{gemm, Parallelism};

/// `scores[i * n + j] = queries[i] . rows[j]` for `queries` `[m, dim]` and `rows` `[n, dim]`
/// (both row-major), `scores` `[m, n]` row-major: the product `Q R^T`.
///
/// # Panics
/// When the slice lengths do not match `m`, `n` and `dim`: an internal invariant of the
/// callers in this crate, checked here because it guards the unchecked product.
pub(crate) fn inner_products(queries: &[f32], rows: &[f32], dim: usize, scores: &mut [f32], parallelism: Parallelism) {
    assert!(dim > 0 && queries.len().is_multiple_of(dim) && rows.len().is_multiple_of(dim), "block shapes");
    let m = queries.len() / dim;
    let n = rows.len() / dim;
    assert_eq!(scores.len(), m * n, "score block shape");
    if m == 0 || n == 0 {
        return;
    }
    let (dim_i, n_i) = (dim as isize, n as isize);
    // SAFETY: dst is m x n with row stride n and column stride 1 inside `scores`
    // (m * n elements); lhs is m x dim with row stride dim inside `queries`; rhs is
    // dim x n with row stride 1 and column stride dim, i.e. R^T inside `rows` (n * dim
    // elements). The lengths were checked above, the buffers do not alias (one is &mut),
    // and read_dst = false so the destination's prior content is never read.
    unsafe {
        gemm(
            m,
            n,
            dim,
            scores.as_mut_ptr(),
            1,
            n_i,
            false,
            queries.as_ptr(),
            1,
            dim_i,
            rows.as_ptr(),
            dim_i,
            1,
            0.0f32,
            1.0f32,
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

    #[test]
    fn product_matches_loops() {
        let dim = 3;
        let q = [1.0, 2.0, 3.0, -1.0, 0.0, 1.0];
        let r = [1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.5, 0.0, -1.0];
        let mut s = vec![0.0; 8];
        inner_products(&q, &r, dim, &mut s, Parallelism::None);
        assert_eq!(s, vec![1.0, 5.0, 12.0, -2.5, -1.0, 1.0, 0.0, -1.5]);
    }
}
