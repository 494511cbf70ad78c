//! The AVX2 + FMA attention kernel: the AVX-512 kernel's scheme ([`super::avx512`]) on
//! 256-bit vectors. Eight query rows are processed together, one row per lane: the
//! transposed scores `S^T[j] = sum_t Q^T[t] k[j][t]` (keys broadcast from memory), a
//! vertical softmax over the `S^T` rows, then `O^T[t] = sum_j P^T[j] v[j][t]`, transposed
//! into the output. With sixteen vector registers (AVX-512 has 32) the register chunks
//! are at most 8 dims, and 4 keys are scored at once.

use std::arch::x86_64::{
    __m256, _mm256_add_epi32, _mm256_add_ps, _mm256_castps_si256, _mm256_castsi256_ps, _mm256_div_ps, _mm256_fmadd_ps,
    _mm256_fnmadd_ps, _mm256_loadu_ps, _mm256_max_ps, _mm256_mul_ps, _mm256_set1_epi32, _mm256_set1_ps,
    _mm256_setzero_ps, _mm256_slli_epi32, _mm256_storeu_ps, _mm256_sub_epi32, _mm256_sub_ps,
};

use super::portable::{EXP_BIAS, EXP_MIN, EXP_POLY, LN2_HI, LN2_LO, LOG2E, MANTISSA_BITS, ROUND_MAGIC};
use super::Job;

/// Query rows per block: one per lane of a 256-bit vector.
pub(super) const LANES: usize = 8;
/// Keys scored together in phase 1 (independent accumulator chains).
const KEYS: usize = 4;

/// Scratch of one worker.
pub(super) struct Scratch {
    /// `[d][8]` scaled queries of the block, transposed.
    qt: Vec<f32>,
    /// `[len][8]` scores, then probabilities, transposed.
    st: Vec<f32>,
    /// `[d][8]` outputs of the block, transposed.
    ot: Vec<f32>,
}

impl Scratch {
    pub(super) fn new() -> Self {
        Self { qt: Vec::new(), st: Vec::new(), ot: Vec::new() }
    }
}

/// e^x for x <= 0 on 8 lanes (the Cephes polynomial of the portable kernel).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn exp_neg(x: __m256) -> __m256 {
    let x = _mm256_max_ps(x, _mm256_set1_ps(EXP_MIN));
    let magic = _mm256_set1_ps(ROUND_MAGIC);
    let t = _mm256_fmadd_ps(x, _mm256_set1_ps(LOG2E), magic);
    let n = _mm256_sub_ps(t, magic);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
    let mut p = _mm256_set1_ps(EXP_POLY[0]);
    for c in &EXP_POLY[1..] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(*c));
    }
    let e = _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(p, r), r, r), _mm256_set1_ps(1.0));
    let bits = _mm256_sub_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(ROUND_MAGIC.to_bits() as i32));
    let scale = _mm256_slli_epi32::<{ MANTISSA_BITS as i32 }>(_mm256_add_epi32(bits, _mm256_set1_epi32(EXP_BIAS as i32)));
    _mm256_mul_ps(e, _mm256_castsi256_ps(scale))
}

/// Dims handled per register chunk: 8, else the largest power of two that fits.
fn chunk(rem: usize) -> usize {
    match rem {
        r if r >= 8 => 8,
        r if r >= 4 => 4,
        r if r >= 2 => 2,
        _ => 1,
    }
}

/// Phase 1 on dims `t0..t0 + TC`: `st[j] (+)= sum_t qt[t0 + t] * k_j[t0 + t]`.
///
/// # Safety
/// The CPU supports AVX2 and FMA; `k` points at key 0's dim 0 with keys `rs` floats
/// apart; `len` keys with `t0 + TC` dims each are readable; `qt` holds `(t0 + TC) * 8` and
/// `st` `len * 8` floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn scores<const TC: usize>(qt: &[f32], k: *const f32, rs: usize, t0: usize, st: &mut [f32], first: bool) {
    let len = st.len() / LANES;
    let mut q = [_mm256_setzero_ps(); TC];
    for (t, qv) in q.iter_mut().enumerate() {
        // SAFETY: qt holds (t0 + TC) * LANES floats.
        *qv = unsafe { _mm256_loadu_ps(qt.as_ptr().add((t0 + t) * LANES)) };
    }
    let st_ptr = st.as_mut_ptr();
    let mut j = 0;
    while j + KEYS <= len {
        let mut acc = [_mm256_setzero_ps(); KEYS];
        if !first {
            for (i, a) in acc.iter_mut().enumerate() {
                // SAFETY: j + i < len rows of LANES floats in st.
                *a = unsafe { _mm256_loadu_ps(st_ptr.add((j + i) * LANES)) };
            }
        }
        for (t, qv) in q.iter().enumerate() {
            for (i, a) in acc.iter_mut().enumerate() {
                // SAFETY: key j + i < len, dim t0 + t < its readable dims.
                let kv = unsafe { *k.add((j + i) * rs + t0 + t) };
                *a = _mm256_fmadd_ps(*qv, _mm256_set1_ps(kv), *a);
            }
        }
        for (i, a) in acc.iter().enumerate() {
            // SAFETY: as the loads above.
            unsafe { _mm256_storeu_ps(st_ptr.add((j + i) * LANES), *a) };
        }
        j += KEYS;
    }
    while j < len {
        // SAFETY: j < len rows of LANES floats in st.
        let mut a = if first { _mm256_setzero_ps() } else { unsafe { _mm256_loadu_ps(st_ptr.add(j * LANES)) } };
        for (t, qv) in q.iter().enumerate() {
            // SAFETY: key j < len, dim t0 + t readable.
            let kv = unsafe { *k.add(j * rs + t0 + t) };
            a = _mm256_fmadd_ps(*qv, _mm256_set1_ps(kv), a);
        }
        // SAFETY: as the load above.
        unsafe { _mm256_storeu_ps(st_ptr.add(j * LANES), a) };
        j += 1;
    }
}

/// Phase 3 on output dims `t0..t0 + TC`: `ot[t0 + t] = inv * sum_j st[j] * v_j[t0 + t]`.
///
/// # Safety
/// As [`scores`], with `v` in place of `k`; `ot` holds `(t0 + TC) * 8` floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn values<const TC: usize>(st: &[f32], v: *const f32, rs: usize, t0: usize, inv: __m256, ot: &mut [f32]) {
    let len = st.len() / LANES;
    let mut acc = [_mm256_setzero_ps(); TC];
    for j in 0..len {
        // SAFETY: j < len rows of LANES floats in st.
        let p = unsafe { _mm256_loadu_ps(st.as_ptr().add(j * LANES)) };
        for (t, a) in acc.iter_mut().enumerate() {
            // SAFETY: value row j < len, dim t0 + t readable.
            let vv = unsafe { *v.add(j * rs + t0 + t) };
            *a = _mm256_fmadd_ps(p, _mm256_set1_ps(vv), *a);
        }
    }
    for (t, a) in acc.iter().enumerate() {
        // SAFETY: ot holds (t0 + TC) * LANES floats.
        unsafe { _mm256_storeu_ps(ot.as_mut_ptr().add((t0 + t) * LANES), _mm256_mul_ps(*a, inv)) };
    }
}

/// Calls `$f::<TC>($args)` for the chunk width `$tc`.
macro_rules! by_chunk {
    ($tc:expr, $f:ident, $($arg:expr),*) => {
        match $tc {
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
/// The CPU supports AVX2 and FMA; `out` points at a `[P, H * d]` buffer with
/// `P >= start + len`, and no other thread writes this job's (rows, head) block.
#[target_feature(enable = "avx2,fma")]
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
            // SAFETY: AVX2 + FMA (this function's contract); k's len keys have d dims.
            unsafe { by_chunk!(tc, scores, &s.qt, k, rs, t0, &mut s.st, t0 == 0) };
            t0 += tc;
        }
        let mut max = _mm256_set1_ps(f32::NEG_INFINITY);
        for row in s.st.chunks_exact(LANES) {
            // SAFETY: a row of LANES floats.
            max = _mm256_max_ps(max, unsafe { _mm256_loadu_ps(row.as_ptr()) });
        }
        let mut sum = _mm256_setzero_ps();
        for row in s.st.chunks_exact_mut(LANES) {
            // SAFETY: a row of LANES floats.
            let e = exp_neg(_mm256_sub_ps(unsafe { _mm256_loadu_ps(row.as_ptr()) }, max));
            // SAFETY: as the load.
            unsafe { _mm256_storeu_ps(row.as_mut_ptr(), e) };
            sum = _mm256_add_ps(sum, e);
        }
        let inv = _mm256_div_ps(_mm256_set1_ps(1.0), sum);
        let mut t0 = 0;
        while t0 < d {
            let tc = chunk(d - t0);
            // SAFETY: as the scores above, with v.
            unsafe { by_chunk!(tc, values, &s.st, v, rs, t0, inv, &mut s.ot) };
            t0 += tc;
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
