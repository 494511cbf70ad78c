//! GeM's weighted power mean as one operation on the flex backend:
//! m[b, c] = sum_n w[b, n] max(x[b, n, c], eps)^p / max(sum_n w[b, n], 1), with a
//! hand-written backward to x and p. burn's chain (clamp, log, x p, exp, x w, sum, /)
//! keeps five `[B, N, C]` intermediates and runs each node's backward single-threaded over
//! every token; this keeps `y = max(x, eps)^p` and `ln max(x, eps)` and does one pass each
//! way.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::GradientCheckpointingStrategy;
use burn::tensor::{Tensor, TensorData};
use magvlaq_kernels::multiversion;
use rayon::prelude::*;

use super::attention::{exp_clamped, ln_normal};
use super::autodiff::{autodiff_flex, contiguous_f32, f32_slice, flex, flex_values, on_flex, strategy, wrap, AdTensor};
use super::grad::LANES;

/// What the pooled means keep for the backward, per sample `b`: the powers `y` and logs
/// `lx` of its clamped tokens `[N, C]` and its weights scaled by the inverse total.
#[derive(Debug)]
struct SavedPool {
    y: Vec<f32>,
    lx: Vec<f32>,
    /// `w[b, n] / max(sum_n w[b, n], 1)`, `[B, N]`.
    scaled_w: Vec<f32>,
    /// The input values `[B, N, C]` (the clamp passes no gradient below the floor).
    x: Option<FlexTensor>,
    p: f32,
    eps: f32,
    shape: [usize; 3],
}

multiversion!(pool_kept_v => pool_kept(xs: &[f32], ws: &[f32], pw: Power, o: &mut [f32], ys: &mut [f32], ls: &mut [f32]));
multiversion!(pool_plain_v => pool_plain(xs: &[f32], ws: &[f32], pw: Power, o: &mut [f32]));
multiversion!(pool_grad_v => pool_grad(dxs: &mut [f32], kept: Kept, g: &[f32], pw: Power, dp: &mut f32));

/// GeM's exponent and the clamp's floor.
#[derive(Debug, Clone, Copy)]
struct Power {
    p: f32,
    eps: f32,
}

/// One sample's saved values for the backward: powers `ys`, logs `ls` and inputs `xs`
/// [N, C], scaled weights `ws` [N].
#[derive(Clone, Copy)]
struct Kept<'a> {
    ys: &'a [f32],
    ls: &'a [f32],
    xs: &'a [f32],
    ws: &'a [f32],
}

/// One sample's weighted sum of powers into `o` [C], keeping each token's power `ys` and
/// log `ls` [N, C]. xs: [N, C], ws: [N]
#[inline(always)]
fn pool_kept(xs: &[f32], ws: &[f32], pw: Power, o: &mut [f32], ys: &mut [f32], ls: &mut [f32]) {
    let (c, Power { p, eps }) = (o.len(), pw);
    for (((xr, yr), lr), &wn) in xs.chunks_exact(c).zip(ys.chunks_exact_mut(c)).zip(ls.chunks_exact_mut(c)).zip(ws) {
        for (((&v, acc), yo), lo) in xr.iter().zip(o.iter_mut()).zip(yr).zip(lr) {
            let l = ln_normal(v.max(eps));
            let pw = exp_clamped(p * l);
            *acc += wn * pw;
            *yo = pw;
            *lo = l;
        }
    }
}

/// [`pool_kept`] keeping nothing (inference).
#[inline(always)]
fn pool_plain(xs: &[f32], ws: &[f32], pw: Power, o: &mut [f32]) {
    let (c, Power { p, eps }) = (o.len(), pw);
    for (xr, &wn) in xs.chunks_exact(c).zip(ws) {
        for (&v, acc) in xr.iter().zip(o.iter_mut()) {
            *acc += wn * exp_clamped(p * ln_normal(v.max(eps)));
        }
    }
}

/// One sample's backward: dxs [N, C] (zero on entry) and its share of dp, from the
/// gradient `g` [C] of its pooled vector.
#[inline(always)]
fn pool_grad(dxs: &mut [f32], kept: Kept, g: &[f32], pw: Power, dp: &mut f32) {
    let (c, Power { p, eps }) = (g.len(), pw);
    let Kept { ys, ls, xs, ws } = kept;
    let mut acc = [0f32; LANES];
    for ((((dr, yr), lr), xr), &wn) in
        dxs.chunks_exact_mut(c).zip(ys.chunks_exact(c)).zip(ls.chunks_exact(c)).zip(xs.chunks_exact(c)).zip(ws)
    {
        for (k, ((((d, &y), &l), &v), &gk)) in dr.iter_mut().zip(yr).zip(lr).zip(xr).zip(g).enumerate() {
            let gy = gk * wn * y;
            acc[k % LANES] += gy * l;
            // d/dx max(x, eps)^p = p y / x above the floor, 0 below.
            *d = if v > eps { gy * p / v } else { 0.0 };
        }
    }
    *dp = acc.iter().sum();
}

/// The forward: (pooled [B, C], saved state without `x`; `y` and `lx` only with
/// `keep`). x: [B, N, C] values, w: [B, N] or None (all 1).
fn pool_forward(
    x: &[f32],
    w: Option<&[f32]>,
    p: f32,
    eps: f32,
    shape: [usize; 3],
    keep: bool,
) -> (Vec<f32>, SavedPool) {
    let [b, n, c] = shape;
    let mut scaled_w = match w {
        Some(w) => w.to_vec(),
        None => vec![1.0f32; b * n],
    };
    for row in scaled_w.chunks_exact_mut(n) {
        let total = row.iter().sum::<f32>().max(1.0);
        row.iter_mut().for_each(|v| *v /= total);
    }
    let per = n * c;
    let len = if keep { x.len() } else { 0 };
    let (mut y, mut lx) = (vec![0f32; len], vec![0f32; len]);
    let mut out = vec![0f32; b * c];
    if keep {
        out.par_chunks_mut(c)
            .zip(x.par_chunks(per).zip(scaled_w.par_chunks(n)))
            .zip(y.par_chunks_mut(per).zip(lx.par_chunks_mut(per)))
            .for_each(|((o, (xs, ws)), (ys, ls))| pool_kept_v(xs, ws, Power { p, eps }, o, ys, ls));
    } else {
        out.par_chunks_mut(c)
            .zip(x.par_chunks(per).zip(scaled_w.par_chunks(n)))
            .for_each(|(o, (xs, ws))| pool_plain_v(xs, ws, Power { p, eps }, o));
    }
    (out, SavedPool { y, lx, scaled_w, x: None, p, eps, shape })
}

/// The backward: (dx [B, N, C], dp) from d_out [B, C]; x: [B, N, C] the input values.
fn pool_backward(s: &SavedPool, x: &[f32], d_out: &[f32]) -> (Vec<f32>, f32) {
    let [_, n, c] = s.shape;
    let per = n * c;
    let mut dx = vec![0f32; s.y.len()];
    let dp: f32 = dx
        .par_chunks_mut(per)
        .zip(s.y.par_chunks(per).zip(s.lx.par_chunks(per)))
        .zip(x.par_chunks(per).zip(s.scaled_w.par_chunks(n)))
        .zip(d_out.par_chunks(c))
        .map(|(((dxs, (ys, ls)), (xs, ws)), g)| {
            let mut dp = 0f32;
            pool_grad_v(dxs, Kept { ys, ls, xs, ws }, g, Power { p: s.p, eps: s.eps }, &mut dp);
            dp
        })
        .sum();
    (dx, dp)
}

/// Backward step: parents (x, p).
#[derive(Debug)]
struct GemPoolOp;

impl Backward<burn::backend::Flex, 2> for GemPoolOp {
    type State = Arc<SavedPool>;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let d_out = grads.consume::<burn::backend::Flex>(&ops.node);
        let Some(d_out) = flex_values(d_out) else {
            return;
        };
        let s = &ops.state;
        let Some(x) = &s.x else {
            return;
        };
        let (dx, dp) = pool_backward(s, f32_slice(x), &d_out);
        let [x_node, p_node] = &ops.parents;
        if let Some(node) = x_node {
            grads.register::<burn::backend::Flex>(node.id, flex(dx, &s.shape));
        }
        if let Some(node) = p_node {
            grads.register::<burn::backend::Flex>(node.id, flex(vec![dp], &[1]));
        }
    }
}

fn run_tracked<C: CheckpointStrategy>(x: AdTensor, p: AdTensor, w: Option<&[f32]>, eps: f32) -> Option<AdTensor> {
    let nodes = [x.node(), p.node()];
    let shape: [usize; 3] = x.primitive().layout().shape().to_vec().try_into().ok()?;
    let xv = contiguous_f32(x.primitive().clone())?;
    let pv = *f32_slice(&contiguous_f32(p.primitive().clone())?).first()?;
    let (out, mut saved) = pool_forward(f32_slice(&xv), w, pv, eps, shape, true);
    saved.x = Some(xv);
    let out = flex(out, &[shape[0], shape[2]]);
    Some(match GemPoolOp.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(Arc::new(saved), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    })
}

/// The values of a tensor that needs no gradient, when it is on the flex backend.
fn plain_values<const D: usize>(t: &Tensor<D>) -> Option<Vec<f32>> {
    if t.is_tracked() || !on_flex(t) {
        return None;
    }
    t.clone().into_data().convert::<f32>().try_into_vec::<f32>().ok()
}

/// GeM's weighted mean of powers on the flex backend (with or without autodiff); None
/// elsewhere, or when the weights need a gradient (the caller runs burn's operations).
/// x: [B, N, C], p: [1], weights: [B, N] (None: all 1) -> [B, C]
pub fn gem_power_mean(x: Tensor<3>, p: Tensor<1>, weights: Option<&Tensor<2>>, eps: f64) -> Option<Tensor<2>> {
    let [b, n, c] = x.dims();
    let w = match weights {
        Some(w) if w.dims() != [b, n] => return None,
        Some(w) => Some(plain_values(w)?),
        None => None,
    };
    if !on_flex(&x) || n == 0 || c == 0 {
        return None;
    }
    let eps = eps as f32;
    if !x.is_tracked() && !p.is_tracked() {
        let device = x.device();
        let xv = x.into_data().convert::<f32>().try_into_vec::<f32>().ok()?;
        let pv = *p.into_data().convert::<f32>().try_into_vec::<f32>().ok()?.first()?;
        let (out, _) = pool_forward(&xv, w.as_deref(), pv, eps, [b, n, c], false);
        return Some(Tensor::from_data(TensorData::new(out, [b, c]), &device));
    }
    let dispatch = [x.into_dispatch(), p.into_dispatch()];
    let strategy = strategy(&dispatch)?;
    let [x, p] = dispatch.map(autodiff_flex);
    let (x, p) = (x?, p?);
    let out = match strategy {
        GradientCheckpointingStrategy::Disabled => run_tracked::<NoCheckpointing>(x, p, w.as_deref(), eps)?,
        GradientCheckpointingStrategy::Balanced => run_tracked::<BalancedCheckpointing>(x, p, w.as_deref(), eps)?,
    };
    Some(wrap(out, strategy))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vectorisable exp and ln against the standard library over the ranges GeM
    /// meets (ln of [1e-6, 1e4], exp of p ln x for p up to 10).
    #[test]
    fn exp_and_ln_match_the_standard_library() {
        let mut worst_ln = 0f64;
        let mut worst_exp = 0f64;
        for i in 0..=20_000 {
            let x = 1e-6f64 * (1e10f64).powf(f64::from(i) / 20_000.0);
            let got = f64::from(ln_normal(x as f32));
            let want = (x as f32 as f64).ln();
            worst_ln = worst_ln.max((got - want).abs() / want.abs().max(1.0));
            let e = -80.0 + 160.0 * f64::from(i) / 20_000.0;
            let got = f64::from(exp_clamped(e as f32));
            let want = (e as f32 as f64).exp().min(f64::from(EXP_88));
            worst_exp = worst_exp.max((got - want).abs() / want);
        }
        assert!(worst_ln < 5e-7, "ln relative error {worst_ln:e}");
        assert!(worst_exp < 5e-7, "exp relative error {worst_exp:e}");
        // The clamp: far beyond the range the result is e^88, not infinity.
        assert!(exp_clamped(200.0).is_finite() && exp_clamped(200.0) > 1e38);
        assert!(exp_clamped(-200.0) < 1e-37);
    }

    const EXP_88: f32 = 1.651_636_3e38;

    /// Hand-computed: two tokens [1, 2] and [3, 0] (0 below the floor), weights 1 and 3,
    /// p = 2: m = (1 * [1, 4] + 3 * [9, eps^2]) / 4 = [7, 1 + 0.75 eps^2]; the gradient of
    /// sum(m) is 2 w x / 4 above the floor and 0 below, and d/dp = sum w x^p ln x / 4.
    #[test]
    fn hand_computed_pool_and_gradients() {
        let x = [1.0f32, 2.0, 3.0, 0.0];
        let w = [1.0f32, 3.0];
        let (out, mut saved) = pool_forward(&x, Some(&w), 2.0, 1e-3, [1, 2, 2], true);
        assert!((out[0] - 7.0).abs() < 1e-5 && (out[1] - (1.0 + 0.75e-6)).abs() < 1e-6, "{out:?}");
        saved.x = None;
        let (dx, dp) = pool_backward(&saved, &x, &[1.0, 1.0]);
        let want_dx = [0.5f32, 1.0, 4.5, 0.0];
        for (g, w) in dx.iter().zip(want_dx) {
            assert!((g - w).abs() < 1e-5, "{dx:?}");
        }
        let want_dp = (4.0 * 2f32.ln() + 3.0 * 9.0 * 3f32.ln() + 3.0 * 1e-6 * 1e-3f32.ln()) / 4.0;
        assert!((dp - want_dp).abs() < 1e-4, "{dp} vs {want_dp}");
    }
}
