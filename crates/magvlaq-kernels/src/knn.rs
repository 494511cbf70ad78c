//! Inner products of a few queries with a block of rows, for the streaming search.
//!
//! `dot_block` computes `scores[i * n + j] = queries[i] . rows[j]` with register tiles of
//! `R` rows x `Q` queries: every row vector loaded from memory is multiplied with `Q`
//! queries while it sits in a register, so a batch of queries costs one pass over the
//! rows. The kernel is chosen at run time: AVX-512F, AVX2 + FMA, or portable lanes.
//! `dot_block_f16` does the same for f16 rows, widening each vector as it is loaded
//! (AVX-512F, or AVX2 + FMA + F16C), so that f16 rows are read from memory once and
//! never written back as f32.
//!
//! Summation order: each pair sums `lanes` interleaved partial sums (16 for AVX-512, 8
//! otherwise) over the dimension, then adds the lanes. The order depends only on the
//! kernel and the dimension, never on the tiling, the block or the thread, so results
//! are deterministic on a given machine.

// Register tiles read best with explicit indices.
#![allow(clippy::needless_range_loop)]

use half::f16;

use crate::cpu::{self, Isa};

/// Independent partial sums of [`dot`] (the compiler keeps one register each).
const DOT_LANES: usize = 8;

/// Dot product of two equal-length slices, f32 with 8 independent partial sums.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; DOT_LANES];
    let (ac, ar) = (a.chunks_exact(DOT_LANES), a.len() - a.len() % DOT_LANES);
    for (x, y) in ac.zip(b.chunks_exact(DOT_LANES)) {
        for l in 0..DOT_LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f32 = a[ar..].iter().zip(&b[ar..]).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// Which implementation the CPU supports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// 16 f32 lanes, fused multiply-add, masked tails.
    #[cfg(target_arch = "x86_64")]
    Avx512,
    /// 8 f32 lanes, fused multiply-add, masked tails (with F16C, which every AVX2 CPU has
    /// but is checked all the same).
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    /// Plain Rust (8 independent partial sums, vectorised by the compiler).
    Portable,
}

impl Kernel {
    /// The fastest kernel this CPU runs (the crate's one probe, [`cpu::isa`]).
    pub fn detect() -> Self {
        match cpu::isa() {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => Self::Avx512,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => Self::Avx2Fma,
            _ => Self::Portable,
        }
    }

    /// Every kernel this CPU runs, portable first (for tests that compare them).
    pub fn available() -> Vec<Self> {
        let mut k = vec![Self::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if cpu::supports(Isa::Avx2) {
                k.push(Self::Avx2Fma);
            }
            if cpu::supports(Isa::Avx512) {
                k.push(Self::Avx512);
            }
        }
        k
    }

    /// Its name, as `magvlaq doctor` prints it.
    pub fn name(self) -> &'static str {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => "avx512 (16 lanes)",
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma => "avx2+fma+f16c (8 lanes)",
            Self::Portable => "portable",
        }
    }

    /// Queries per register tile. With more queries than this, every row is loaded
    /// once per query group, so f16 rows are better widened once per block first.
    pub fn tile_queries(self) -> usize {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => x86::TILE_QUERIES_512,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma => x86::TILE_QUERIES_256,
            Self::Portable => 1,
        }
    }

    /// Whether [`dot_block_f16`] runs on this kernel (else widen the rows first).
    pub fn reads_f16(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma => true,
            Self::Portable => false,
        }
    }
}

/// `scores[i * n + j] = queries[i] . rows[j]`: queries `[m, dim]`, rows `[n, dim]`,
/// scores `[m, n]`, all row-major.
///
/// # Panics
/// When the slice lengths do not match `m`, `n` and `dim` (an internal invariant; the
/// lengths guard the raw-pointer kernels).
pub fn dot_block(kernel: Kernel, queries: &[f32], rows: &[f32], dim: usize, scores: &mut [f32]) {
    assert!(dim > 0 && queries.len().is_multiple_of(dim) && rows.len().is_multiple_of(dim), "block shapes");
    let (m, n) = (queries.len() / dim, rows.len() / dim);
    assert_eq!(scores.len(), m * n, "score block shape");
    match kernel {
        // SAFETY: the CPU features were detected by `Kernel::detect` (the only way to
        // get these variants); the shapes were checked above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { x86::dot_block_avx512::<ELEM_F32>(queries, rows.as_ptr().cast(), n, dim, scores) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { x86::dot_block_avx2::<ELEM_F32>(queries, rows.as_ptr().cast(), n, dim, scores) },
        Kernel::Portable => {
            for (q, out) in queries.chunks_exact(dim).zip(scores.chunks_exact_mut(n)) {
                for (r, s) in rows.chunks_exact(dim).zip(out) {
                    *s = dot(q, r);
                }
            }
        }
    }
}

/// As [`dot_block`] with f16 rows `[n, dim]`, widened exactly as they are loaded: the
/// scores equal those of [`dot_block`] on the widened rows, bit for bit.
///
/// # Panics
/// When the shapes do not match (as [`dot_block`]) or `kernel.reads_f16()` is false.
pub fn dot_block_f16(kernel: Kernel, queries: &[f32], rows: &[f16], dim: usize, scores: &mut [f32]) {
    narrow_block::<ELEM_F16>(kernel, queries, rows.as_ptr().cast(), rows.len(), dim, scores);
}

/// As [`dot_block`] with int8 rows `[n, dim]` and one scale per row `[n]` (the
/// retrieval crate's quantised rows: value = scale * byte): `scores[i * n + j] =
/// scales[j] * (queries[i] . rows[j])`, each byte widened as it is loaded. Equal to
/// [`dot_block`] on the dequantised rows up to f32 rounding (the scale is applied once,
/// after the sum).
///
/// # Panics
/// When the shapes do not match (as [`dot_block`], and `scales` one per row) or
/// `kernel.reads_f16()` is false (the same kernels read int8).
pub fn dot_block_i8(kernel: Kernel, queries: &[f32], rows: &[i8], scales: &[f32], dim: usize, scores: &mut [f32]) {
    assert_eq!(scales.len() * dim, rows.len(), "one scale per row");
    let n = narrow_block::<ELEM_I8>(kernel, queries, rows.as_ptr().cast(), rows.len(), dim, scores);
    for out in scores.chunks_exact_mut(n.max(1)) {
        for (s, &scale) in out.iter_mut().zip(scales) {
            *s *= scale;
        }
    }
}

/// Row element types of the kernels' const parameter `E`.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const ELEM_F32: u8 = 0;
const ELEM_F16: u8 = 1;
const ELEM_I8: u8 = 2;

/// The shape checks and dispatch of the narrow-row kernels: `rows` points at `len`
/// elements of type `E` (`[n, dim]`); returns `n`.
fn narrow_block<const E: u8>(
    kernel: Kernel,
    queries: &[f32],
    rows: *const u8,
    len: usize,
    dim: usize,
    scores: &mut [f32],
) -> usize {
    assert!(dim > 0 && queries.len().is_multiple_of(dim) && len.is_multiple_of(dim), "block shapes");
    let (m, n) = (queries.len() / dim, len / dim);
    assert_eq!(scores.len(), m * n, "score block shape");
    assert!(kernel.reads_f16(), "kernel {kernel:?} does not read narrow rows");
    match kernel {
        // SAFETY: features detected by `Kernel::detect` (AVX-512F; or AVX2, FMA and
        // F16C); `rows` holds `len` elements of type `E` (the callers' slices), shapes
        // checked above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { x86::dot_block_avx512::<E>(queries, rows, n, dim, scores) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { x86::dot_block_avx2::<E>(queries, rows, n, dim, scores) },
        Kernel::Portable => {}
    }
    n
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    #![allow(clippy::needless_range_loop)]
    use std::arch::x86_64::*;

    use super::{ELEM_F16, ELEM_I8};

    /// Bytes per row element of type `E`.
    const fn elem_size(e: u8) -> usize {
        match e {
            ELEM_F16 => 2,
            ELEM_I8 => 1,
            _ => 4,
        }
    }

    /// Rows per register tile (both kernels).
    const TILE_ROWS: usize = 4;
    /// Queries per register tile, AVX-512 (32 zmm registers: 16 accumulators, 4 rows, 1 query).
    pub(super) const TILE_QUERIES_512: usize = 4;
    /// Queries per register tile, AVX2 (16 ymm registers: 8 accumulators, 4 rows, 1 query).
    pub(super) const TILE_QUERIES_256: usize = 2;
    const LANES_512: usize = 16;
    const LANES_256: usize = 8;

    /// 16 row values at `rows` (f32, or f16 when `F16`; element offset `at`) as f32.
    ///
    /// # Safety
    /// AVX-512F available; 16 elements readable at `at`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn load512<const E: u8>(rows: *const u8, at: usize) -> __m512 {
        match E {
            ELEM_F16 => _mm512_cvtph_ps(_mm256_loadu_si256(rows.cast::<u16>().add(at).cast())),
            ELEM_I8 => _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(rows.add(at).cast()))),
            _ => _mm512_loadu_ps(rows.cast::<f32>().add(at)),
        }
    }

    /// The last `rem < 16` row values at `at`, zero-filled: masked for f32; for f16 (a
    /// 16-bit masked load needs AVX-512BW) through a zeroed stack copy.
    ///
    /// # Safety
    /// AVX-512F available; `rem` elements readable at `at`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn load512_tail<const E: u8>(rows: *const u8, at: usize, rem: usize, mask: __mmask16) -> __m512 {
        match E {
            ELEM_F16 => {
                let mut tmp = [0u16; LANES_512];
                std::ptr::copy_nonoverlapping(rows.cast::<u16>().add(at), tmp.as_mut_ptr(), rem);
                _mm512_cvtph_ps(_mm256_loadu_si256(tmp.as_ptr().cast()))
            }
            ELEM_I8 => {
                let mut tmp = [0u8; LANES_512];
                std::ptr::copy_nonoverlapping(rows.add(at), tmp.as_mut_ptr(), rem);
                _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(tmp.as_ptr().cast())))
            }
            _ => _mm512_maskz_loadu_ps(mask, rows.cast::<f32>().add(at)),
        }
    }

    /// One tile: `out[qi * n + i] = q_qi . r_i` for `i < R`, `qi < Q`.
    ///
    /// # Safety
    /// AVX-512F available; `rows` points at `R` rows (f32, or f16 when `F16`) and `qs` at
    /// `Q` f32 queries of `dim` values each (row stride `dim`); `out` at a `[Q, n]` block
    /// with `R <= n` columns writable from column 0.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile_avx512<const R: usize, const Q: usize, const E: u8>(
        rows: *const u8,
        qs: *const f32,
        dim: usize,
        out: *mut f32,
        n: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); R]; Q];
        let mut r = [_mm512_setzero_ps(); R];
        let full = dim - dim % LANES_512;
        let mut d = 0;
        while d < full {
            for i in 0..R {
                r[i] = load512::<E>(rows, i * dim + d);
            }
            for qi in 0..Q {
                let qv = _mm512_loadu_ps(qs.add(qi * dim + d));
                for i in 0..R {
                    acc[qi][i] = _mm512_fmadd_ps(r[i], qv, acc[qi][i]);
                }
            }
            d += LANES_512;
        }
        if d < dim {
            // Masked-off lanes are neither read nor faulted.
            let mask: __mmask16 = ((1u32 << (dim - d)) - 1) as __mmask16;
            for i in 0..R {
                r[i] = load512_tail::<E>(rows, i * dim + d, dim - d, mask);
            }
            for qi in 0..Q {
                let qv = _mm512_maskz_loadu_ps(mask, qs.add(qi * dim + d));
                for i in 0..R {
                    acc[qi][i] = _mm512_fmadd_ps(r[i], qv, acc[qi][i]);
                }
            }
        }
        for qi in 0..Q {
            for i in 0..R {
                *out.add(qi * n + i) = _mm512_reduce_add_ps(acc[qi][i]);
            }
        }
    }

    /// See [`super::dot_block`]: `rows` holds `n` rows of `dim` f32 (f16 when `F16`).
    ///
    /// # Safety
    /// AVX-512F available; the shapes checked by the caller.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dot_block_avx512<const E: u8>(
        queries: &[f32],
        rows: *const u8,
        n: usize,
        dim: usize,
        scores: &mut [f32],
    ) {
        let m = queries.len() / dim;
        let size = elem_size(E);
        let (r, q, out) = (rows, queries.as_ptr(), scores.as_mut_ptr());
        // Row tiles outer, query groups inner: the tile's rows stay in L1 while every
        // query group reads them. `n` is the row stride of the score block.
        let mut j = 0;
        while j < n {
            let full = j + TILE_ROWS <= n;
            let mut i = 0;
            while i < m {
                let nq = TILE_QUERIES_512.min(m - i);
                let (rp, qp, op) = (r.add(j * dim * size), q.add(i * dim), out.add(i * n + j));
                match (full, nq) {
                    (true, 4) => tile_avx512::<TILE_ROWS, 4, E>(rp, qp, dim, op, n),
                    (true, 3) => tile_avx512::<TILE_ROWS, 3, E>(rp, qp, dim, op, n),
                    (true, 2) => tile_avx512::<TILE_ROWS, 2, E>(rp, qp, dim, op, n),
                    (true, _) => tile_avx512::<TILE_ROWS, 1, E>(rp, qp, dim, op, n),
                    (false, 4) => tile_avx512::<1, 4, E>(rp, qp, dim, op, n),
                    (false, 3) => tile_avx512::<1, 3, E>(rp, qp, dim, op, n),
                    (false, 2) => tile_avx512::<1, 2, E>(rp, qp, dim, op, n),
                    (false, _) => tile_avx512::<1, 1, E>(rp, qp, dim, op, n),
                }
                i += nq;
            }
            j += if full { TILE_ROWS } else { 1 };
        }
    }

    /// Horizontal sum of 8 lanes: (lo + hi) halves, then pairs, then the last two.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn hsum256(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// 8 row values at element offset `at` as f32 (f16 when `F16`).
    ///
    /// # Safety
    /// AVX2, FMA and (for f16) F16C available; 8 elements readable at `at`.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load256<const E: u8>(rows: *const u8, at: usize) -> __m256 {
        match E {
            ELEM_F16 => _mm256_cvtph_ps(_mm_loadu_si128(rows.cast::<u16>().add(at).cast())),
            ELEM_I8 => _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(rows.add(at).cast()))),
            _ => _mm256_loadu_ps(rows.cast::<f32>().add(at)),
        }
    }

    /// The last `rem < 8` row values at `at`, zero-filled.
    ///
    /// # Safety
    /// As [`load256`], `rem` elements readable at `at`.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load256_tail<const E: u8>(rows: *const u8, at: usize, rem: usize, mask: __m256i) -> __m256 {
        match E {
            ELEM_F16 => {
                let mut tmp = [0u16; LANES_256];
                std::ptr::copy_nonoverlapping(rows.cast::<u16>().add(at), tmp.as_mut_ptr(), rem);
                _mm256_cvtph_ps(_mm_loadu_si128(tmp.as_ptr().cast()))
            }
            ELEM_I8 => {
                let mut tmp = [0u8; 16];
                std::ptr::copy_nonoverlapping(rows.add(at), tmp.as_mut_ptr(), rem);
                _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(tmp.as_ptr().cast())))
            }
            _ => _mm256_maskload_ps(rows.cast::<f32>().add(at), mask),
        }
    }

    /// As [`tile_avx512`] with 8 lanes.
    ///
    /// # Safety
    /// AVX2, FMA and (for f16) F16C available; pointers as for [`tile_avx512`].
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn tile_avx2<const R: usize, const Q: usize, const E: u8>(
        rows: *const u8,
        qs: *const f32,
        dim: usize,
        out: *mut f32,
        n: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); R]; Q];
        let mut r = [_mm256_setzero_ps(); R];
        let full = dim - dim % LANES_256;
        let mut d = 0;
        while d < full {
            for i in 0..R {
                r[i] = load256::<E>(rows, i * dim + d);
            }
            for qi in 0..Q {
                let qv = _mm256_loadu_ps(qs.add(qi * dim + d));
                for i in 0..R {
                    acc[qi][i] = _mm256_fmadd_ps(r[i], qv, acc[qi][i]);
                }
            }
            d += LANES_256;
        }
        if d < dim {
            let rem = (dim - d) as i32;
            // Lanes below `rem` have the sign bit set: those are loaded, the rest read as 0.
            let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rem), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
            for i in 0..R {
                r[i] = load256_tail::<E>(rows, i * dim + d, dim - d, mask);
            }
            for qi in 0..Q {
                let qv = _mm256_maskload_ps(qs.add(qi * dim + d), mask);
                for i in 0..R {
                    acc[qi][i] = _mm256_fmadd_ps(r[i], qv, acc[qi][i]);
                }
            }
        }
        for qi in 0..Q {
            for i in 0..R {
                *out.add(qi * n + i) = hsum256(acc[qi][i]);
            }
        }
    }

    /// See [`dot_block_avx512`].
    ///
    /// # Safety
    /// AVX2, FMA and (for f16) F16C available; the shapes checked by the caller.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn dot_block_avx2<const E: u8>(
        queries: &[f32],
        rows: *const u8,
        n: usize,
        dim: usize,
        scores: &mut [f32],
    ) {
        let m = queries.len() / dim;
        let size = elem_size(E);
        let (r, q, out) = (rows, queries.as_ptr(), scores.as_mut_ptr());
        let mut j = 0;
        while j < n {
            let full = j + TILE_ROWS <= n;
            let mut i = 0;
            while i < m {
                let nq = TILE_QUERIES_256.min(m - i);
                let (rp, qp, op) = (r.add(j * dim * size), q.add(i * dim), out.add(i * n + j));
                match (full, nq) {
                    (true, 2) => tile_avx2::<TILE_ROWS, 2, E>(rp, qp, dim, op, n),
                    (true, _) => tile_avx2::<TILE_ROWS, 1, E>(rp, qp, dim, op, n),
                    (false, 2) => tile_avx2::<1, 2, E>(rp, qp, dim, op, n),
                    (false, _) => tile_avx2::<1, 1, E>(rp, qp, dim, op, n),
                }
                i += nq;
            }
            j += if full { TILE_ROWS } else { 1 };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` integers in [-3, 3] as f32 (every product and sum is exact in f32), from a
    /// seeded linear congruential sequence.
    fn small_ints(state: &mut u64, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                ((*state >> 33) % 7) as f32 - 3.0
            })
            .collect()
    }

    /// Integer data: every kernel equals the f64 loops exactly, for every tail and tile
    /// remainder (dims not multiples of 8 or 16, row and query counts not multiples of 4);
    /// the f16 kernels equal the f32 ones.
    #[test]
    fn kernels_equal_loops_on_all_shapes() {
        let mut rng = 11u64;
        let kernels = Kernel::available();
        println!("k-NN kernels tested on this CPU: {kernels:?}");
        for kernel in kernels {
            for dim in [1, 3, 8, 15, 16, 17, 31, 33, 64, 100] {
                for (m, n) in [(1, 1), (1, 7), (2, 4), (3, 9), (5, 13), (9, 2)] {
                    let q = small_ints(&mut rng, m * dim);
                    let r = small_ints(&mut rng, n * dim);
                    let mut s = vec![f32::NAN; m * n];
                    dot_block(kernel, &q, &r, dim, &mut s);
                    if kernel.reads_f16() {
                        let h: Vec<f16> = r.iter().map(|&v| f16::from_f32(v)).collect();
                        let mut s16 = vec![f32::NAN; m * n];
                        dot_block_f16(kernel, &q, &h, dim, &mut s16);
                        assert_eq!(s16, s, "{kernel:?} f16 dim={dim} m={m} n={n}");
                        // The same integers as bytes with power-of-two scales: exact too.
                        let b: Vec<i8> = r.iter().map(|&v| v as i8).collect();
                        let scales: Vec<f32> = (0..n).map(|j| [1.0, 0.5, 2.0, 0.25][j % 4]).collect();
                        let mut s8 = vec![f32::NAN; m * n];
                        dot_block_i8(kernel, &q, &b, &scales, dim, &mut s8);
                        let want8: Vec<f32> = s.iter().enumerate().map(|(k, v)| v * scales[k % n]).collect();
                        assert_eq!(s8, want8, "{kernel:?} i8 dim={dim} m={m} n={n}");
                    }
                    for i in 0..m {
                        for j in 0..n {
                            let want: f64 =
                                (0..dim).map(|d| f64::from(q[i * dim + d]) * f64::from(r[j * dim + d])).sum();
                            assert_eq!(f64::from(s[i * n + j]), want, "{kernel:?} dim={dim} m={m} n={n} ({i}, {j})");
                        }
                    }
                }
            }
        }
    }
}
