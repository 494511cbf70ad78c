//! Global gradient-norm clipping, torch `nn.utils.clip_grad_norm_` (p = 2).

use std::collections::HashSet;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

use crate::error::{Result, TrainError};

/// torch's guard in the clip coefficient `max_norm / (norm + 1e-6)`.
pub const CLIP_NORM_EPS: f64 = 1e-6;

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    seen: HashSet<ParamId>,
    sum: f64,
    error: Option<String>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !self.seen.insert(param.id) {
            return;
        }
        let Some(g) = self.grads.get::<D>(param.id) else {
            return;
        };
        match g.try_into_vec_as::<f32>() {
            Ok(v) => self.sum += v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>(),
            Err(e) => {
                self.error.get_or_insert_with(|| format!("cannot read a gradient: {e:?}"));
            }
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    seen: HashSet<ParamId>,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !self.seen.insert(param.id) {
            return;
        }
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// Multiplies every gradient of `module`'s float parameters in `grads` by `factor`.
pub fn scale_grads<M: Module>(module: &M, grads: &mut GradientsParams, factor: f32) {
    module.visit(&mut Scale { grads, seen: HashSet::new(), factor });
}

struct Add<'a> {
    into: &'a mut GradientsParams,
    from: GradientsParams,
    seen: HashSet<ParamId>,
}

impl ModuleVisitor for Add<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !self.seen.insert(param.id) {
            return;
        }
        let Some(g) = self.from.remove::<D>(param.id) else {
            return;
        };
        let sum = match self.into.remove::<D>(param.id) {
            Some(acc) => acc + g,
            None => g,
        };
        self.into.register::<D>(param.id, sum);
    }
}

/// Adds the gradients `from` of `module`'s float parameters to `into` (a parameter with a
/// gradient in only one of them keeps that one): gradient accumulation.
pub fn add_grads<M: Module>(module: &M, into: &mut GradientsParams, from: GradientsParams) {
    module.visit(&mut Add { into, from, seen: HashSet::new() });
}

/// Clips the gradients of `module`'s float parameters in place so that their global L2
/// norm is at most `max_norm`, as torch does: with `norm` the norm over all gradients
/// (accumulated in f64), every gradient is scaled by `max_norm / (norm + 1e-6)` when that
/// is below 1. Returns the norm before clipping. A non-finite norm is returned as it is
/// and leaves the gradients unscaled (torch would turn them all into NaN): the caller
/// decides whether to skip the step.
pub fn clip_grad_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> Result<f64> {
    if !(max_norm.is_finite() && max_norm > 0.0) {
        return Err(TrainError::Config(format!("max gradient norm must be positive and finite, got {max_norm}")));
    }
    let mut acc = SquaredNorm { grads, seen: HashSet::new(), sum: 0.0, error: None };
    module.visit(&mut acc);
    if let Some(e) = acc.error {
        return Err(TrainError::Invalid(e));
    }
    let norm = acc.sum.sqrt();
    if !norm.is_finite() {
        return Ok(norm);
    }
    let coef = max_norm / (norm + CLIP_NORM_EPS);
    if coef < 1.0 {
        scale_grads(module, grads, coef as f32);
    }
    Ok(norm)
}
