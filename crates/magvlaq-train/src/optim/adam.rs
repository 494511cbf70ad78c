//! Adam with parameter groups, torch `optim.Adam` semantics (bias correction, L2 weight
//! decay added to the gradient, `denom = sqrt(v_hat) + eps`), state keyed by module path.
//!
//! The update runs on the host in f32, element by element in torch's order:
//! `g += wd p; m = lerp(m, g, 1 - beta1); v = v beta2 + (1 - beta2) g g;
//! p -= lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)`, so it is
//! deterministic and a saved state continues bit for bit.

use std::collections::{BTreeMap, BTreeSet};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use magvlaq_model::params::{path_matches_prefix, PathStack};

/// Elements below which a parameter is updated on one thread.
const PAR_MIN_LEN: usize = 1 << 14;
/// Paths an error message lists before "... and N more".
const MAX_LISTED: usize = 8;

pub(super) fn listed(items: &[String]) -> String {
    let mut s = items.iter().take(MAX_LISTED).cloned().collect::<Vec<_>>().join(", ");
    if items.len() > MAX_LISTED {
        s.push_str(&format!(" ... and {} more", items.len() - MAX_LISTED));
    }
    s
}

/// A named set of parameters sharing a learning rate. A parameter belongs to the first
/// group one of whose prefixes selects its path ([`path_matches_prefix`]: whole
/// `.`-separated components; `""` selects everything, for a last catch-all group).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamGroup {
    pub name: String,
    pub prefixes: Vec<String>,
    pub lr: f64,
}

impl ParamGroup {
    pub fn new<S: Into<String>>(name: impl Into<String>, prefixes: impl IntoIterator<Item = S>, lr: f64) -> Self {
        Self { name: name.into(), prefixes: prefixes.into_iter().map(Into::into).collect(), lr }
    }

    /// Whether one of the group's prefixes selects `path`.
    pub fn matches(&self, path: &str) -> bool {
        self.prefixes.iter().any(|p| path_matches_prefix(path, p))
    }
}

/// Adam hyper-parameters (torch defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamSettings {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// L2 penalty added to the gradient (`g + wd * p`, torch Adam, not AdamW).
    pub weight_decay: f64,
}

impl Default for AdamSettings {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 }
    }
}

impl AdamSettings {
    /// 0 <= beta < 1, eps > 0, weight decay >= 0, all finite.
    pub fn validate(&self) -> Result<()> {
        for (name, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(TrainError::Config(format!("Adam {name} must lie in [0, 1), got {b}")));
            }
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(TrainError::Config(format!("Adam eps must be positive and finite, got {}", self.eps)));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(TrainError::Config(format!(
                "Adam weight_decay must be non-negative and finite, got {}",
                self.weight_decay
            )));
        }
        Ok(())
    }
}

pub(super) fn check_lr(group: &str, lr: f64) -> Result<()> {
    if lr.is_finite() && lr >= 0.0 {
        Ok(())
    } else {
        Err(TrainError::Config(format!("learning rate of group {group:?} must be non-negative and finite, got {lr}")))
    }
}

/// One parameter's Adam state.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct ParamState {
    /// Updates this parameter has had (torch's per-parameter `step`).
    pub(super) step: u64,
    pub(super) shape: Vec<usize>,
    pub(super) exp_avg: Vec<f32>,
    pub(super) exp_avg_sq: Vec<f32>,
}

/// Adam over parameter groups with path-keyed, serialisable state.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupedAdam {
    pub(super) groups: Vec<ParamGroup>,
    pub(super) settings: AdamSettings,
    pub(super) states: BTreeMap<String, ParamState>,
    /// Path -> shape of every float parameter of the module, fixed at the first step;
    /// every later step (also after a reload) must meet the same set.
    pub(super) signature: Option<BTreeMap<String, Vec<usize>>>,
    pub(super) steps: u64,
}

/// A float parameter as the pre-step check sees it.
struct Seen {
    path: String,
    shape: Vec<usize>,
    grad_shape: Option<Vec<usize>>,
}

struct Inspector<'a> {
    stack: PathStack,
    grads: &'a GradientsParams,
    out: Vec<Seen>,
}

impl ModuleVisitor for Inspector<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.stack.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let grad_shape = self.grads.get::<D>(param.id).map(|g| g.dims().to_vec());
        self.out.push(Seen { path: self.stack.path(), shape: param.lazy_shape().to_vec(), grad_shape });
    }
}

/// The parameter's autodiff state, captured before the update and put back after it (as
/// burn's own optimisers do).
pub(super) struct AutodiffContext {
    require_grad: bool,
    distributed: bool,
    checkpointing: Option<burn::tensor::GradientCheckpointingStrategy>,
}

impl AutodiffContext {
    pub(super) fn capture<const D: usize>(t: &Tensor<D>) -> Self {
        let checkpointing = t.gradient_checkpointing_strategy();
        // burn panics asking a tensor without autodiff whether it is distributed.
        let on_autodiff = checkpointing.is_some();
        Self {
            require_grad: on_autodiff && t.is_require_grad(),
            distributed: on_autodiff && t.is_distributed(),
            checkpointing,
        }
    }

    pub(super) fn restore<const D: usize>(self, inner: Tensor<D>, id: ParamId) -> Tensor<D> {
        let Some(strategy) = self.checkpointing else {
            return inner;
        };
        let mut t = Tensor::from_inner(inner).with_gradient_checkpointing_strategy(strategy);
        if self.require_grad {
            t = t.require_grad();
        }
        if self.distributed {
            t = t.set_distributed(id);
        }
        t
    }
}

/// Scalars of one update, computed in f64 as torch does in Python, applied in f32.
#[derive(Debug, Clone, Copy)]
struct StepScalars {
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    neg_step_size: f32,
    bias_correction2_sqrt: f32,
    eps: f32,
    weight_decay: f32,
}

impl StepScalars {
    fn new(settings: &AdamSettings, lr: f64, step: u64) -> Self {
        let t = i32::try_from(step).unwrap_or(i32::MAX);
        let bias_correction1 = 1.0 - settings.beta1.powi(t);
        let bias_correction2 = 1.0 - settings.beta2.powi(t);
        Self {
            one_minus_beta1: (1.0 - settings.beta1) as f32,
            beta2: settings.beta2 as f32,
            one_minus_beta2: (1.0 - settings.beta2) as f32,
            neg_step_size: (-(lr / bias_correction1)) as f32,
            bias_correction2_sqrt: bias_correction2.sqrt() as f32,
            eps: settings.eps as f32,
            weight_decay: settings.weight_decay as f32,
        }
    }

    #[inline]
    fn update(&self, p: &mut f32, m: &mut f32, v: &mut f32, g: f32) {
        let g = if self.weight_decay != 0.0 { g + self.weight_decay * *p } else { g };
        *m += self.one_minus_beta1 * (g - *m);
        *v = *v * self.beta2 + self.one_minus_beta2 * g * g;
        let denom = v.sqrt() / self.bias_correction2_sqrt + self.eps;
        *p += self.neg_step_size * (*m / denom);
    }
}

fn adam_update(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], s: StepScalars) {
    p.par_iter_mut()
        .zip(m.par_iter_mut())
        .zip(v.par_iter_mut())
        .zip(g.par_iter())
        .with_min_len(PAR_MIN_LEN)
        .for_each(|(((p, m), v), &g)| s.update(p, m, v, g));
}

struct Stepper<'a> {
    stack: PathStack,
    groups: &'a [ParamGroup],
    settings: &'a AdamSettings,
    states: &'a mut BTreeMap<String, ParamState>,
    grads: &'a mut GradientsParams,
    error: Option<TrainError>,
}

impl Stepper<'_> {
    fn update<const D: usize>(
        &mut self,
        path: String,
        id: ParamId,
        tensor: Tensor<D>,
        grad: Tensor<D>,
    ) -> Result<Tensor<D>> {
        let group = self
            .groups
            .iter()
            .find(|g| g.matches(&path))
            .ok_or_else(|| TrainError::Invalid(format!("parameter {path} is in no parameter group")))?;
        let context = AutodiffContext::capture(&tensor);
        let dims = tensor.dims();
        let dtype = tensor.dtype();
        let inner = tensor.inner();
        let device = inner.device();
        let read = |t: Tensor<D>, what: &str| {
            t.try_into_vec_as::<f32>().map_err(|e| TrainError::Invalid(format!("cannot read {what} of {path}: {e:?}")))
        };
        let mut p = read(inner, "the value")?;
        let g = read(grad.inner(), "the gradient")?;
        let state = self.states.entry(path.clone()).or_insert_with(|| ParamState {
            step: 0,
            shape: dims.to_vec(),
            exp_avg: vec![0.0; p.len()],
            exp_avg_sq: vec![0.0; p.len()],
        });
        if state.exp_avg.len() != p.len() || g.len() != p.len() {
            return Err(TrainError::Invalid(format!(
                "parameter {path}: {} values, {} gradient values, {} state values",
                p.len(),
                g.len(),
                state.exp_avg.len()
            )));
        }
        state.step += 1;
        adam_update(
            &mut p,
            &g,
            &mut state.exp_avg,
            &mut state.exp_avg_sq,
            StepScalars::new(self.settings, group.lr, state.step),
        );
        let data = TensorData::new(p, dims)
            .try_cast(dtype)
            .map_err(|e| TrainError::Invalid(format!("cannot store {path} as {dtype:?}: {e:?}")))?;
        Ok(context.restore(Tensor::<D>::from_data(data, &device), id))
    }
}

impl ModuleMapper for Stepper<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.stack.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        if self.error.is_some() {
            return Param::from_mapped_value(id, tensor, mapper);
        }
        match self.update(self.stack.path(), id, tensor.clone(), grad) {
            Ok(t) => Param::from_mapped_value(id, t, mapper),
            Err(e) => {
                self.error = Some(e);
                Param::from_mapped_value(id, tensor, mapper)
            }
        }
    }
}

impl GroupedAdam {
    /// An optimiser with no state yet. Groups need distinct names and valid rates.
    pub fn new(groups: Vec<ParamGroup>, settings: AdamSettings) -> Result<Self> {
        settings.validate()?;
        if groups.is_empty() {
            return Err(TrainError::Config("Adam needs at least one parameter group".into()));
        }
        let mut names = BTreeSet::new();
        for g in &groups {
            if !names.insert(g.name.as_str()) {
                return Err(TrainError::Config(format!("parameter group {:?} is defined twice", g.name)));
            }
            if g.prefixes.is_empty() {
                return Err(TrainError::Config(format!(
                    "parameter group {:?} has no prefixes (use \"\" to select everything)",
                    g.name
                )));
            }
            check_lr(&g.name, g.lr)?;
        }
        Ok(Self { groups, settings, states: BTreeMap::new(), signature: None, steps: 0 })
    }

    pub fn groups(&self) -> &[ParamGroup] {
        &self.groups
    }

    pub fn settings(&self) -> &AdamSettings {
        &self.settings
    }

    /// The learning rate of a group.
    pub fn lr(&self, group: &str) -> Option<f64> {
        self.groups.iter().find(|g| g.name == group).map(|g| g.lr)
    }

    /// Sets a group's learning rate.
    pub fn set_lr(&mut self, group: &str, lr: f64) -> Result<()> {
        check_lr(group, lr)?;
        let known = self.groups.iter().map(|g| g.name.clone()).collect::<Vec<_>>();
        let g = self.groups.iter_mut().find(|g| g.name == group).ok_or_else(|| {
            TrainError::Invalid(format!("no parameter group {group:?} (groups: {})", known.join(", ")))
        })?;
        g.lr = lr;
        Ok(())
    }

    /// Every group's (name, learning rate), in group order.
    pub fn lrs(&self) -> Vec<(String, f64)> {
        self.groups.iter().map(|g| (g.name.clone(), g.lr)).collect()
    }

    /// The group a parameter path belongs to.
    pub fn group_of(&self, path: &str) -> Option<&ParamGroup> {
        self.groups.iter().find(|g| g.matches(path))
    }

    /// Calls of [`step`](Self::step) so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Updates a parameter has had (`None`: no state, e.g. frozen).
    pub fn param_step(&self, path: &str) -> Option<u64> {
        self.states.get(path).map(|s| s.step)
    }

    /// Paths that have state.
    pub fn state_paths(&self) -> impl Iterator<Item = &str> {
        self.states.keys().map(String::as_str)
    }

    /// Checks that a step of `module` with `grads` can run: every parameter with a
    /// gradient is in a group and has a gradient of its shape, and the module's float
    /// parameters (paths and shapes) are those of the first step (or of the saved state).
    pub fn check<M: Module>(&self, module: &M, grads: &GradientsParams) -> Result<()> {
        self.inspect(module, grads).map(|_| ())
    }

    fn inspect<M: Module>(&self, module: &M, grads: &GradientsParams) -> Result<BTreeMap<String, Vec<usize>>> {
        let mut inspector = Inspector { stack: PathStack::default(), grads, out: Vec::new() };
        module.visit(&mut inspector);
        let mut found = BTreeMap::new();
        let (mut no_group, mut bad_grad, mut dup) = (Vec::new(), Vec::new(), Vec::new());
        for s in inspector.out {
            if let Some(gs) = &s.grad_shape {
                if *gs != s.shape {
                    bad_grad.push(format!("{} (parameter {:?}, gradient {gs:?})", s.path, s.shape));
                }
                if self.group_of(&s.path).is_none() {
                    no_group.push(s.path.clone());
                }
            }
            if found.insert(s.path.clone(), s.shape).is_some() {
                dup.push(s.path);
            }
        }
        if !dup.is_empty() {
            return Err(TrainError::Invalid(format!("module has several parameters at path {}", listed(&dup))));
        }
        if let Some(sig) = &self.signature {
            let missing: Vec<String> = sig.keys().filter(|k| !found.contains_key(*k)).cloned().collect();
            let extra: Vec<String> = found.keys().filter(|k| !sig.contains_key(*k)).cloned().collect();
            let reshaped: Vec<String> = found
                .iter()
                .filter_map(|(k, s)| sig.get(k).filter(|t| *t != s).map(|t| format!("{k} (state {t:?}, module {s:?})")))
                .collect();
            if !(missing.is_empty() && extra.is_empty() && reshaped.is_empty()) {
                let mut parts = Vec::new();
                if !missing.is_empty() {
                    parts.push(format!("not in the module: {}", listed(&missing)));
                }
                if !extra.is_empty() {
                    parts.push(format!("not in the optimiser state: {}", listed(&extra)));
                }
                if !reshaped.is_empty() {
                    parts.push(format!("shape differs: {}", listed(&reshaped)));
                }
                return Err(TrainError::Invalid(format!(
                    "optimiser state does not fit the module (was it saved for another model?): {}",
                    parts.join("; ")
                )));
            }
        }
        if let Some((path, state)) = self.states.iter().find(|(p, s)| found.get(*p).is_some_and(|f| *f != s.shape)) {
            return Err(TrainError::Invalid(format!(
                "optimiser state of {path} has shape {:?}, the module's parameter {:?}",
                state.shape,
                found.get(path)
            )));
        }
        if !bad_grad.is_empty() {
            return Err(TrainError::Invalid(format!(
                "gradient shape differs from its parameter: {}",
                listed(&bad_grad)
            )));
        }
        if !no_group.is_empty() {
            let names = self.groups.iter().map(|g| g.name.as_str()).collect::<Vec<_>>().join(", ");
            return Err(TrainError::Config(format!(
                "parameters with gradients in no parameter group (groups: {names}; add a last group with prefix \"\" to catch all): {}",
                listed(&no_group)
            )));
        }
        Ok(found)
    }

    /// One Adam step: every parameter with a gradient in `grads` is updated with its
    /// group's rate; parameters without one (frozen) are left as they are and get no
    /// state. The updated parameters keep their autodiff state (require_grad).
    ///
    /// Everything is checked before any parameter changes ([`check`](Self::check)); on
    /// an error the module is consumed, so call `check` first to keep it.
    pub fn step<M: Module>(&mut self, module: M, mut grads: GradientsParams) -> Result<M> {
        let found = self.inspect(&module, &grads)?;
        let mut stepper = Stepper {
            stack: PathStack::default(),
            groups: &self.groups,
            settings: &self.settings,
            states: &mut self.states,
            grads: &mut grads,
            error: None,
        };
        let module = module.map(&mut stepper);
        if let Some(e) = stepper.error {
            return Err(e);
        }
        self.signature.get_or_insert(found);
        self.steps += 1;
        Ok(module)
    }

    /// Refuses a state whose groups (names and prefixes, in order) differ from `groups`;
    /// the rates may differ (a scheduler changes them).
    pub fn check_groups(&self, groups: &[ParamGroup]) -> Result<()> {
        let key = |gs: &[ParamGroup]| gs.iter().map(|g| (g.name.clone(), g.prefixes.clone())).collect::<Vec<_>>();
        if key(&self.groups) != key(groups) {
            return Err(TrainError::Config(format!(
                "optimiser state has groups {:?}, the config {:?}",
                key(&self.groups),
                key(groups)
            )));
        }
        Ok(())
    }

    /// [`check_groups`](Self::check_groups), and the settings must be equal too.
    pub fn check_config(&self, groups: &[ParamGroup], settings: &AdamSettings) -> Result<()> {
        self.check_groups(groups)?;
        if self.settings != *settings {
            return Err(TrainError::Config(format!(
                "optimiser state has settings {:?}, the config {settings:?}",
                self.settings
            )));
        }
        Ok(())
    }
}
