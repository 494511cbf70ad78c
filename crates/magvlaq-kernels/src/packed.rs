//! f32 products against a weight packed once, for the frozen dense layers on CPUs with
//! AVX2 + FMA but not AVX-512: `out = [out +] x W [+ bias]`.
//!
//! `gemm`'s AVX2 kernels pack both operands on every call and ran the dense layers of a
//! ViT-S block at ~0.67 of the machine's FMA peak (2 cores, 2026-12-24). A frozen layer's
//! weight never changes, so it is packed here once, into panels of [`PANEL`] columns
//! (`[k][PANEL]` each, contiguous, zero-padded), and the inputs are read in place. Each
//! register tile is [`TILE_ROWS`] rows x one panel (6 x 2 vectors: 12 accumulators, 2 weight
//! loads, 1 broadcast of the 16 registers); tasks of rows that fit the L2 cache run on the
//! rayon pool, every panel over every row tile of the task.
//!
//! Where the CPU has AVX-512, `gemm`'s AVX-512 kernels stay (they ran at ~0.8 of the
//! 2048^3 product there); where it has neither, the portable path is `gemm` too.

use rayon::prelude::*;

use crate::cpu::{self, Isa};

/// Columns per packed panel (two 8-lane vectors).
pub const PANEL: usize = 16;
/// Rows per register tile.
const TILE_ROWS: usize = 6;
/// Bytes of input rows one task keeps in the L2 cache.
const TASK_BYTES: usize = 192 * 1024;
/// Most rows per task.
const TASK_ROWS: usize = 120;
/// Input columns per pass (deeper products run in passes that add into the output, so
/// a panel's slice, `KC x PANEL` floats, stays in the L1 cache).
const KC: usize = 384;

/// Whether this CPU takes the packed path (AVX2 + FMA without AVX-512).
pub fn preferred() -> bool {
    cpu::isa() == Isa::Avx2
}

/// The frozen f32 dense layers' path, for `magvlaq doctor` and benchmark lines.
pub fn path_name() -> &'static str {
    if preferred() {
        "packed once, avx2+fma (6 x 16 tiles)"
    } else {
        "gemm (packs per call)"
    }
}

/// A weight `[k, n]` packed into panels of [`PANEL`] columns.
#[derive(Debug, Clone)]
pub struct PackedF32 {
    panels: Vec<f32>,
    k: usize,
    n: usize,
}

impl PackedF32 {
    /// Packs `weight` `[k, n]` row-major.
    ///
    /// # Panics
    /// When `weight` is not `k * n` values.
    pub fn new(weight: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(weight.len(), k * n, "weight is not [{k}, {n}]");
        let count = n.div_ceil(PANEL);
        let mut panels = vec![0f32; count * k * PANEL];
        panels.par_chunks_mut(k * PANEL).enumerate().for_each(|(j, panel)| {
            let (c0, c1) = (j * PANEL, (j * PANEL + PANEL).min(n));
            for (p, dst) in panel.chunks_exact_mut(PANEL).enumerate() {
                dst[..c1 - c0].copy_from_slice(&weight[p * n + c0..p * n + c1]);
            }
        });
        Self { panels, k, n }
    }

    /// Input width.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output width.
    pub fn n(&self) -> usize {
        self.n
    }

    /// `out = [out +] x W [+ bias]`. x: [rows, k], out: [rows, n], bias: [n]
    ///
    /// # Panics
    /// When the slice lengths do not fit those shapes, or the CPU lacks AVX2 + FMA.
    pub fn product(&self, x: &[f32], bias: Option<&[f32]>, out: &mut [f32], accumulate: bool) {
        let (k, n) = (self.k, self.n);
        assert!(k > 0 && x.len().is_multiple_of(k), "input is not [rows, {k}]");
        let rows = x.len() / k;
        assert_eq!(out.len(), rows * n, "output is not [{rows}, {n}]");
        assert!(bias.is_none_or(|b| b.len() == n), "bias is not [{n}]");
        assert!(cpu::supports(Isa::Avx2), "the packed f32 product needs AVX2 + FMA");
        if rows == 0 || n == 0 {
            return;
        }
        let chunk = task_rows(rows, k);
        out.par_chunks_mut(chunk * n).zip(x.par_chunks(chunk * k)).for_each(|(o, xs)| {
            // SAFETY: AVX2 + FMA asserted above; `xs` holds `o.len() / n` rows of k,
            // the panels the packed k x n weight, bias n values when present.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                avx2::run(&self.panels, k, n, xs, bias, o, accumulate)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (bias, accumulate, o, xs);
        });
    }
}

/// Rows per task: a multiple of [`TILE_ROWS`] whose inputs fit [`TASK_BYTES`], at most
/// [`TASK_ROWS`], and small enough that every thread of the pool gets a task.
fn task_rows(rows: usize, k: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let cache = (TASK_BYTES / (k.min(KC) * 4)).max(TILE_ROWS);
    let per_thread = rows.div_ceil(threads);
    let r = per_thread.min(cache).min(TASK_ROWS);
    r.div_ceil(TILE_ROWS).max(1) * TILE_ROWS
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::{
        __m256, _mm256_add_ps, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_setzero_ps, _mm256_storeu_ps,
    };

    use super::{KC, PANEL, TILE_ROWS};

    const WIDTH: usize = 8;

    /// All panels over the task's rows: `x` `[rows, k]`, `out` `[rows, n]`. Per pass of
    /// [`KC`] input columns, the rows are first packed tile by tile (`[kc][TILE_ROWS]`,
    /// the last tile padded with zero rows), so that a tile's broadcasts come from one
    /// contiguous stream.
    ///
    /// # Safety
    /// AVX2 and FMA are present; the buffers have the shapes stated.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(
        panels: &[f32],
        k: usize,
        n: usize,
        x: &[f32],
        bias: Option<&[f32]>,
        out: &mut [f32],
        accumulate: bool,
    ) {
        let rows = out.len() / n;
        debug_assert_eq!(x.len(), rows * k);
        let tiles = rows.div_ceil(TILE_ROWS);
        let mut packed = vec![0f32; tiles * KC.min(k) * TILE_ROWS];
        for p0 in (0..k).step_by(KC) {
            let kc = KC.min(k - p0);
            for (t, dst) in packed.chunks_exact_mut(kc * TILE_ROWS).take(tiles).enumerate() {
                for r in 0..TILE_ROWS {
                    let row = t * TILE_ROWS + r;
                    if row < rows {
                        for (p, &v) in x[row * k + p0..row * k + p0 + kc].iter().enumerate() {
                            dst[p * TILE_ROWS + r] = v;
                        }
                    } else {
                        for p in 0..kc {
                            dst[p * TILE_ROWS + r] = 0.0;
                        }
                    }
                }
            }
            // Later passes add to what the first wrote (which added the bias).
            let (bias, accumulate) = if p0 == 0 { (bias, accumulate) } else { (None, true) };
            for j in 0..n.div_ceil(PANEL) {
                let c0 = j * PANEL;
                let cols = PANEL.min(n - c0);
                let panel = &panels[(j * k + p0) * PANEL..(j * k + p0 + kc) * PANEL];
                let bias = bias.map(|b| &b[c0..c0 + cols]);
                for t in 0..tiles {
                    let r0 = t * TILE_ROWS;
                    let a = &packed[t * kc * TILE_ROWS..(t + 1) * kc * TILE_ROWS];
                    let o = &mut out[r0 * n + c0..];
                    let valid = TILE_ROWS.min(rows - r0);
                    // SAFETY: forwarded; the tile's valid rows and columns lie inside `out`.
                    unsafe { tile_kernel(a, kc, panel, o, n, valid, cols, bias, accumulate) };
                }
            }
        }
    }

    /// One register tile: [`TILE_ROWS`] packed rows (`a` `[kc][TILE_ROWS]`) x one panel,
    /// stored to the first `valid` rows and `cols` (<= 16) columns of `out`.
    ///
    /// # Safety
    /// As [`run`]; `a` holds `kc * TILE_ROWS` floats, `panel` `kc * PANEL`, `out` reaches
    /// row `valid - 1`, column `cols - 1` at row stride `n`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile_kernel(
        a: &[f32],
        kc: usize,
        panel: &[f32],
        out: &mut [f32],
        n: usize,
        valid: usize,
        cols: usize,
        bias: Option<&[f32]>,
        accumulate: bool,
    ) {
        debug_assert!(a.len() >= kc * TILE_ROWS && panel.len() >= kc * PANEL);
        debug_assert!(out.len() >= (valid - 1) * n + cols);
        let mut acc = [[_mm256_setzero_ps(); 2]; TILE_ROWS];
        let ap = a.as_ptr();
        let bp = panel.as_ptr();
        for p in 0..kc {
            // SAFETY: p < kc, so both vectors lie inside the panel and the broadcasts
            // `ap + p * TILE_ROWS + r` (r < TILE_ROWS) inside `a`.
            unsafe {
                let b0 = _mm256_loadu_ps(bp.add(p * PANEL));
                let b1 = _mm256_loadu_ps(bp.add(p * PANEL + WIDTH));
                let ar = ap.add(p * TILE_ROWS);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm256_set1_ps(*ar.add(r));
                    acc[0] = _mm256_fmadd_ps(av, b0, acc[0]);
                    acc[1] = _mm256_fmadd_ps(av, b1, acc[1]);
                }
            }
        }
        let op = out.as_mut_ptr();
        for (r, acc) in acc.iter().enumerate().take(valid) {
            // SAFETY: row r < valid of `out`, columns < cols (full vectors when cols is
            // PANEL; otherwise through a buffer of PANEL lanes, copying `cols` of them).
            unsafe {
                let dst = op.add(r * n);
                if cols == PANEL {
                    store(dst, 0, acc[0], bias, accumulate);
                    store(dst, WIDTH, acc[1], bias, accumulate);
                } else {
                    let mut lanes = [0f32; PANEL];
                    _mm256_storeu_ps(lanes.as_mut_ptr(), acc[0]);
                    _mm256_storeu_ps(lanes.as_mut_ptr().add(WIDTH), acc[1]);
                    for (c, &v) in lanes[..cols].iter().enumerate() {
                        let b = bias.map_or(0.0, |b| b[c]);
                        let d = dst.add(c);
                        *d = if accumulate { *d + v + b } else { v + b };
                    }
                }
            }
        }
    }

    /// `dst[off..off + 8] = [dst +] sum [+ bias[off..]]`.
    ///
    /// # Safety
    /// AVX2; 8 floats from `dst + off` (and from `bias[off]` when present) are in bounds.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn store(dst: *mut f32, off: usize, sum: __m256, bias: Option<&[f32]>, accumulate: bool) {
        // SAFETY: forwarded from the caller.
        unsafe {
            let mut v = sum;
            if let Some(b) = bias {
                v = _mm256_add_ps(v, _mm256_loadu_ps(b.as_ptr().add(off)));
            }
            let d = dst.add(off);
            if accumulate {
                v = _mm256_add_ps(v, _mm256_loadu_ps(d));
            }
            _mm256_storeu_ps(d, v);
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
                (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn products_equal_brute_force() {
        if !cpu::supports(Isa::Avx2) {
            println!("packed f32 product: this CPU lacks AVX2 + FMA, nothing to test");
            return;
        }
        // Widths that are and are not multiples of the panel, row counts that are not
        // multiples of the tile or task.
        for (rows, k, n) in [(13usize, 7usize, 5usize), (257, 384, 40), (7, 33, 16), (130, 96, 48), (37, 1000, 24)] {
            let x = values(rows * k, 1);
            let w = values(k * n, 2);
            let b = values(n, 3);
            let init = values(rows * n, 4);
            let packed = PackedF32::new(&w, k, n);
            for (bias, accumulate) in [(None, false), (Some(&b[..]), false), (Some(&b[..]), true)] {
                let mut out = if accumulate { init.clone() } else { vec![f32::NAN; rows * n] };
                packed.product(&x, bias, &mut out, accumulate);
                for i in 0..rows {
                    for j in 0..n {
                        let mut want: f64 = (0..k).map(|p| f64::from(x[i * k + p]) * f64::from(w[p * n + j])).sum();
                        want += bias.map_or(0.0, |b| f64::from(b[j]));
                        if accumulate {
                            want += f64::from(init[i * n + j]);
                        }
                        let got = f64::from(out[i * n + j]);
                        assert!((got - want).abs() < 1e-4, "[{rows}, {k}] x [{k}, {n}] at ({i}, {j}): {got} vs {want}");
                    }
                }
            }
        }
    }
}
