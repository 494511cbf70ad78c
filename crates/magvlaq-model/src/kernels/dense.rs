//! Snapshots of burn layers as the dense kernels of `magvlaq-kernels` (the fused inference
//! path runs on them), and the readback of a tensor's values.

use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;

pub use magvlaq_kernels::rows::*;

use crate::error::{ModelError, Result};

/// A tensor's values as f32.
pub fn tensor_values<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(ModelError::readback)
}

/// The current values of `norm`, with its epsilon (a burn `LayerNorm` does not expose its
/// own).
pub fn dense_norm(norm: &LayerNorm, eps: f64) -> Result<DenseNorm> {
    let beta = norm.beta.as_ref().map(|b| tensor_values(b.val())).transpose()?;
    Ok(DenseNorm { gamma: tensor_values(norm.gamma.val())?, beta, eps })
}

/// The current values of a burn `Linear` (weight `[d_in, d_out]`).
pub fn dense_linear(linear: &Linear) -> Result<DenseLinear> {
    dense_linear_from(linear.weight.val(), linear.bias.as_ref().map(|b| b.val()))
}

/// From a weight `[d_in, d_out]` and an optional bias `[d_out]`.
pub fn dense_linear_from(weight: Tensor<2>, bias: Option<Tensor<1>>) -> Result<DenseLinear> {
    let [d_in, d_out] = weight.dims();
    let bias = bias.map(tensor_values).transpose()?;
    DenseLinear::new(tensor_values(weight)?, bias, d_in, d_out)
        .ok_or_else(|| ModelError::Shape { expected: format!("bias of {d_out}"), found: "another length".into() })
}
