//! Plumbing for operations with a hand-written backward on the flex backend: unwrapping a
//! burn `Tensor` into its autodiff flex tensor, reading and building flex tensors, and
//! wrapping a result back. The operations themselves: `dinov2::train_op` (a whole block),
//! [`patch_attention_tracked`] (Utonia's patch attention) and [`layer_norm_tracked`].

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{
    Autodiff, BackendTensor, DispatchAutodiffContext, DispatchTensor, DispatchTensorKind, Flex,
    GradientCheckpointingStrategy,
};
use burn::tensor::{Tensor, TensorData};

use super::attention::{patch_attention_into, Kernel};
use super::grad::{attention_backward, layer_norm_backward, layer_norm_stats};
use crate::encoders::utonia::patches::PatchGroup;

/// An autodiff tensor of the flex backend.
pub(crate) type AdTensor = FloatTensor<Autodiff<Flex>>;

/// A flex tensor of `values` with `shape`.
pub(crate) fn flex(values: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.to_vec()))
}

/// The values of a flex tensor as f32.
pub(crate) fn flex_values(t: FlexTensor) -> Option<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().ok()
}

/// A shared handle to `t` whose values are one contiguous f32 slice (`as_slice`), copied
/// only when `t` is a strided view; None for other element types.
pub(crate) fn contiguous_f32(t: FlexTensor) -> Option<FlexTensor> {
    let t = if t.as_slice::<f32>().is_some() { t } else { t.to_contiguous() };
    t.as_slice::<f32>().is_some().then_some(t)
}

/// The values of a tensor that [`contiguous_f32`] returned (empty otherwise).
pub(crate) fn f32_slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().unwrap_or_default()
}

/// The autodiff flex tensor inside a dispatch tensor, or None on another backend.
pub(crate) fn autodiff_flex(t: DispatchTensor) -> Option<AdTensor> {
    match t.kind {
        DispatchTensorKind::Autodiff(inner) => match *inner {
            DispatchTensorKind::Flex(BackendTensor::Autodiff(t)) => Some(t),
            _ => None,
        },
        _ => None,
    }
}

/// Whether a tensor lives on the flex (CPU) backend, with or without autodiff: the fused
/// kernels read and write host memory, so on any other backend the burn operations run.
pub fn on_flex<const D: usize>(t: &Tensor<D>) -> bool {
    match t.clone().into_dispatch().kind {
        DispatchTensorKind::Flex(_) => true,
        DispatchTensorKind::Autodiff(inner) => matches!(*inner, DispatchTensorKind::Flex(_)),
        #[allow(unreachable_patterns)]
        _ => false,
    }
}

/// The checkpointing strategy of the first autodiff tensor, None when none has autodiff.
pub(crate) fn strategy(tensors: &[DispatchTensor]) -> Option<GradientCheckpointingStrategy> {
    tensors.iter().find_map(|t| match t.autodiff {
        DispatchAutodiffContext::Enabled(s) => Some(s),
        DispatchAutodiffContext::Disabled => None,
    })
}

/// An autodiff flex tensor as a burn `Tensor`.
pub(crate) fn wrap<const D: usize>(t: AdTensor, strategy: GradientCheckpointingStrategy) -> Tensor<D> {
    let kind = DispatchTensorKind::Autodiff(Box::new(DispatchTensorKind::Flex(BackendTensor::Autodiff(t))));
    Tensor::from_dispatch(DispatchTensor { kind, autodiff: DispatchAutodiffContext::Enabled(strategy) })
}

/// What the attention backward needs: the (rotated) qkv of the padded sequence.
#[derive(Debug)]
struct SavedQkv {
    qkv: Vec<f32>,
    heads: usize,
    d: usize,
    groups: Vec<PatchGroup>,
}

/// Backward step of [`patch_attention_tracked`]; the probabilities are recomputed, so
/// the graph keeps only qkv (a 1024-point patch would otherwise keep 4 MB per head).
#[derive(Debug)]
struct PatchAttentionOp;

impl Backward<Flex, 1> for PatchAttentionOp {
    type State = Arc<SavedQkv>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let d_out = grads.consume::<Flex>(&ops.node);
        let [parent] = ops.parents;
        let (Some(node), Some(d_out)) = (parent, flex_values(d_out)) else {
            return;
        };
        let s = &ops.state;
        let dqkv = attention_backward(&s.qkv, None, &d_out, s.heads, s.d, &s.groups);
        let slots = dqkv.len() / (3 * s.heads * s.d);
        grads.register::<Flex>(node.id, flex(dqkv, &[slots, 3 * s.heads * s.d]));
    }
}

fn run_attention<C: CheckpointStrategy>(
    qkv: AdTensor,
    heads: usize,
    d: usize,
    groups: &[PatchGroup],
) -> Option<AdTensor> {
    let values = flex_values(qkv.primitive().clone())?;
    let slots = values.len() / (3 * heads * d);
    let mut out = Vec::new();
    patch_attention_into(Kernel::Auto, &values, heads, d, groups, &mut out);
    let out = flex(out, &[slots, heads * d]);
    Some(match PatchAttentionOp.prepare::<C>([qkv.node()]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            prep.finish(Arc::new(SavedQkv { qkv: values, heads, d, groups: groups.to_vec() }), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    })
}

/// Differentiable patch attention on the flex backend with autodiff: the forward is the
/// fused kernel, the backward recomputes each (patch, head)'s probabilities. None on other
/// backends (the caller uses burn's `attention`).
/// qkv: [P, 3, H, d] (as [P, 3 H d]) -> [P, H d]
pub fn patch_attention_tracked(qkv: Tensor<2>, heads: usize, d: usize, groups: &[PatchGroup]) -> Option<Tensor<2>> {
    let dispatch = qkv.into_dispatch();
    let strategy = strategy(std::slice::from_ref(&dispatch))?;
    let t = autodiff_flex(dispatch)?;
    let out = match strategy {
        GradientCheckpointingStrategy::Disabled => run_attention::<NoCheckpointing>(t, heads, d, groups)?,
        GradientCheckpointingStrategy::Balanced => run_attention::<BalancedCheckpointing>(t, heads, d, groups)?,
    };
    Some(wrap(out, strategy))
}

/// What the LayerNorm backward needs.
#[derive(Debug)]
struct SavedNorm {
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    gamma: Vec<f32>,
    shape: Vec<usize>,
}

/// Backward step of [`layer_norm_tracked`]: parents (x, gamma, beta).
#[derive(Debug)]
struct LayerNormOp;

impl Backward<Flex, 3> for LayerNormOp {
    type State = Arc<SavedNorm>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let Some(dy) = flex_values(dy) else {
            return;
        };
        let s = &ops.state;
        let (dx, dgamma, dbeta) = layer_norm_backward(&dy, &s.xhat, &s.rstd, &s.gamma);
        let c = [s.gamma.len()];
        for (parent, (grad, shape)) in ops.parents.iter().zip([(dx, &s.shape[..]), (dgamma, &c), (dbeta, &c)]) {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, flex(grad, shape));
            }
        }
    }
}

fn run_layer_norm<C: CheckpointStrategy>(tensors: [AdTensor; 3], eps: f64) -> Option<AdTensor> {
    let nodes = [tensors[0].node(), tensors[1].node(), tensors[2].node()];
    let shape = tensors[0].primitive().layout().shape().to_vec();
    let [x, gamma, beta] = tensors.map(|t| contiguous_f32(t.primitive().clone()));
    let (x, gamma, beta) = (x?, gamma?, beta?);
    let (x, gamma, beta) = (f32_slice(&x), f32_slice(&gamma).to_vec(), f32_slice(&beta));
    if gamma.len() != beta.len() || gamma.is_empty() || !x.len().is_multiple_of(gamma.len()) {
        return None;
    }
    let (xhat, rstd, y) = layer_norm_stats(x, &gamma, beta, eps);
    let out = flex(y, &shape);
    Some(match LayerNormOp.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(Arc::new(SavedNorm { xhat, rstd, gamma, shape }), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    })
}

/// A LayerNorm (over the last axis, with a shift) as one differentiable operation on the
/// flex backend with autodiff: row-parallel forward and backward instead of burn's chain
/// of single-threaded elementwise nodes. None on other backends or without a shift (the
/// caller runs burn's `LayerNorm`).
/// x: [..., C] -> [..., C]
pub fn layer_norm_tracked<const D: usize>(x: Tensor<D>, norm: &burn::nn::LayerNorm, eps: f64) -> Option<Tensor<D>> {
    let beta = norm.beta.as_ref()?;
    let dispatch = [x.into_dispatch(), norm.gamma.val().into_dispatch(), beta.val().into_dispatch()];
    let strategy = strategy(&dispatch)?;
    let [x, gamma, beta] = dispatch.map(autodiff_flex);
    let tensors = [x?, gamma?, beta?];
    let out = match strategy {
        GradientCheckpointingStrategy::Disabled => run_layer_norm::<NoCheckpointing>(tensors, eps)?,
        GradientCheckpointingStrategy::Balanced => run_layer_norm::<BalancedCheckpointing>(tensors, eps)?,
    };
    Some(wrap(out, strategy))
}
