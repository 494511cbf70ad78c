//! Reduced-precision matrix products for frozen inference: `x W + b` with both operands
//! rounded to bfloat16 (round to nearest even) and every sum kept in f32.
//!
//! - On CPUs with AVX512-BF16 (AMD Zen 4 and later, Intel Cooper Lake / Sapphire Rapids and
//!   later) the product runs on `vdpbf16ps`, which multiplies 32 bf16 pairs and adds them
//!   into 16 f32 sums per instruction: twice the multiply-adds of an f32 FMA of the same
//!   width, and half the weight bytes to stream.
//! - Elsewhere it is *emulated*: the weight is stored rounded to bf16 values in f32, each
//!   input row is rounded the same way, and the f32 product runs on `gemm`. Products of
//!   two bf16 values are exact in f32, so the emulation computes the same quantity as the
//!   native kernel up to the order of the f32 sums (tested to agree to 1e-5 relative). It
//!   is as fast as f32, not faster: [`native`] says which path a CPU takes.
//!
//! The weight is packed once ([`PackedBf16::new`]): column panels of [`PANEL`] columns,
//! and within a panel, for each pair of weight rows (2p, 2p + 1), one u32 per column
//! holding `bf16(W[2p, c]) | bf16(W[2p + 1, c]) << 16`, the operand layout of
//! `vdpbf16ps`. An odd K gets a zero row.

use rayon::prelude::*;

use crate::gemm::{self, Threads, View, ViewMut};

/// Columns per packed panel: two 16-lane f32 accumulators per row.
pub const PANEL: usize = 32;
/// Rows per register tile of the AVX512-BF16 kernel (2 x MR accumulators + 2 weight
/// vectors + 1 broadcast fit the 32 vector registers).
const TILE_ROWS: usize = 12;
/// Rows of the input packed and run by one rayon task (at most; fewer when that leaves a
/// thread idle).
const TASK_ROWS: usize = 144;

/// `x` rounded to the nearest bf16 (ties to even), as its 16 bits. NaN stays NaN.
#[inline]
pub fn to_bf16_bits(x: f32) -> u16 {
    half::bf16::from_f32(x).to_bits()
}

/// `x` rounded to the nearest bf16 value (ties to even), returned as f32.
#[inline]
pub fn round_bf16(x: f32) -> f32 {
    half::bf16::from_f32(x).to_f32()
}

/// Whether this CPU runs the native AVX512-BF16 kernel (else the f32 emulation; also
/// when [`crate::cpu::SIMD_CAP_VAR`] caps the level below AVX-512).
pub fn native() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static NATIVE: OnceLock<bool> = OnceLock::new();
        // The level is AVX-512 only where avx512f is present (and not capped lower).
        *NATIVE.get_or_init(|| crate::cpu::isa() == crate::cpu::Isa::Avx512 && is_x86_feature_detected!("avx512bf16"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The path name, for `magvlaq doctor` and benchmark lines.
pub fn path_name() -> &'static str {
    if native() {
        "avx512-bf16 (vdpbf16ps)"
    } else {
        "emulated (bf16-rounded operands, f32 gemm)"
    }
}

/// Which kernel a packed weight runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Path {
    /// `vdpbf16ps` (only where [`native`] is true).
    Native,
    /// bf16-rounded f32 operands on `gemm`.
    Emulated,
}

impl Bf16Path {
    /// The fastest path this CPU has.
    pub fn detect() -> Self {
        if native() {
            Self::Native
        } else {
            Self::Emulated
        }
    }
}

#[derive(Debug, Clone)]
enum Storage {
    /// Panels of k-pairs (see the module doc): `panels * pairs * PANEL` u32.
    Packed(Vec<u32>),
    /// The weight `[k, n]`, each value rounded to bf16.
    Rounded(Vec<f32>),
}

/// A weight `[k, n]` prepared for bf16 products.
#[derive(Debug, Clone)]
pub struct PackedBf16 {
    storage: Storage,
    k: usize,
    n: usize,
}

impl PackedBf16 {
    /// Packs a row-major weight `[k, n]` for the fastest path of this CPU.
    ///
    /// # Panics
    /// When `weight.len() != k * n` (an internal invariant of the callers).
    pub fn new(weight: &[f32], k: usize, n: usize) -> Self {
        Self::with_path(weight, k, n, Bf16Path::detect())
    }

    /// As [`new`](Self::new) on a chosen path; `Native` on a CPU without AVX512-BF16
    /// falls back to `Emulated`.
    ///
    /// # Panics
    /// When `weight.len() != k * n`.
    pub fn with_path(weight: &[f32], k: usize, n: usize, path: Bf16Path) -> Self {
        assert_eq!(weight.len(), k * n, "bf16 weight is not [{k}, {n}]");
        let storage = match path {
            Bf16Path::Native if native() => Storage::Packed(pack(weight, k, n)),
            _ => Storage::Rounded(weight.iter().map(|&v| round_bf16(v)).collect()),
        };
        Self { storage, k, n }
    }

    /// Input width.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output width.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The path this weight runs on.
    pub fn path(&self) -> Bf16Path {
        match self.storage {
            Storage::Packed(_) => Bf16Path::Native,
            Storage::Rounded(_) => Bf16Path::Emulated,
        }
    }

    /// `out = [out +] x W [+ bias]`, x and W rounded to bf16, sums in f32.
    /// x: [rows, k], out: [rows, n], bias: [n]
    ///
    /// # Panics
    /// When the slice lengths do not fit those shapes.
    pub fn product(&self, x: &[f32], bias: Option<&[f32]>, out: &mut [f32], accumulate: bool) {
        let (k, n) = (self.k, self.n);
        assert!(k > 0 && x.len().is_multiple_of(k), "bf16 input is not [rows, {k}]");
        let rows = x.len() / k;
        assert_eq!(out.len(), rows * n, "bf16 output is not [{rows}, {n}]");
        assert!(bias.is_none_or(|b| b.len() == n), "bf16 bias is not [{n}]");
        if rows == 0 || n == 0 {
            return;
        }
        match &self.storage {
            Storage::Packed(panels) => packed_product(panels, k, n, x, bias, out, accumulate),
            Storage::Rounded(w) => emulated_product(w, k, n, x, bias, out, accumulate),
        }
    }
}

/// The panel layout of the module doc (one pass over the weight, two source rows at a
/// time, 32 contiguous lanes per inner loop).
fn pack(weight: &[f32], k: usize, n: usize) -> Vec<u32> {
    let pairs = k.div_ceil(2);
    let panels = n.div_ceil(PANEL);
    let mut out = vec![0u32; panels * pairs * PANEL];
    let zeros = vec![0f32; n];
    for p in 0..pairs {
        let r0 = &weight[2 * p * n..(2 * p + 1) * n];
        let r1 = if 2 * p + 1 < k { &weight[(2 * p + 1) * n..(2 * p + 2) * n] } else { &zeros[..] };
        for j in 0..panels {
            let (c0, c1) = (j * PANEL, (j * PANEL + PANEL).min(n));
            let dst = &mut out[(j * pairs + p) * PANEL..][..c1 - c0];
            for ((d, &a), &b) in dst.iter_mut().zip(&r0[c0..c1]).zip(&r1[c0..c1]) {
                *d = bf16_bits_fast(a) | (bf16_bits_fast(b) << 16);
            }
        }
    }
    out
}

/// As [`to_bf16_bits`] in a branch-free form the compiler vectorises (equal for every
/// input, NaN included; tested).
#[inline]
fn bf16_bits_fast(x: f32) -> u32 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) >> 16;
    if x.is_nan() {
        (b >> 16) | 0x40
    } else {
        rounded
    }
}

/// Rows `x` `[rows, k]` as bf16 pairs `[rows, pairs]` (an odd k padded with zero): the
/// portable form of the AVX-512 packing (tested equal to it).
#[cfg_attr(not(test), allow(dead_code))]
fn pack_rows(x: &[f32], k: usize, dst: &mut Vec<u32>) {
    let pairs = k.div_ceil(2);
    let rows = x.len() / k;
    dst.clear();
    dst.reserve(rows * pairs);
    for row in x.chunks_exact(k) {
        let mut it = row.chunks_exact(2);
        for pair in &mut it {
            dst.push(to_bf16_bits(pair[0]) as u32 | (to_bf16_bits(pair[1]) as u32) << 16);
        }
        if let [last] = it.remainder() {
            dst.push(to_bf16_bits(*last) as u32);
        }
    }
}

/// Rows per task: at most [`TASK_ROWS`], a multiple of [`TILE_ROWS`], and small enough
/// that every thread of the pool gets a task.
fn task_rows(rows: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    rows.div_ceil(threads).div_ceil(TILE_ROWS).max(1).saturating_mul(TILE_ROWS).min(TASK_ROWS)
}

#[allow(clippy::too_many_arguments)]
fn packed_product(
    panels: &[u32],
    k: usize,
    n: usize,
    x: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    accumulate: bool,
) {
    let rows = x.len() / k;
    let chunk = task_rows(rows);
    out.par_chunks_mut(chunk * n).zip(x.par_chunks(chunk * k)).for_each_init(Vec::new, |a, (o, xs)| {
        // SAFETY: `packed_product` is only reached through `Storage::Packed`, which
        // `with_path` builds only when `native()` found AVX-512F and AVX512-BF16; `a`
        // holds `o.len() / n` rows of `pairs` u32, `panels` the packed weight of k x n,
        // `o` the matching output rows, `bias` n values when present.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx512::pack_rows(xs, k, a);
            avx512::run(panels, k, n, a, bias, o, accumulate)
        };
        // Unreachable elsewhere: only x86-64 packs (`native()` is false on other targets).
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (panels, bias, accumulate, a, o, xs);
    });
}

fn emulated_product(w: &[f32], k: usize, n: usize, x: &[f32], bias: Option<&[f32]>, out: &mut [f32], accumulate: bool) {
    let rows = x.len() / k;
    let xr: Vec<f32> = x.par_iter().map(|&v| round_bf16(v)).collect();
    let dst = ViewMut { ptr: out.as_mut_ptr(), rs: n as isize, cs: 1 };
    // SAFETY: dst is rows x n inside `out`, lhs rows x k inside `xr`, rhs k x n inside
    // `w` (lengths checked by `product` and `with_path`); `out` aliases neither.
    unsafe {
        gemm::product(
            rows,
            n,
            k,
            dst,
            accumulate,
            View::rows(xr.as_ptr(), k),
            View::rows(w.as_ptr(), n),
            1.0,
            Threads::Pool,
        )
    };
    if let Some(b) = bias {
        out.par_chunks_mut(n).for_each(|row| row.iter_mut().zip(b).for_each(|(v, b)| *v += b));
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{PANEL, TILE_ROWS};

    /// As [`super::pack_rows`], 32 values per conversion (`vcvtne2ps2bf16`, round to
    /// nearest even; denormal inputs become zero).
    ///
    /// # Safety
    /// AVX-512F and AVX512-BF16 are present.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn pack_rows(x: &[f32], k: usize, dst: &mut Vec<u32>) {
        let pairs = k.div_ceil(2);
        let rows = x.len() / k;
        dst.clear();
        dst.resize(rows * pairs, 0);
        for (row, out) in x.chunks_exact(k).zip(dst.chunks_exact_mut(pairs)) {
            let whole = k / 32;
            for c in 0..whole {
                // SAFETY: floats 32c .. 32c + 32 lie in the row, pairs 16c .. 16c + 16 in
                // its output.
                unsafe {
                    let lo = _mm512_loadu_ps(row.as_ptr().add(32 * c));
                    let hi = _mm512_loadu_ps(row.as_ptr().add(32 * c + 16));
                    let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                    _mm512_storeu_si512(out.as_mut_ptr().add(16 * c) as *mut _, v);
                }
            }
            let tail = &row[32 * whole..];
            for (i, o) in out[16 * whole..].iter_mut().enumerate() {
                let at = |j: usize| tail.get(j).map_or(0, |&v| super::to_bf16_bits(v) as u32);
                *o = at(2 * i) | (at(2 * i + 1) << 16);
            }
        }
    }

    /// All panels over the task's rows: `a` `[rows, pairs]` bf16 pairs, `out` `[rows, n]`.
    ///
    /// # Safety
    /// AVX-512F and AVX512-BF16 are present; the buffers have the shapes stated.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn run(
        panels: &[u32],
        k: usize,
        n: usize,
        a: &[u32],
        bias: Option<&[f32]>,
        out: &mut [f32],
        accumulate: bool,
    ) {
        let pairs = k.div_ceil(2);
        let rows = out.len() / n;
        debug_assert_eq!(a.len(), rows * pairs);
        for j in 0..n.div_ceil(PANEL) {
            let c0 = j * PANEL;
            let cols = PANEL.min(n - c0);
            let panel = &panels[j * pairs * PANEL..(j + 1) * pairs * PANEL];
            let bias = bias.map(|b| &b[c0..c0 + cols]);
            let mut r0 = 0;
            while r0 < rows {
                let tile = TILE_ROWS.min(rows - r0);
                let a = &a[r0 * pairs..(r0 + tile) * pairs];
                let o = &mut out[r0 * n + c0..];
                // SAFETY: forwarded; the tile's rows and columns lie inside the buffers.
                unsafe {
                    match tile {
                        12 => tile_kernel::<12>(a, pairs, panel, o, n, cols, bias, accumulate),
                        11 => tile_kernel::<11>(a, pairs, panel, o, n, cols, bias, accumulate),
                        10 => tile_kernel::<10>(a, pairs, panel, o, n, cols, bias, accumulate),
                        9 => tile_kernel::<9>(a, pairs, panel, o, n, cols, bias, accumulate),
                        8 => tile_kernel::<8>(a, pairs, panel, o, n, cols, bias, accumulate),
                        7 => tile_kernel::<7>(a, pairs, panel, o, n, cols, bias, accumulate),
                        6 => tile_kernel::<6>(a, pairs, panel, o, n, cols, bias, accumulate),
                        5 => tile_kernel::<5>(a, pairs, panel, o, n, cols, bias, accumulate),
                        4 => tile_kernel::<4>(a, pairs, panel, o, n, cols, bias, accumulate),
                        3 => tile_kernel::<3>(a, pairs, panel, o, n, cols, bias, accumulate),
                        2 => tile_kernel::<2>(a, pairs, panel, o, n, cols, bias, accumulate),
                        _ => tile_kernel::<1>(a, pairs, panel, o, n, cols, bias, accumulate),
                    }
                }
                r0 += tile;
            }
        }
    }

    /// One register tile: `MR` rows x one panel (`cols` <= 32 valid columns).
    ///
    /// # Safety
    /// As [`run`]; `a` holds `MR * pairs` u32, `panel` `pairs * PANEL`, `out` reaches
    /// row `MR - 1`, column `cols - 1` at row stride `n`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[inline]
    unsafe fn tile_kernel<const MR: usize>(
        a: &[u32],
        pairs: usize,
        panel: &[u32],
        out: &mut [f32],
        n: usize,
        cols: usize,
        bias: Option<&[f32]>,
        accumulate: bool,
    ) {
        debug_assert!(a.len() >= MR * pairs && panel.len() >= pairs * PANEL);
        debug_assert!(out.len() >= (MR - 1) * n + cols);
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        let ap = a.as_ptr();
        let bp = panel.as_ptr();
        for p in 0..pairs {
            // SAFETY: p < pairs, so both vectors lie inside the panel, and every
            // broadcast `ap + r * pairs + p` (r < MR) inside `a`.
            unsafe {
                let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.add(p * PANEL) as *const _));
                let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.add(p * PANEL + 16) as *const _));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ap.add(r * pairs + p) as i32));
                    acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                    acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
                }
            }
        }
        let masks = [lanes(cols.min(16)), lanes(cols.saturating_sub(16))];
        let op = out.as_mut_ptr();
        for (r, acc) in acc.iter().enumerate() {
            for (half, (&sum, &mask)) in acc.iter().zip(&masks).enumerate() {
                if mask == 0 {
                    continue;
                }
                let off = half * 16;
                // SAFETY: the masked lanes are columns < cols of row r, inside `out` and
                // `bias` (which has `cols` values).
                unsafe {
                    let mut v = sum;
                    if let Some(b) = bias {
                        v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mask, b.as_ptr().add(off)));
                    }
                    let dst = op.add(r * n + off);
                    if accumulate {
                        v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mask, dst));
                    }
                    _mm512_mask_storeu_ps(dst, mask, v);
                }
            }
        }
    }

    /// A mask of the first `count` (<= 16) lanes.
    #[inline]
    fn lanes(count: usize) -> __mmask16 {
        if count >= 16 {
            u16::MAX
        } else {
            (1u16 << count) - 1
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// f64 brute force of `[init +] x W + b` over the bf16-rounded operands.
    fn reference(x: &[f32], w: &[f32], b: Option<&[f32]>, init: Option<&[f32]>, k: usize, n: usize) -> Vec<f32> {
        let rows = x.len() / k;
        let mut out = vec![0f32; rows * n];
        for i in 0..rows {
            for j in 0..n {
                let mut s: f64 =
                    (0..k).map(|p| round_bf16(x[i * k + p]) as f64 * round_bf16(w[p * n + j]) as f64).sum();
                s += b.map_or(0.0, |b| b[j] as f64);
                s += init.map_or(0.0, |o| o[i * n + j] as f64);
                out[i * n + j] = s as f32;
            }
        }
        out
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: ties go to the even (1.0).
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0), 1.0);
        // 1 + 3 * 2^-8 lies halfway between 1 + 2^-7 and 1 + 2^-6: to 1 + 2^-6 (even).
        assert_eq!(round_bf16(1.0 + 3.0 / 256.0), 1.0 + 1.0 / 64.0);
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0 + 1e-6), 1.0 + 1.0 / 128.0);
        assert_eq!(to_bf16_bits(-2.0), 0xC000);
        assert!(round_bf16(f32::NAN).is_nan());
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn vector_row_packing_equals_the_portable_one() {
        if !native() {
            eprintln!("no AVX512-BF16 here: the vector packing is not run");
            return;
        }
        for k in [1, 2, 31, 32, 33, 64, 95] {
            let x = values(3 * k, k as u64);
            let (mut a, mut b) = (Vec::new(), Vec::new());
            pack_rows(&x, k, &mut a);
            // SAFETY: native() found AVX-512F and AVX512-BF16.
            unsafe { avx512::pack_rows(&x, k, &mut b) };
            assert_eq!(a, b, "k = {k}");
        }
    }

    #[test]
    fn fast_rounding_equals_half() {
        let specials = [0.0, -0.0, 1.0, -1.5, f32::MAX, f32::MIN_POSITIVE, 1e-40, f32::INFINITY, f32::NEG_INFINITY];
        let mut xs: Vec<f32> = specials.to_vec();
        xs.extend(values(10_000, 9).iter().map(|v| v * 1e3));
        // Every tie and near-tie pattern of the low 16 bits around a few exponents.
        for hi in [0x3F80u32, 0x4049, 0xC2F6, 0x0001] {
            for lo in [0x0000u32, 0x7FFF, 0x8000, 0x8001, 0xFFFF] {
                xs.push(f32::from_bits(hi << 16 | lo));
            }
        }
        for x in xs {
            assert_eq!(bf16_bits_fast(x) as u16, to_bf16_bits(x), "{x:e} ({:#x})", x.to_bits());
        }
        for nan in [f32::NAN, f32::from_bits(0x7F80_0001), f32::from_bits(0xFFC0_1234)] {
            assert!(half::bf16::from_bits(bf16_bits_fast(nan) as u16).is_nan());
        }
    }

    #[test]
    fn packing_follows_the_pair_layout() {
        // k = 3 (odd: a zero row pads the last pair), n = 33 (two panels, one column in
        // the second).
        let (k, n) = (3, 33);
        let w: Vec<f32> = (0..k * n).map(|i| i as f32).collect();
        let p = pack(&w, k, n);
        let pairs = 2;
        assert_eq!(p.len(), 2 * pairs * PANEL);
        let lo = |v: u32| half::bf16::from_bits(v as u16).to_f32();
        let hi = |v: u32| half::bf16::from_bits((v >> 16) as u16).to_f32();
        // Panel 0, pair 0, column 5: W[0, 5] and W[1, 5].
        assert_eq!((lo(p[5]), hi(p[5])), (5.0, 38.0));
        // Panel 0, pair 1, column 5: W[2, 5] and the zero pad.
        assert_eq!((lo(p[PANEL + 5]), hi(p[PANEL + 5])), (71.0, 0.0));
        // Panel 1, pair 0, lane 0 is column 32; lane 1 is past n.
        let base = pairs * PANEL;
        assert_eq!((lo(p[base]), hi(p[base])), (32.0, 65.0));
        assert_eq!(p[base + 1], 0);
    }

    /// Both paths against the brute force, over ragged shapes (odd k, partial panels,
    /// partial row tiles), with and without bias and accumulation, on 1 and 2 threads.
    #[test]
    fn products_equal_brute_force_on_every_path() {
        let shapes = [(1, 1, 1), (5, 3, 17), (13, 64, 32), (25, 7, 50), (150, 96, 70), (301, 40, 96)];
        for &(rows, k, n) in &shapes {
            let x = values(rows * k, 1);
            let w = values(k * n, 2);
            let b = values(n, 3);
            let init = values(rows * n, 4);
            for path in [Bf16Path::Native, Bf16Path::Emulated] {
                let packed = PackedBf16::with_path(&w, k, n, path);
                for threads in [1, 2] {
                    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
                    for (bias, accumulate) in [(None, false), (Some(&b[..]), false), (Some(&b[..]), true)] {
                        let mut out = init.clone();
                        pool.install(|| packed.product(&x, bias, &mut out, accumulate));
                        let want = reference(&x, &w, bias, accumulate.then_some(&init[..]), k, n);
                        let err = out.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                        assert!(err < 1e-5 * (k as f32).sqrt().max(1.0), "{rows}x{k}x{n} {path:?}: max error {err}");
                    }
                }
            }
        }
    }

    /// The native kernel and the emulation compute one quantity: on a wide product they
    /// agree to f32 summation-order error, far below the bf16 rounding itself.
    #[test]
    fn native_and_emulated_paths_agree() {
        let (rows, k, n) = (97, 384, 160);
        let x = values(rows * k, 5);
        let w = values(k * n, 6);
        let native = PackedBf16::with_path(&w, k, n, Bf16Path::Native);
        let emulated = PackedBf16::with_path(&w, k, n, Bf16Path::Emulated);
        let mut a = vec![0f32; rows * n];
        let mut b = vec![0f32; rows * n];
        native.product(&x, None, &mut a, false);
        emulated.product(&x, None, &mut b, false);
        let scale = b.iter().map(|v| v.abs()).fold(0f32, f32::max);
        let err = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(err <= 1e-5 * scale, "paths differ by {err} (scale {scale})");
        // And the rounding is real: the f32 product differs by more than that.
        let exact: Vec<f32> =
            (0..rows * n).map(|idx| (0..k).map(|p| x[(idx / n) * k + p] * w[p * n + idx % n]).sum()).collect();
        let rounding = exact.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(rounding > 1e-3 * scale, "bf16 rounding {rounding} not visible (scale {scale})");
        eprintln!("bf16 path on this CPU: {} ({:?})", path_name(), native.path());
    }
}
