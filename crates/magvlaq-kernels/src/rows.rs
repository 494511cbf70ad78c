//! Dense building blocks of the fused inference path, on row-major f32 buffers: a linear
//! layer through `gemm` (bias pre-filled into the output, optional accumulation into a
//! residual), LayerNorm and exact GELU, each parallel over rows on the rayon pool.

use rayon::prelude::*;

use std::mem::MaybeUninit;

use crate::bf16::PackedBf16;
use crate::fresh;
use crate::gemm::{self, Threads, View, ViewMut};
use crate::packed::PackedF32;

multiversion!(layer_norm_rows_v => layer_norm_rows(yo: &mut [f32], xi: &[f32], gamma: &[f32], beta: Option<&[f32]>, eps: f64));
multiversion!(gelu_slice_v => gelu_slice(chunk: &mut [f32]));
multiversion!(fill_rows_v => fill_rows(chunk: &mut [f32], bias: &[f32]));
multiversion!(add_bias_rows_v => add_bias_rows(chunk: &mut [f32], bias: &[f32]));

/// Elements per rayon task of the row-wise operations.
const TASK_ELEMS: usize = 16 * 1024;
/// Lanes of the hand-split reductions (the auto-vectoriser keeps one register each).
const LANES: usize = 16;
/// Clamp of the erf approximation: erf(+-3.8325) rounds to +-1 in f32.
const ERF_CLAMP: f32 = 3.832_507;
/// Odd numerator coefficients (x, x^3, ..., x^9) of the rational erf approximation.
const ERF_NUM: [f32; 5] =
    [std::f32::consts::FRAC_2_SQRT_PI, 0.185_208_32, 0.050_955_694, 0.003_408_291, 0.000_229_050_66];
/// Even denominator coefficients (1, x^2, ..., x^12).
const ERF_DEN: [f32; 7] =
    [1.0, 0.497_469_25, 0.110_985_05, 0.014_070_47, 0.001_017_962_5, 0.000_023_547_966, -1.179_160_3e-7];

/// A LayerNorm's affine parameters (a snapshot of a model's layer).
#[derive(Debug, Clone)]
pub struct DenseNorm {
    /// `[C]` scale.
    pub gamma: Vec<f32>,
    /// `[C]` shift.
    pub beta: Option<Vec<f32>>,
    /// Epsilon (a model's LayerNorm may not expose its own).
    pub eps: f64,
}

impl DenseNorm {
    /// x: [rows, C] -> [rows, C]
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = Vec::new();
        self.forward_into(x, &mut y);
        y
    }

    /// As [`forward`](Self::forward), into `out` (resized, every value overwritten).
    pub fn forward_into(&self, x: &[f32], out: &mut Vec<f32>) {
        layer_norm_into(x, &self.gamma, self.beta.as_deref(), self.eps, out);
    }
}

/// Makes `v` hold exactly `n` values; a buffer reused at the same size is left as it is
/// (no fill, no page faults), for callers that overwrite every value.
#[inline]
pub fn sized(v: &mut Vec<f32>, n: usize) {
    if v.len() != n {
        v.clear();
        v.resize(n, 0.0);
    }
}

/// A linear layer (a snapshot of a model's): `y = x W + b`, W `[d_in, d_out]` row-major;
/// in f32 (through `gemm`, or against a weight packed once after
/// [`prepack`](DenseLinear::prepack)), or in bf16 after [`to_bf16`](DenseLinear::to_bf16).
#[derive(Debug, Clone)]
pub struct DenseLinear {
    /// `[d_in, d_out]` (empty once the layer runs in bf16 or prepacked).
    pub weight: Vec<f32>,
    /// `[d_out]`.
    pub bias: Option<Vec<f32>>,
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
    /// The weight packed for bf16 products, when the layer runs in bf16.
    pub bf16: Option<PackedBf16>,
    /// The weight packed for f32 products, after [`prepack`](DenseLinear::prepack).
    pub packed: Option<PackedF32>,
}

impl DenseLinear {
    /// From a weight `[d_in, d_out]` row-major and an optional bias `[d_out]`; `None`
    /// when the lengths do not fit that shape.
    pub fn new(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize) -> Option<Self> {
        let fits = weight.len() == d_in * d_out && bias.as_ref().is_none_or(|b| b.len() == d_out);
        fits.then_some(Self { weight, bias, d_in, d_out, bf16: None, packed: None })
    }

    /// Packs the f32 weight once for the products to come, where that is faster on this
    /// CPU ([`crate::packed::preferred`]: AVX2 + FMA without AVX-512), and releases the
    /// row-major copy; elsewhere (and in bf16) nothing changes. For frozen layers: apply
    /// output scales first.
    pub fn prepack(&mut self) {
        if self.bf16.is_none() && self.packed.is_none() && crate::packed::preferred() {
            self.packed = Some(PackedF32::new(&self.weight, self.d_in, self.d_out));
            self.weight = Vec::new();
        }
    }

    /// Runs the layer in bf16 from now on ([`crate::bf16`]: the weight and each input
    /// rounded to bf16, sums in f32); the f32 weight is released. Apply output scales
    /// ([`scale_outputs`](Self::scale_outputs)) first.
    pub fn to_bf16(&mut self) {
        assert!(self.packed.is_none(), "to_bf16 after prepack");
        if self.bf16.is_none() {
            self.bf16 = Some(PackedBf16::new(&self.weight, self.d_in, self.d_out));
            self.weight = Vec::new();
        }
    }

    /// Multiplies output column j (and its bias) by `scale[j]`, folding a LayerScale in.
    ///
    /// # Panics
    /// On a layer already in bf16 (its f32 weight is gone): scale first.
    pub fn scale_outputs(&mut self, scale: &[f32]) {
        assert!(self.bf16.is_none() && self.packed.is_none(), "scale_outputs after to_bf16 or prepack");
        scale_cols(&mut self.weight, scale);
        if let Some(b) = &mut self.bias {
            scale_cols(b, scale);
        }
    }

    /// x: [rows, d_in] -> [rows, d_out]
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = Vec::new();
        self.forward_into(x, &mut y);
        y
    }

    /// As [`forward`](Self::forward), into `out` (resized, every value overwritten).
    pub fn forward_into(&self, x: &[f32], out: &mut Vec<f32>) {
        let rows = x.len() / self.d_in;
        if let Some(packed) = &self.bf16 {
            sized(out, rows * self.d_out);
            packed.product(x, self.bias.as_deref(), out, false);
            return;
        }
        if let Some(packed) = &self.packed {
            sized(out, rows * self.d_out);
            packed.product(x, self.bias.as_deref(), out, false);
            return;
        }
        match &self.bias {
            Some(b) => linear_bias_into(x, &self.weight, b, out),
            None => {
                sized(out, rows * self.d_out);
                assert_eq!(x.len(), rows * self.d_in, "input is not [rows, {}]", self.d_in);
                gemm_into(x, &self.weight, out, rows, self.d_in, self.d_out, false);
            }
        }
    }

    /// dst += x W + b. x: [rows, d_in], dst: [rows, d_out]
    pub fn forward_add(&self, x: &[f32], dst: &mut [f32]) {
        if let Some(packed) = &self.bf16 {
            packed.product(x, self.bias.as_deref(), dst, true);
            return;
        }
        if let Some(packed) = &self.packed {
            packed.product(x, self.bias.as_deref(), dst, true);
            return;
        }
        if let Some(b) = &self.bias {
            dst.par_chunks_mut(rows_per_task(self.d_out) * self.d_out).for_each(|chunk| add_bias_rows_v(chunk, b));
        }
        self.accumulate(x, dst);
    }

    /// dst += x W (no bias).
    fn accumulate(&self, x: &[f32], dst: &mut [f32]) {
        let rows = x.len() / self.d_in;
        assert_eq!(x.len(), rows * self.d_in, "input is not [rows, {}]", self.d_in);
        assert_eq!(dst.len(), rows * self.d_out, "output is not [{rows}, {}]", self.d_out);
        matmul_acc(x, &self.weight, dst, rows, self.d_in, self.d_out);
    }
}

/// `x W + b`: x [rows, d_in], weight [d_in, d_out] row-major, bias [d_out] -> [rows, d_out].
pub fn linear_bias(x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
    let mut y = Vec::new();
    linear_bias_into(x, weight, bias, &mut y);
    y
}

/// As [`linear_bias`], into `out` (resized, every value overwritten).
pub fn linear_bias_into(x: &[f32], weight: &[f32], bias: &[f32], out: &mut Vec<f32>) {
    let d_out = bias.len();
    let d_in = weight.len() / d_out.max(1);
    let rows = x.len() / d_in.max(1);
    assert_eq!(x.len(), rows * d_in, "input is not [rows, {d_in}]");
    sized(out, rows * d_out);
    out.par_chunks_mut(rows_per_task(d_out) * d_out).for_each(|chunk| fill_rows_v(chunk, bias));
    matmul_acc(x, weight, out, rows, d_in, d_out);
}

/// `x *= scale` row by row: x [rows, C], scale [C] (a LayerScale folded into a weight's
/// output columns, or applied to a gradient's).
pub fn scale_cols(x: &mut [f32], scale: &[f32]) {
    for row in x.chunks_exact_mut(scale.len()) {
        for (v, s) in row.iter_mut().zip(scale) {
            *v *= s;
        }
    }
}

/// `x + y * scale` row by row: x, y [rows, C], scale [C] -> [rows, C].
pub fn add_scaled_cols(x: &[f32], y: &[f32], scale: &[f32]) -> Vec<f32> {
    let c = scale.len();
    assert!(c > 0 && x.len() == y.len() && x.len().is_multiple_of(c), "add_scaled_cols: x, y are not [rows, {c}]");
    let task = rows_per_task(c) * c;
    // SAFETY: the chunks of out, x and y pair up one to one and hold whole rows; each
    // row loop writes its whole output row.
    unsafe {
        fresh(x.len(), |out| {
            out.par_chunks_mut(task).zip(x.par_chunks(task)).zip(y.par_chunks(task)).for_each(|((o, xi), yi)| {
                for ((or, xr), yr) in o.chunks_exact_mut(c).zip(xi.chunks_exact(c)).zip(yi.chunks_exact(c)) {
                    for (((v, &a), &b), &s) in or.iter_mut().zip(xr).zip(yr).zip(scale) {
                        v.write(a + b * s);
                    }
                }
            })
        })
    }
}

/// dst [m, n] += a [m, k] b [k, n], all row-major.
pub fn matmul_acc(a: &[f32], b: &[f32], dst: &mut [f32], m: usize, k: usize, n: usize) {
    gemm_into(a, b, dst, m, k, n, true);
}

/// dst [m, n] = a [m, k] b [k, n], all row-major (dst fully overwritten).
pub fn matmul_into(a: &[f32], b: &[f32], dst: &mut [f32], m: usize, k: usize, n: usize) {
    gemm_into(a, b, dst, m, k, n, false);
}

/// dst [m, n] = a [m, k] b [k, n] (+ dst when `accumulate`), all row-major.
fn gemm_into(a: &[f32], b: &[f32], dst: &mut [f32], m: usize, k: usize, n: usize, accumulate: bool) {
    assert!(a.len() >= m * k && b.len() >= k * n && dst.len() >= m * n, "matmul operands too short");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    let dst = ViewMut { ptr: dst.as_mut_ptr(), rs: n as isize, cs: 1 };
    // SAFETY: the three buffers hold at least [m, k], [k, n] and [m, n] values (asserted
    // above) with the row-major strides given; dst does not alias a or b.
    unsafe {
        gemm::product(
            m,
            n,
            k,
            dst,
            accumulate,
            View::rows(a.as_ptr(), k),
            View::rows(b.as_ptr(), n),
            1.0,
            Threads::Pool,
        )
    }
}

#[inline(always)]
fn fill_rows(chunk: &mut [f32], bias: &[f32]) {
    for row in chunk.chunks_exact_mut(bias.len()) {
        row.copy_from_slice(bias);
    }
}

#[inline(always)]
fn add_bias_rows(chunk: &mut [f32], bias: &[f32]) {
    for row in chunk.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
}

/// Rows per rayon task for rows of `c` values.
fn rows_per_task(c: usize) -> usize {
    (TASK_ELEMS / c.max(1)).max(1)
}

/// Sum of a slice with LANES independent partial sums.
#[inline]
fn sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    for ch in chunks {
        for (a, v) in acc.iter_mut().zip(ch) {
            *a += v;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Sum of squared deviations from `mean`.
#[inline]
fn sq_dev(x: &[f32], mean: f32) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum();
    for ch in chunks {
        for (a, v) in acc.iter_mut().zip(ch) {
            *a += (v - mean) * (v - mean);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// LayerNorm over rows of `gamma.len()` values: `(x - mean) / sqrt(var + eps) * gamma +
/// beta` with the biased variance, as `torch.nn.LayerNorm`.
/// x: [rows, C] -> [rows, C]
pub fn layer_norm(x: &[f32], gamma: &[f32], beta: Option<&[f32]>, eps: f64) -> Vec<f32> {
    let mut y = Vec::new();
    layer_norm_into(x, gamma, beta, eps, &mut y);
    y
}

/// As [`layer_norm`], into `out` (resized, every value overwritten).
pub fn layer_norm_into(x: &[f32], gamma: &[f32], beta: Option<&[f32]>, eps: f64, out: &mut Vec<f32>) {
    let c = gamma.len();
    sized(out, x.len());
    let step = rows_per_task(c) * c;
    out.par_chunks_mut(step).zip(x.par_chunks(step)).for_each(|(yo, xi)| layer_norm_rows_v(yo, xi, gamma, beta, eps));
}

#[inline(always)]
fn layer_norm_rows(yo: &mut [f32], xi: &[f32], gamma: &[f32], beta: Option<&[f32]>, eps: f64) {
    let c = gamma.len();
    for (yr, xr) in yo.chunks_exact_mut(c).zip(xi.chunks_exact(c)) {
        let mean = sum(xr) / c as f32;
        let inv = 1.0 / ((sq_dev(xr, mean) / c as f32) as f64 + eps).sqrt() as f32;
        match beta {
            Some(b) => {
                for (((o, &v), &g), &bb) in yr.iter_mut().zip(xr).zip(gamma).zip(b) {
                    *o = (v - mean) * inv * g + bb;
                }
            }
            None => {
                for ((o, &v), &g) in yr.iter_mut().zip(xr).zip(gamma) {
                    *o = (v - mean) * inv * g;
                }
            }
        }
    }
}

/// erf(x) by a rational approximation (odd degree-9 over even degree-12 polynomial on
/// [-3.83, 3.83], +-1 beyond; absolute error below 2e-7), branch-free so loops over it
/// vectorise.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let x = x.clamp(-ERF_CLAMP, ERF_CLAMP);
    let x2 = x * x;
    let mut num = ERF_NUM[4];
    // Plain multiply-adds: `mul_add` would become a libm call where FMA is not enabled.
    for c in ERF_NUM[..4].iter().rev() {
        num = num * x2 + *c;
    }
    let mut den = ERF_DEN[6];
    for c in ERF_DEN[..6].iter().rev() {
        den = den * x2 + *c;
    }
    x * num / den
}

/// Exact GELU of every value. x: [...] -> [...]
pub fn gelu(x: &[f32]) -> Vec<f32> {
    // SAFETY: the output and input chunks pair up one to one (equal lengths, equal chunk
    // size) and `gelu_copy` writes its whole chunk.
    unsafe {
        fresh(x.len(), |y| {
            y.par_chunks_mut(TASK_ELEMS).zip(x.par_chunks(TASK_ELEMS)).for_each(|(o, i)| gelu_copy_v(o, i))
        })
    }
}

multiversion!(gelu_copy_v => gelu_copy(o: &mut [MaybeUninit<f32>], x: &[f32]));

#[inline(always)]
fn gelu_copy(o: &mut [MaybeUninit<f32>], x: &[f32]) {
    for (o, &v) in o.iter_mut().zip(x) {
        o.write(0.5 * v * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2)));
    }
}

/// Exact GELU, `0.5 x (1 + erf(x / sqrt 2))`, in place.
pub fn gelu_inplace(x: &mut [f32]) {
    x.par_chunks_mut(TASK_ELEMS).for_each(gelu_slice_v);
}

#[inline(always)]
fn gelu_slice(chunk: &mut [f32]) {
    for v in chunk {
        *v = 0.5 * *v * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2));
    }
}

/// SwiGLU's gate: rows of `[x1 | x2]` (2h wide) -> `silu(x1) * x2` (h wide).
/// x: [rows, 2h] -> [rows, h]
pub fn silu_gate(x: &[f32], hidden: usize) -> Vec<f32> {
    let mut y = Vec::new();
    silu_gate_into(x, hidden, &mut y);
    y
}

/// As [`silu_gate`], into `y` (resized, every value overwritten).
pub fn silu_gate_into(x: &[f32], hidden: usize, y: &mut Vec<f32>) {
    let rows = x.len() / (2 * hidden);
    sized(y, rows * hidden);
    let per = rows_per_task(2 * hidden);
    y.par_chunks_mut(per * hidden).zip(x.par_chunks(per * 2 * hidden)).for_each(|(yo, xi)| {
        for (yr, xr) in yo.chunks_exact_mut(hidden).zip(xi.chunks_exact(2 * hidden)) {
            let (a, b) = xr.split_at(hidden);
            for ((o, &u), &g) in yr.iter_mut().zip(a).zip(b) {
                *o = u / (1.0 + (-u).exp()) * g;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// erf in f64: the Taylor series below 3.5 (terms stay below e^12, so no cancellation
    /// to speak of), `1 - erfc` by its asymptotic expansion beyond.
    fn erf_ref(x: f64) -> f64 {
        let a = x.abs();
        if a >= 3.5 {
            let x2 = a * a;
            let erfc = (-x2).exp() / (a * std::f64::consts::PI.sqrt())
                * (1.0 - 1.0 / (2.0 * x2) + 3.0 / (4.0 * x2 * x2) - 15.0 / (8.0 * x2 * x2 * x2));
            return x.signum() * (1.0 - erfc);
        }
        // 2/sqrt(pi) sum (-1)^n x^(2n+1) / (n! (2n+1)).
        let mut term = x;
        let mut total = x;
        let mut n = 0.0f64;
        while term.abs() > 1e-18 && n < 200.0 {
            n += 1.0;
            term *= -x * x / n;
            total += term / (2.0 * n + 1.0);
        }
        total * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn erf_matches_the_series() {
        let mut worst = 0.0f64;
        for i in -6000..=6000 {
            let x = i as f64 / 1000.0;
            worst = worst.max((f64::from(erf(x as f32)) - erf_ref(x)).abs());
        }
        assert!(worst < 5e-7, "max abs error {worst}");
        assert_eq!(erf(0.0), 0.0);
        assert_eq!(erf(10.0), erf(ERF_CLAMP));
    }

    /// The multiversioned row loops (compiled for this CPU's widest level) against the same
    /// loops compiled for the baseline target.
    #[test]
    fn row_loops_on_this_cpu_equal_the_baseline_ones() {
        let c = 37;
        let x: Vec<f32> = (0..c * 9).map(|i| ((i * 29 % 53) as f32 - 26.0) / 9.0).collect();
        let gamma: Vec<f32> = (0..c).map(|i| 0.5 + i as f32 / c as f32).collect();
        let beta: Vec<f32> = (0..c).map(|i| i as f32 / 10.0 - 1.0).collect();
        let (mut wide, mut base) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        for (yo, xi) in wide.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            layer_norm_rows_v(yo, xi, &gamma, Some(&beta), 1e-6);
        }
        for (yo, xi) in base.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            layer_norm_rows(yo, xi, &gamma, Some(&beta), 1e-6);
        }
        let err = wide.iter().zip(&base).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(err < 1e-5, "layer norm: {err}");
        let (mut g_wide, mut g_base) = (x.clone(), x.clone());
        gelu_slice_v(&mut g_wide);
        gelu_slice(&mut g_base);
        let err = g_wide.iter().zip(&g_base).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(err < 1e-6, "gelu: {err}");
        println!("row loops tested on this CPU: {} against the baseline", crate::cpu::isa().path());
    }

    #[test]
    fn layer_norm_by_hand() {
        // Row [1, 2, 3, 6]: mean 3, biased var (4 + 1 + 0 + 9) / 4 = 3.5.
        let y = layer_norm(&[1.0, 2.0, 3.0, 6.0], &[1.0, 2.0, 1.0, 1.0], Some(&[0.0, 0.0, 1.0, 0.0]), 0.0);
        let s = 3.5f32.sqrt();
        // (x - 3) / s * gamma + beta: gamma 2 on the second value, beta 1 on the third.
        let want = [-2.0 / s, -2.0 / s, 1.0, 3.0 / s];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
    }

    #[test]
    fn linear_matches_a_triple_loop() {
        let (m, k, n) = (37, 19, 23);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32 - 6.0) / 5.0).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32 - 5.0) / 7.0).collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 / 10.0).collect();
        let mut lin = DenseLinear::new(w.clone(), Some(b.clone()), k, n).expect("shape");
        let y = lin.forward(&a);
        let mut residual = vec![1.0f32; m * n];
        let scale: Vec<f32> = (0..n).map(|j| 0.5 + j as f32 / n as f32).collect();
        lin.scale_outputs(&scale);
        lin.forward_add(&a, &mut residual);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = (0..k).map(|t| a[i * k + t] * w[t * n + j]).sum::<f32>() + b[j];
                assert!((y[i * n + j] - want).abs() < 1e-4);
                assert!((residual[i * n + j] - (1.0 + scale[j] * want)).abs() < 1e-4);
            }
        }
    }

    /// A prepacked layer gives the unpacked layer's outputs in both forms (the packed path
    /// where this CPU prefers it, else the same gemm path: the test holds either way and
    /// says which it ran).
    #[test]
    fn prepacked_layer_equals_the_unpacked_one() {
        let (m, k, n) = (45, 400, 40);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32 - 6.0) / 5.3).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32 - 5.0) / 71.0).collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 / 10.0).collect();
        let plain = DenseLinear::new(w.clone(), Some(b.clone()), k, n).expect("shape");
        let mut packed = plain.clone();
        packed.prepack();
        assert_eq!(packed.packed.is_some(), crate::packed::preferred());
        assert_eq!(packed.weight.is_empty(), crate::packed::preferred());
        let (y, yp) = (plain.forward(&a), packed.forward(&a));
        let mut r = vec![1.0f32; m * n];
        let mut rp = r.clone();
        plain.forward_add(&a, &mut r);
        packed.forward_add(&a, &mut rp);
        for (got, want) in yp.iter().zip(&y).chain(rp.iter().zip(&r)) {
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
        println!("prepacked layer: packed path {}", packed.packed.is_some());
    }

    /// A layer in bf16 gives the bf16 product of its (scaled) weight, in both forms.
    #[test]
    fn bf16_layer_rounds_its_operands() {
        use crate::bf16::round_bf16;
        let (m, k, n) = (29, 21, 40);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32 - 6.0) / 5.3).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32 - 5.0) / 7.1).collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 / 10.0).collect();
        let scale: Vec<f32> = (0..n).map(|j| 0.5 + j as f32 / n as f32).collect();
        let mut lin = DenseLinear::new(w.clone(), Some(b.clone()), k, n).expect("shape");
        lin.scale_outputs(&scale);
        lin.to_bf16();
        assert!(lin.weight.is_empty() && lin.bf16.is_some());
        let y = lin.forward(&a);
        let mut residual = vec![1.0f32; m * n];
        lin.forward_add(&a, &mut residual);
        let mut off_f32 = 0f32;
        for i in 0..m {
            for j in 0..n {
                // scale_outputs scales the bias too.
                let bias = b[j] * scale[j];
                let exact: f32 = (0..k).map(|t| a[i * k + t] * w[t * n + j] * scale[j]).sum::<f32>() + bias;
                let want: f32 =
                    (0..k).map(|t| round_bf16(a[i * k + t]) * round_bf16(w[t * n + j] * scale[j])).sum::<f32>() + bias;
                assert!((y[i * n + j] - want).abs() < 1e-4, "({i}, {j}): {} vs {want}", y[i * n + j]);
                assert!((residual[i * n + j] - (1.0 + want)).abs() < 1e-4);
                off_f32 = off_f32.max((want - exact).abs());
            }
        }
        assert!(off_f32 > 1e-3, "bf16 rounding not visible ({off_f32})");
    }

    #[test]
    fn gelu_and_gate_by_formula() {
        let xs: Vec<f32> = (-40..40).map(|i| i as f32 / 7.0).collect();
        let mut g = xs.clone();
        gelu_inplace(&mut g);
        for (x, y) in xs.iter().zip(&g) {
            let want = 0.5 * f64::from(*x) * (1.0 + erf_ref(f64::from(*x) / 2f64.sqrt()));
            assert!((f64::from(*y) - want).abs() < 1e-6, "gelu({x}) = {y}, want {want}");
        }
        let gated = silu_gate(&[1.0, -2.0, 3.0, 0.5], 2);
        let silu = |u: f32| u / (1.0 + (-u).exp());
        assert_eq!(gated, vec![silu(1.0) * 3.0, silu(-2.0) * 0.5]);
    }
}
