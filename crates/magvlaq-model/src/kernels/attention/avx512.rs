//! The AVX-512 attention kernel. Sixteen query rows are processed together with one row
//! per vector lane, so every step is a full-width vertical operation:
//!
//! 1. `Q^T` of the block (`[d][16]`, scaled by `1/sqrt(d)`) is loaded into registers in
//!    chunks of up to 18 dims; each key contributes `sum_t Q^T[t] * k[j][t]` with `k[j][t]`
//!    broadcast from memory, 8 keys at a time, giving the transposed scores `S^T[j]`
//!    (`[len][16]`).
//! 2. The softmax over keys is a vertical max, exp and sum over the `S^T` rows.
//! 3. `O^T[t] = sum_j P^T[j] * v[j][t]`, again with `v[j][t]` broadcast, in chunks of up
//!    to 18 output dims held in registers; then `O^T / sum` is transposed into the output.
//!
//! Head dims of 18 (Utonia) and 64 (DINOv2) both fill the FMA units this way, where
//! general GEMM kernels waste most of their tile on an 18-wide inner dimension.

use std::arch::x86_64::{
    __m512, _mm512_add_epi32, _mm512_add_ps, _mm512_castps_si512, _mm512_castsi512_ps, _mm512_div_ps, _mm512_fmadd_ps,
    _mm512_fnmadd_ps, _mm512_loadu_ps, _mm512_max_ps, _mm512_mul_ps, _mm512_set1_epi32, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_slli_epi32, _mm512_storeu_ps, _mm512_sub_epi32, _mm512_sub_ps,
};

use super::portable::{EXP_BIAS, EXP_MIN, EXP_POLY, LN2_HI, LN2_LO, LOG2E, MANTISSA_BITS, ROUND_MAGIC};
use super::Job;

/// Query rows per block: one per lane of a 512-bit vector.
pub(super) const LANES: usize = 16;
/// Keys scored together in phase 1 (independent accumulator chains).
const KEYS: usize = 8;

/// Scratch of one worker.
pub(super) struct Scratch {
    /// `[d][16]` scaled queries of the block, transposed.
    qt: Vec<f32>,
    /// `[len][16]` scores, then probabilities, transposed.
    st: Vec<f32>,
    /// `[d][16]` outputs of the block, transposed.
    ot: Vec<f32>,
}

impl Scratch {
    pub(super) fn new() -> Self {
        Self { qt: Vec::new(), st: Vec::new(), ot: Vec::new() }
    }
}

/// e^x for x <= 0 on 16 lanes (the Cephes polynomial of the portable kernel).
#[inline]
#[target_feature(enable = "avx512f")]
fn exp_neg(x: __m512) -> __m512 {
    let x = _mm512_max_ps(x, _mm512_set1_ps(EXP_MIN));
    let magic = _mm512_set1_ps(ROUND_MAGIC);
    let t = _mm512_fmadd_ps(x, _mm512_set1_ps(LOG2E), magic);
    let n = _mm512_sub_ps(t, magic);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
    let mut p = _mm512_set1_ps(EXP_POLY[0]);
    for c in &EXP_POLY[1..] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(*c));
    }
    let e = _mm512_add_ps(_mm512_fmadd_ps(_mm512_mul_ps(p, r), r, r), _mm512_set1_ps(1.0));
    let bits = _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(ROUND_MAGIC.to_bits() as i32));
    let scale = _mm512_slli_epi32::<MANTISSA_BITS>(_mm512_add_epi32(bits, _mm512_set1_epi32(EXP_BIAS as i32)));
    _mm512_mul_ps(e, _mm512_castsi512_ps(scale))
}

/// Dims handled per register chunk: 18 at once (a Utonia head), else 16, else the
/// largest power of two that fits.
fn chunk(rem: usize) -> usize {
    match rem {
        18 => 18,
        r if r >= 16 => 16,
        r if r >= 8 => 8,
        r if r >= 4 => 4,
        r if r >= 2 => 2,
        _ => 1,
    }
}

/// Phase 1 on dims `t0..t0 + TC`: `st[j] (+)= sum_t qt[t0 + t] * k_j[t0 + t]`.
///
/// # Safety
/// `k` points at key 0's dim 0 with keys `rs` floats apart; `len` keys with `t0 + TC`
/// dims each are readable; `qt` holds `(t0 + TC) * 16` and `st` `len * 16` floats.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn scores<const TC: usize>(qt: &[f32], k: *const f32, rs: usize, t0: usize, st: &mut [f32], first: bool) {
    let len = st.len() / LANES;
    let mut q = [_mm512_setzero_ps(); TC];
    for (t, qv) in q.iter_mut().enumerate() {
        *qv = unsafe { _mm512_loadu_ps(qt.as_ptr().add((t0 + t) * LANES)) };
    }
    let st_ptr = st.as_mut_ptr();
    let mut j = 0;
    while j + KEYS <= len {
        let mut acc = [_mm512_setzero_ps(); KEYS];
        if !first {
            for (i, a) in acc.iter_mut().enumerate() {
                *a = unsafe { _mm512_loadu_ps(st_ptr.add((j + i) * LANES)) };
            }
        }
        for (t, qv) in q.iter().enumerate() {
            for (i, a) in acc.iter_mut().enumerate() {
                let kv = unsafe { *k.add((j + i) * rs + t0 + t) };
                *a = _mm512_fmadd_ps(*qv, _mm512_set1_ps(kv), *a);
            }
        }
        for (i, a) in acc.iter().enumerate() {
            unsafe { _mm512_storeu_ps(st_ptr.add((j + i) * LANES), *a) };
        }
        j += KEYS;
    }
    while j < len {
        let mut a = if first { _mm512_setzero_ps() } else { unsafe { _mm512_loadu_ps(st_ptr.add(j * LANES)) } };
        for (t, qv) in q.iter().enumerate() {
            let kv = unsafe { *k.add(j * rs + t0 + t) };
            a = _mm512_fmadd_ps(*qv, _mm512_set1_ps(kv), a);
        }
        unsafe { _mm512_storeu_ps(st_ptr.add(j * LANES), a) };
        j += 1;
    }
}

/// Phase 3 on output dims `t0..t0 + TC`: `ot[t0 + t] = inv * sum_j st[j] * v_j[t0 + t]`.
///
/// # Safety
/// As [`scores`], with `v` in place of `k`; `ot` holds `(t0 + TC) * 16` floats.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn values<const TC: usize>(st: &[f32], v: *const f32, rs: usize, t0: usize, inv: __m512, ot: &mut [f32]) {
    let len = st.len() / LANES;
    let mut acc = [_mm512_setzero_ps(); TC];
    for j in 0..len {
        let p = unsafe { _mm512_loadu_ps(st.as_ptr().add(j * LANES)) };
        for (t, a) in acc.iter_mut().enumerate() {
            let vv = unsafe { *v.add(j * rs + t0 + t) };
            *a = _mm512_fmadd_ps(p, _mm512_set1_ps(vv), *a);
        }
    }
    for (t, a) in acc.iter().enumerate() {
        unsafe { _mm512_storeu_ps(ot.as_mut_ptr().add((t0 + t) * LANES), _mm512_mul_ps(*a, inv)) };
    }
}

/// Calls `$f::<TC>($args)` for the chunk width `$tc`.
macro_rules! by_chunk {
    ($tc:expr, $f:ident, $($arg:expr),*) => {
        match $tc {
            18 => $f::<18>($($arg),*),
            16 => $f::<16>($($arg),*),
            8 => $f::<8>($($arg),*),
            4 => $f::<4>($($arg),*),
            2 => $f::<2>($($arg),*),
            _ => $f::<1>($($arg),*),
        }
    };
}

/// Attention of one job, written into `out` (`[P, H * d]` row-major, rows of this patch,
/// columns of this head).
///
/// # Safety
/// The CPU supports AVX-512F; `out` points at a `[P, H * d]` buffer with
/// `P >= start + len`, and no other thread writes this job's (rows, head) block.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn head_job(job: Job<'_>, out: *mut f32, s: &mut Scratch) {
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
    s.qt.clear();
    s.qt.resize(d * LANES, 0.0);
    s.st.clear();
    s.st.resize(len * LANES, 0.0);
    s.ot.clear();
    s.ot.resize(d * LANES, 0.0);
    for r0 in (0..len).step_by(LANES) {
        let rows = LANES.min(len - r0);
        s.qt.fill(0.0);
        for lane in 0..rows {
            let q = &qkv[(start + r0 + lane) * rs + head * d..][..d];
            for (t, &x) in q.iter().enumerate() {
                s.qt[t * LANES + lane] = x * scale;
            }
        }
        let mut t0 = 0;
        while t0 < d {
            let tc = chunk(d - t0);
            unsafe { by_chunk!(tc, scores, &s.qt, k, rs, t0, &mut s.st, t0 == 0) };
            t0 += tc;
        }
        let mut max = _mm512_set1_ps(f32::NEG_INFINITY);
        for row in s.st.chunks_exact(LANES) {
            max = _mm512_max_ps(max, unsafe { _mm512_loadu_ps(row.as_ptr()) });
        }
        let mut sum = _mm512_setzero_ps();
        for row in s.st.chunks_exact_mut(LANES) {
            let e = exp_neg(_mm512_sub_ps(unsafe { _mm512_loadu_ps(row.as_ptr()) }, max));
            unsafe { _mm512_storeu_ps(row.as_mut_ptr(), e) };
            sum = _mm512_add_ps(sum, e);
        }
        let inv = _mm512_div_ps(_mm512_set1_ps(1.0), sum);
        let mut t0 = 0;
        while t0 < d {
            let tc = chunk(d - t0);
            unsafe { by_chunk!(tc, values, &s.st, v, rs, t0, inv, &mut s.ot) };
            t0 += tc;
        }
        for lane in 0..rows {
            let row = unsafe { out.add((start + r0 + lane) * c + head * d) };
            for t in 0..d {
                unsafe { *row.add(t) = s.ot[t * LANES + lane] };
            }
        }
    }
}
