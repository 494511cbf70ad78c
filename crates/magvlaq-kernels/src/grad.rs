//! Backward building blocks for the fused training path, on row-major f32 buffers:
//! strided matrix products (`A^T B`, `A B^T`) through `gemm`, column sums, LayerNorm
//! forward-with-statistics and backward, the exact GELU derivative, and attention that
//! keeps its probabilities for the backward pass.

use rayon::prelude::*;

use crate::attention::{exp_neg, jobs, PatchGroup};
use crate::gemm::{self, Threads, View, ViewMut};
use crate::rows::{erf, sized};
use crate::{fresh, SharedMut};
use std::mem::MaybeUninit;

/// Rows per rayon task of the row-wise operations.
const TASK_ROWS: usize = 64;

/// `dst (m x n) = [dst +] scale * lhs (m x k) rhs (k x n)`, `dst` given as (pointer, row
/// stride, column stride).
///
/// # Safety
/// As [`gemm::product`].
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_strided(
    m: usize,
    n: usize,
    k: usize,
    dst: (*mut f32, isize, isize),
    accumulate: bool,
    lhs: View,
    rhs: View,
    scale: f32,
    parallel: bool,
) {
    let dst = ViewMut { ptr: dst.0, rs: dst.1, cs: dst.2 };
    let threads = if parallel { Threads::Pool } else { Threads::One };
    // SAFETY: forwarded from the caller.
    unsafe { gemm::product(m, n, k, dst, accumulate, lhs, rhs, scale, threads) }
}

/// A product's `[m, n]` output, written by `product` (a `gemm` that overwrites, never
/// reads, its destination) into fresh memory, so no zero-fill precedes the overwrite.
/// Empty reductions (k = 0) give zeros: `gemm` may then leave the destination untouched.
fn product_output(m: usize, n: usize, k: usize, product: impl FnOnce(*mut f32)) -> Vec<f32> {
    if k == 0 {
        return vec![0f32; m * n];
    }
    // SAFETY: `product` (gemm with accumulate = false and k > 0) stores every one of the
    // m * n destination elements and reads none.
    unsafe { fresh(m * n, |out| product(out.as_mut_ptr().cast())) }
}

/// a^T b with a [k, m], b [k, n] -> [m, n] (weight gradients: inputs^T x output grads).
pub fn matmul_tn(a: &[f32], b: &[f32], k: usize, m: usize, n: usize) -> Vec<f32> {
    assert!(a.len() >= k * m && b.len() >= k * n, "matmul_tn operands too short");
    let (lhs, rhs) = (View::transposed(a.as_ptr(), m), View::rows(b.as_ptr(), n));
    // SAFETY: a is [k, m], b [k, n] (asserted), dst has room for [m, n]; the views
    // address exactly those.
    product_output(m, n, k, |dst| unsafe { gemm_strided(m, n, k, (dst, n as isize, 1), false, lhs, rhs, 1.0, true) })
}

/// a b^T with a [m, k], b [n, k] -> [m, n] (input gradients: output grads x W^T).
pub fn matmul_nt(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    assert!(a.len() >= m * k && b.len() >= n * k, "matmul_nt operands too short");
    let (lhs, rhs) = (View::rows(a.as_ptr(), k), View::transposed(b.as_ptr(), k));
    // SAFETY: a is [m, k], b [n, k] (asserted), dst has room for [m, n]; the views
    // address exactly those.
    product_output(m, n, k, |dst| unsafe { gemm_strided(m, n, k, (dst, n as isize, 1), false, lhs, rhs, 1.0, true) })
}

/// `a += b`, for folding per-chunk partial sums in chunk order: the chunks are fixed, and
/// so is the order of the additions, whatever the threads do (a resumed training run must
/// reproduce the uninterrupted one bit for bit).
fn add_rows(mut a: Vec<f32>, b: Vec<f32>) -> Vec<f32> {
    for (x, y) in a.iter_mut().zip(&b) {
        *x += y;
    }
    a
}

/// Column sums of x [rows, c] -> [c].
pub fn col_sums(x: &[f32], c: usize) -> Vec<f32> {
    x.par_chunks(TASK_ROWS * c)
        .map(|chunk| {
            let mut acc = vec![0f32; c];
            for row in chunk.chunks_exact(c) {
                for (a, v) in acc.iter_mut().zip(row) {
                    *a += v;
                }
            }
            acc
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold(vec![0f32; c], add_rows)
}

/// Column sums of the elementwise product a * b, both [rows, c] -> [c].
pub fn col_sums_prod(a: &[f32], b: &[f32], c: usize) -> Vec<f32> {
    a.par_chunks(TASK_ROWS * c)
        .zip(b.par_chunks(TASK_ROWS * c))
        .map(|(ca, cb)| {
            let mut acc = vec![0f32; c];
            for (ra, rb) in ca.chunks_exact(c).zip(cb.chunks_exact(c)) {
                for ((s, x), y) in acc.iter_mut().zip(ra).zip(rb) {
                    *s += x * y;
                }
            }
            acc
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold(vec![0f32; c], add_rows)
}

/// LayerNorm that keeps what its backward needs: `xhat` [rows, C] (normalised, before the
/// affine), `rstd` [rows] (1 / sqrt(var + eps)) and the output `y = xhat * gamma + beta`.
pub fn layer_norm_stats(x: &[f32], gamma: &[f32], beta: &[f32], eps: f64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let c = gamma.len();
    assert!(c > 0 && x.len().is_multiple_of(c), "layer_norm_stats: x is not [rows, {c}]");
    let rows = x.len() / c;
    let mut rstd = vec![0f32; rows];
    let mut y = Vec::new();
    // SAFETY: xhat, y, rstd and x are chunked by the same whole rows (TASK_ROWS rows, the
    // rstd chunks TASK_ROWS values), so the chunks pair up one to one; every row writes
    // its whole xhat and y row. `fresh` for y runs inside the closure of xhat's.
    let xhat = unsafe {
        fresh(x.len(), |xhat| {
            y = fresh(x.len(), |yv| {
                xhat.par_chunks_mut(TASK_ROWS * c)
                    .zip(yv.par_chunks_mut(TASK_ROWS * c))
                    .zip(rstd.par_chunks_mut(TASK_ROWS))
                    .zip(x.par_chunks(TASK_ROWS * c))
                    .for_each(|(((xh, yo), rs), xi)| {
                        for (((xr, hr), yr), r) in xi
                            .chunks_exact(c)
                            .zip(xh.chunks_exact_mut(c))
                            .zip(yo.chunks_exact_mut(c))
                            .zip(rs.iter_mut())
                        {
                            let mean = xr.iter().sum::<f32>() / c as f32;
                            let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / c as f32;
                            *r = (1.0 / (f64::from(var) + eps).sqrt()) as f32;
                            for (((h, o), &v), (&g, &b)) in
                                hr.iter_mut().zip(yr.iter_mut()).zip(xr).zip(gamma.iter().zip(beta))
                            {
                                let n = (v - mean) * *r;
                                h.write(n);
                                o.write(n * g + b);
                            }
                        }
                    })
            })
        })
    };
    (xhat, rstd, y)
}

/// LayerNorm backward: from dy (grad of the output), returns (dx, dgamma, dbeta).
pub fn layer_norm_backward(dy: &[f32], xhat: &[f32], rstd: &[f32], gamma: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let c = gamma.len();
    assert!(
        c > 0 && dy.len().is_multiple_of(c) && xhat.len() == dy.len() && rstd.len() == dy.len() / c,
        "layer_norm_backward: shapes"
    );
    // SAFETY: dx, dy, xhat and rstd are chunked by the same whole rows, so the chunks pair
    // up one to one; every row writes its whole dx row.
    let dx = unsafe {
        fresh(dy.len(), |dx| {
            dx.par_chunks_mut(TASK_ROWS * c)
                .zip(dy.par_chunks(TASK_ROWS * c))
                .zip(xhat.par_chunks(TASK_ROWS * c))
                .zip(rstd.par_chunks(TASK_ROWS))
                .for_each(|(((dxo, dyi), xh), rs)| {
                    for (((dxr, dyr), hr), &r) in
                        dxo.chunks_exact_mut(c).zip(dyi.chunks_exact(c)).zip(xh.chunks_exact(c)).zip(rs)
                    {
                        // dxhat = dy * gamma; dx = rstd (dxhat - mean(dxhat) - xhat mean(dxhat xhat)).
                        let (mut m1, mut m2) = (0f32, 0f32);
                        for ((&d, &g), &h) in dyr.iter().zip(gamma).zip(hr) {
                            m1 += d * g;
                            m2 += d * g * h;
                        }
                        let (m1, m2) = (m1 / c as f32, m2 / c as f32);
                        for (((o, &d), &g), &h) in dxr.iter_mut().zip(dyr).zip(gamma).zip(hr) {
                            o.write(r * (d * g - m1 - h * m2));
                        }
                    }
                })
        })
    };
    (dx, col_sums_prod(dy, xhat, c), col_sums(dy, c))
}

/// Exact GELU and its derivative: `gelu'(u) = Phi(u) + u phi(u)`; du = dy * gelu'(u).
pub fn gelu_backward(u: &[f32], dy: &[f32]) -> Vec<f32> {
    const TASK: usize = 16 * 1024;
    assert_eq!(u.len(), dy.len(), "gelu_backward: operands differ in length");
    // SAFETY: the chunks of du, u and dy pair up one to one; each slice call writes its
    // whole chunk.
    unsafe {
        fresh(u.len(), |du| {
            du.par_chunks_mut(TASK)
                .zip(u.par_chunks(TASK))
                .zip(dy.par_chunks(TASK))
                .for_each(|((o, ui), di)| gelu_backward_v(o, ui, di))
        })
    }
}

multiversion!(gelu_backward_v => gelu_backward_slice(o: &mut [MaybeUninit<f32>], u: &[f32], dy: &[f32]));

#[inline(always)]
fn gelu_backward_slice(o: &mut [MaybeUninit<f32>], u: &[f32], dy: &[f32]) {
    /// 1 / sqrt(2 pi).
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    for ((o, &x), &d) in o.iter_mut().zip(u).zip(dy) {
        let cdf = 0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
        let pdf = INV_SQRT_2PI * exp_neg(-0.5 * x * x);
        o.write(d * (cdf + x * pdf));
    }
}

multiversion!(softmax_rows_v => softmax_rows(block: &mut [f32], len: usize));
multiversion!(softmax_grad_rows_v => softmax_grad_rows(ds: &mut [f32], p: &[f32], len: usize, scale: f32));

/// Lanes of the split reductions (one AVX-512 register; the auto-vectoriser keeps one
/// accumulator per lane, where a single running sum would be a serial chain).
pub const LANES: usize = 16;

/// Row-wise softmax in place over rows of `len`: max, exp, sum and scale each over whole
/// 16-lane chunks plus a scalar tail, so every pass vectorises.
#[inline(always)]
fn softmax_rows(block: &mut [f32], len: usize) {
    let tail = len - len % LANES;
    for row in block.chunks_exact_mut(len) {
        let mut lanes = [f32::NEG_INFINITY; LANES];
        for chunk in row[..tail].chunks_exact(LANES) {
            for (m, &x) in lanes.iter_mut().zip(chunk) {
                *m = m.max(x);
            }
        }
        let max = row[tail..].iter().chain(&lanes).fold(f32::NEG_INFINITY, |m, &x| m.max(x));
        for x in row.iter_mut() {
            *x = exp_neg(*x - max);
        }
        let mut sums = [0f32; LANES];
        for chunk in row[..tail].chunks_exact(LANES) {
            for (s, &x) in sums.iter_mut().zip(chunk) {
                *s += x;
            }
        }
        let inv = 1.0 / (sums.iter().sum::<f32>() + row[tail..].iter().sum::<f32>());
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
}

/// Softmax backward in place: `ds = scale * p (ds - rowsum(ds p))` over rows of `len`.
#[inline(always)]
fn softmax_grad_rows(ds: &mut [f32], p: &[f32], len: usize, scale: f32) {
    for (dr, pr) in ds.chunks_exact_mut(len).zip(p.chunks_exact(len)) {
        let mut acc = [0f32; LANES];
        let chunks = dr.chunks_exact(LANES).zip(pr.chunks_exact(LANES));
        for (a, b) in chunks {
            for ((s, x), y) in acc.iter_mut().zip(a).zip(b) {
                *s += x * y;
            }
        }
        let tail = len - len % LANES;
        let dot = acc.iter().sum::<f32>() + dr[tail..].iter().zip(&pr[tail..]).map(|(a, b)| a * b).sum::<f32>();
        for (x, &pv) in dr.iter_mut().zip(pr) {
            *x = pv * (*x - dot) * scale;
        }
    }
}

/// Start of each job's `[len, len]` probability block, and their total size.
fn prob_offsets(jobs: &[(usize, usize, usize)]) -> (Vec<usize>, usize) {
    let mut total = 0;
    let offsets = jobs
        .iter()
        .map(|&(_, len, _)| {
            total += len * len;
            total - len * len
        })
        .collect();
    (offsets, total)
}

/// Attention over groups of rows that keeps its probabilities: qkv `[P, 3, H, d]` ->
/// (out `[P, H d]`, probabilities, one `[len, len]` block per job in job order).
pub fn attention_with_probs(qkv: &[f32], heads: usize, d: usize, groups: &[PatchGroup]) -> (Vec<f32>, Vec<f32>) {
    let c = heads * d;
    let (jobs, rows) = jobs(groups, heads);
    assert!(qkv.len() >= rows * 3 * c, "qkv too short");
    let (offsets, total) = prob_offsets(&jobs);
    if d == 0 {
        // Empty heads: q k^T is all zeros, so the probabilities are uniform.
        let probs = jobs.iter().flat_map(|&(_, len, _)| std::iter::repeat_n(1.0 / len as f32, len * len)).collect();
        return (vec![0f32; rows * c], probs);
    }
    let scale = 1.0 / (d as f32).sqrt();
    let mut out = Vec::new();
    // SAFETY (both `fresh`): fresh memory, no zero-fill: every job's gemms overwrite its
    // [len, len] probability block and its [len, d] output block, and these blocks tile
    // both buffers (the jobs cover every group, row and head; d > 0).
    let job = |po: SharedMut, oo: SharedMut, (&(start, len, h), &off): (&(usize, usize, usize), &usize)| {
        let base = qkv.as_ptr();
        let rs3 = (3 * c) as isize;
        // SAFETY: rows start..start + len and columns of head h are inside qkv (asserted
        // length); this job's probability and output blocks are its own.
        unsafe {
            let q = View { ptr: base.add(start * 3 * c + h * d), rs: rs3, cs: 1 };
            let kt = View { ptr: base.add(start * 3 * c + c + h * d), rs: 1, cs: rs3 };
            let v = View { ptr: base.add(start * 3 * c + 2 * c + h * d), rs: rs3, cs: 1 };
            let p = po.get().add(off);
            gemm_strided(len, len, d, (p, len as isize, 1), false, q, kt, scale, false);
            softmax_rows_v(std::slice::from_raw_parts_mut(p, len * len), len);
            let pv = View { ptr: p, rs: len as isize, cs: 1 };
            gemm_strided(len, d, len, (oo.get().add(start * c + h * d), c as isize, 1), false, pv, v, 1.0, false);
        }
    };
    let probs = unsafe {
        fresh(total, |probs| {
            out = fresh(rows * c, |o| {
                let (po, oo) =
                    (SharedMut::from_ptr(probs.as_mut_ptr().cast()), SharedMut::from_ptr(o.as_mut_ptr().cast()));
                jobs.par_iter().zip(&offsets).for_each(|j| job(po, oo, j));
            })
        })
    };
    (out, probs)
}

/// Backward of [`attention_with_probs`]: from d_out `[P, H d]` -> d_qkv `[P, 3, H, d]`.
/// `probs` are the kept probabilities, or None to recompute them job by job (memory
/// O(P C) instead of one `[len, len]` block per (group, head)).
pub fn attention_backward(
    qkv: &[f32],
    probs: Option<&[f32]>,
    d_out: &[f32],
    heads: usize,
    d: usize,
    groups: &[PatchGroup],
) -> Vec<f32> {
    let c = heads * d;
    let (jobs, rows) = jobs(groups, heads);
    assert!(qkv.len() >= rows * 3 * c && d_out.len() >= rows * c, "attention backward operands too short");
    let (offsets, _) = prob_offsets(&jobs);
    if d == 0 {
        return Vec::new();
    }
    let scale = 1.0 / (d as f32).sqrt();
    let job = |dq: SharedMut,
               (ds, pr): &mut (Vec<f32>, Vec<f32>),
               (&(start, len, h), &off): (&(usize, usize, usize), &usize)| {
        let base = qkv.as_ptr();
        let rs3 = (3 * c) as isize;
        // Overwritten by the dP product before it is read.
        sized(ds, len * len);
        let p: &[f32] = match probs {
            Some(all) => &all[off..off + len * len],
            None => {
                sized(pr, len * len);
                // SAFETY: as in `attention_with_probs`; `pr` holds [len, len].
                unsafe {
                    let q = View { ptr: base.add(start * 3 * c + h * d), rs: rs3, cs: 1 };
                    let kt = View { ptr: base.add(start * 3 * c + c + h * d), rs: 1, cs: rs3 };
                    gemm_strided(len, len, d, (pr.as_mut_ptr(), len as isize, 1), false, q, kt, scale, false);
                }
                softmax_rows_v(pr, len);
                pr
            }
        };
        // SAFETY: as in `attention_with_probs`; this job's d_qkv blocks are its own.
        unsafe {
            let dout = View { ptr: d_out.as_ptr().add(start * c + h * d), rs: c as isize, cs: 1 };
            let pt = View { ptr: p.as_ptr(), rs: 1, cs: len as isize };
            let dbase = dq.get().add(start * 3 * c + h * d);
            // dV = P^T dO
            gemm_strided(len, d, len, (dbase.add(2 * c), rs3, 1), false, pt, dout, 1.0, false);
            // dP = dO V^T
            let vt = View { ptr: base.add(start * 3 * c + 2 * c + h * d), rs: 1, cs: rs3 };
            gemm_strided(len, len, d, (ds.as_mut_ptr(), len as isize, 1), false, dout, vt, 1.0, false);
            // dS = P (dP - rowsum(dP P)), scaled by 1/sqrt(d) for S = scale q k^T.
            softmax_grad_rows_v(ds, p, len, scale);
            let dsv = View { ptr: ds.as_ptr(), rs: len as isize, cs: 1 };
            let dst = View { ptr: ds.as_ptr(), rs: 1, cs: len as isize };
            let k = View { ptr: base.add(start * 3 * c + c + h * d), rs: rs3, cs: 1 };
            let q = View { ptr: base.add(start * 3 * c + h * d), rs: rs3, cs: 1 };
            // dQ = dS K, dK = dS^T Q
            gemm_strided(len, d, len, (dbase, rs3, 1), false, dsv, k, 1.0, false);
            gemm_strided(len, d, len, (dbase.add(c), rs3, 1), false, dst, q, 1.0, false);
        }
    };
    // SAFETY: fresh memory, no zero-fill: every job overwrites the dQ, dK and dV blocks
    // of its rows and head (gemm without accumulation), and the jobs cover every group,
    // row and head (d > 0), so they tile d_qkv.
    unsafe {
        fresh(rows * 3 * c, |out| {
            let dq = SharedMut::from_ptr(out.as_mut_ptr().cast());
            jobs.par_iter().zip(&offsets).for_each_init(|| (Vec::new(), Vec::new()), |bufs, j| job(dq, bufs, j));
        })
    }
}
