//! The AVX2 + FMA attention kernel, register-tiled as a matrix-product micro-kernel.
//!
//! One query row per vector lane, as the AVX-512 lane kernel (see `lanes`), but with
//! sixteen rows per block (two 8-lane vectors) and both products done in register tiles
//! of 2 vectors x [`TILE`]:
//!
//! 1. scores: `S^T[j] = sum_t Q^T[t] * k_j[t]` for [`TILE`] keys at once, over all head
//!    dims in one pass (12 accumulators, 2 query loads and 6 key broadcasts per dim);
//! 2. the softmax over keys, vertically (max, exp, sum per lane);
//! 3. outputs: `O^T[t] = sum_j P^T[j] * v_j[t]` for [`TILE`] output dims at once
//!    (2 probability loads and 6 value broadcasts per key).
//!
//! The lane kernel's scheme on AVX2's 16 registers held at most 8 query dims and 4 key
//! accumulators: 4 independent FMA chains where the FMA latency needs about 10, and the
//! partial scores went back to memory once per 8 dims. Here 12 chains run, and the scores
//! are stored once.

use std::arch::x86_64::{
    __m256, _mm256_add_epi32, _mm256_add_ps, _mm256_castps_si256, _mm256_castsi256_ps, _mm256_div_ps, _mm256_fmadd_ps,
    _mm256_fnmadd_ps, _mm256_loadu_ps, _mm256_max_ps, _mm256_mul_ps, _mm256_set1_epi32, _mm256_set1_ps,
    _mm256_setzero_ps, _mm256_slli_epi32, _mm256_storeu_ps, _mm256_sub_epi32, _mm256_sub_ps,
};

use super::Job;

/// f32 lanes of one vector.
const WIDTH: usize = 8;
/// Vectors of query rows per block.
const VECS: usize = 2;
/// Query rows per block.
pub(in crate::attention) const LANES: usize = WIDTH * VECS;
/// Keys (scores) or output dims (values) per register tile: 2 x 6 accumulators, 2 loads
/// and 1 broadcast fit the 16 registers.
const TILE: usize = 6;

vector_exp_neg! {
    feature: "avx2,fma", vector: __m256,
    ops: {
        set1: _mm256_set1_ps, add: _mm256_add_ps, sub: _mm256_sub_ps, mul: _mm256_mul_ps, max: _mm256_max_ps,
        fmadd: _mm256_fmadd_ps, fnmadd: _mm256_fnmadd_ps,
        add_i32: _mm256_add_epi32, sub_i32: _mm256_sub_epi32, set1_i32: _mm256_set1_epi32,
        slli_i32: _mm256_slli_epi32, shift: i32, as_bits: _mm256_castps_si256, from_bits: _mm256_castsi256_ps
    }
}

/// Calls `$f::<N>($args)` for a tile width `$n` in 1..=TILE.
macro_rules! by_tile {
    ($n:expr, $f:ident, $($arg:expr),*) => {
        match $n {
            6 => $f::<6>($($arg),*),
            5 => $f::<5>($($arg),*),
            4 => $f::<4>($($arg),*),
            3 => $f::<3>($($arg),*),
            2 => $f::<2>($($arg),*),
            _ => $f::<1>($($arg),*),
        }
    };
}

/// Scratch of one worker.
pub(in crate::attention) type Scratch = super::lanes::LaneScratch;

/// Phase 1 for `NK` keys: `st[i] = sum_t qt[t] * k_i[t]` (rows of `LANES`), `t < d`.
///
/// # Safety
/// AVX2 and FMA are present; `qt` holds `d * LANES` floats, `st` `NK * LANES`; key `i < NK`
/// starts at `k + i * rs` with `d` readable floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_tile<const NK: usize>(qt: *const f32, d: usize, k: *const f32, rs: usize, st: *mut f32) {
    let mut acc = [[_mm256_setzero_ps(); VECS]; NK];
    for t in 0..d {
        // SAFETY: t < d rows of LANES floats in qt.
        let (q0, q1) = unsafe { (_mm256_loadu_ps(qt.add(t * LANES)), _mm256_loadu_ps(qt.add(t * LANES + WIDTH))) };
        for (i, a) in acc.iter_mut().enumerate() {
            // SAFETY: key i < NK, dim t < d.
            let kv = _mm256_set1_ps(unsafe { *k.add(i * rs + t) });
            a[0] = _mm256_fmadd_ps(q0, kv, a[0]);
            a[1] = _mm256_fmadd_ps(q1, kv, a[1]);
        }
    }
    for (i, a) in acc.iter().enumerate() {
        // SAFETY: st holds NK rows of LANES floats.
        unsafe {
            _mm256_storeu_ps(st.add(i * LANES), a[0]);
            _mm256_storeu_ps(st.add(i * LANES + WIDTH), a[1]);
        }
    }
}

/// Phase 3 for `NT` output dims: `ot[t] = inv * sum_j st[j] * v_j[t]`, `j < len`.
///
/// # Safety
/// AVX2 and FMA are present; `st` holds `len * LANES` floats, `ot` `NT * LANES`; value row
/// `j < len` starts at `v + j * rs` with `NT` readable floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn value_tile<const NT: usize>(
    st: *const f32,
    len: usize,
    v: *const f32,
    rs: usize,
    inv: [__m256; VECS],
    ot: *mut f32,
) {
    let mut acc = [[_mm256_setzero_ps(); VECS]; NT];
    for j in 0..len {
        // SAFETY: j < len rows of LANES floats in st.
        let (p0, p1) = unsafe { (_mm256_loadu_ps(st.add(j * LANES)), _mm256_loadu_ps(st.add(j * LANES + WIDTH))) };
        for (t, a) in acc.iter_mut().enumerate() {
            // SAFETY: value row j < len, dim t < NT.
            let vv = _mm256_set1_ps(unsafe { *v.add(j * rs + t) });
            a[0] = _mm256_fmadd_ps(p0, vv, a[0]);
            a[1] = _mm256_fmadd_ps(p1, vv, a[1]);
        }
    }
    for (t, a) in acc.iter().enumerate() {
        // SAFETY: ot holds NT rows of LANES floats.
        unsafe {
            _mm256_storeu_ps(ot.add(t * LANES), _mm256_mul_ps(a[0], inv[0]));
            _mm256_storeu_ps(ot.add(t * LANES + WIDTH), _mm256_mul_ps(a[1], inv[1]));
        }
    }
}

/// Attention of one job, written into `out` (`[P, H * d]` row-major, rows of this
/// patch, columns of this head).
///
/// # Safety
/// The CPU has AVX2 and FMA; `out` points at a `[P, H * d]` buffer with
/// `P >= start + len`, and no other thread writes this job's (rows, head) block.
#[target_feature(enable = "avx2,fma")]
pub(in crate::attention) unsafe fn head_job(job: Job<'_>, out: *mut f32, s: &mut Scratch) {
    let Job { qkv, start, len, head, heads, d } = job;
    let c = heads * d;
    let rs = 3 * c;
    assert!(qkv.len() >= (start + len) * rs, "qkv holds fewer slots than the job");
    let base = qkv.as_ptr();
    // SAFETY (all pointer offsets below): rows start..start + len of `qkv` are in bounds
    // (asserted above) and every column offset is < 3C.
    let k = unsafe { base.add(start * rs + c + head * d) };
    let v = unsafe { base.add(start * rs + 2 * c + head * d) };
    let scale = 1.0 / (d as f32).sqrt();
    s.reset(d, len, LANES);
    for r0 in (0..len).step_by(LANES) {
        let rows = LANES.min(len - r0);
        s.load_queries(&job, r0, rows, LANES, scale);
        let st = s.st.as_mut_ptr();
        for j0 in (0..len).step_by(TILE) {
            let nk = TILE.min(len - j0);
            // SAFETY: keys j0..j0 + nk < len, d dims each; st rows j0..j0 + nk < len.
            unsafe { by_tile!(nk, score_tile, s.qt.as_ptr(), d, k.add(j0 * rs), rs, st.add(j0 * LANES)) };
        }
        let mut max = [_mm256_set1_ps(f32::NEG_INFINITY); VECS];
        for row in s.st.chunks_exact(LANES) {
            for (h, m) in max.iter_mut().enumerate() {
                // SAFETY: a row of LANES floats.
                *m = _mm256_max_ps(*m, unsafe { _mm256_loadu_ps(row.as_ptr().add(h * WIDTH)) });
            }
        }
        let mut sum = [_mm256_setzero_ps(); VECS];
        for row in s.st.chunks_exact_mut(LANES) {
            for h in 0..VECS {
                // SAFETY: a row of LANES floats.
                unsafe {
                    let p = row.as_mut_ptr().add(h * WIDTH);
                    let e = exp_neg(_mm256_sub_ps(_mm256_loadu_ps(p), max[h]));
                    _mm256_storeu_ps(p, e);
                    sum[h] = _mm256_add_ps(sum[h], e);
                }
            }
        }
        let one = _mm256_set1_ps(1.0);
        let inv = [_mm256_div_ps(one, sum[0]), _mm256_div_ps(one, sum[1])];
        let ot = s.ot.as_mut_ptr();
        for t0 in (0..d).step_by(TILE) {
            let nt = TILE.min(d - t0);
            // SAFETY: value dims t0..t0 + nt < d of len rows; ot rows t0..t0 + nt < d.
            unsafe { by_tile!(nt, value_tile, s.st.as_ptr(), len, v.add(t0), rs, inv, ot.add(t0 * LANES)) };
        }
        for lane in 0..rows {
            // SAFETY: row start + r0 + lane < P; columns head * d .. head * d + d < C.
            let row = unsafe { out.add((start + r0 + lane) * c + head * d) };
            for t in 0..d {
                // SAFETY: as above; this job alone writes this block.
                unsafe { *row.add(t) = s.ot[t * LANES + lane] };
            }
        }
    }
}
