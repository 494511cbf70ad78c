//! Putting a state dict onto burn parameters while recording every missing, unexpected
//! and mis-shaped key, shared by the DINOv2 and Utonia loaders.

use std::collections::BTreeSet;

use burn::module::Param;
use burn::nn::LayerNorm;
use burn::tensor::{Device, Tensor, TensorData};

use super::state_dict::{RawTensor, StateDict};
use crate::error::{MismatchedKey, ModelError, Result};

/// Removes a wrapper prefix (`backbone.`, `module.` ...) shared by every key.
pub(crate) fn strip_prefixes(dict: StateDict, prefixes: &[&str]) -> StateDict {
    let Some(prefix) = prefixes.iter().find(|p| !dict.is_empty() && dict.keys().all(|k| k.starts_with(*p))) else {
        return dict;
    };
    dict.into_iter().map(|(k, v)| (k[prefix.len()..].to_string(), v)).collect()
}

/// Tracks which keys were used, missing or mis-shaped while loading.
pub(crate) struct Loader<'a> {
    pub dict: &'a StateDict,
    pub device: Device,
    used: BTreeSet<String>,
    missing: Vec<String>,
    mismatched: Vec<MismatchedKey>,
}

impl<'a> Loader<'a> {
    pub fn new(dict: &'a StateDict, device: Device) -> Self {
        Self { dict, device, used: BTreeSet::new(), missing: Vec::new(), mismatched: Vec::new() }
    }

    /// The tensor stored under `key` when it has `shape`; records the fault otherwise.
    pub fn take(&mut self, key: &str, shape: &[usize]) -> Option<&'a RawTensor> {
        let Some(t) = self.dict.get(key) else {
            self.missing.push(key.to_string());
            return None;
        };
        self.used.insert(key.to_string());
        if t.shape != shape {
            self.mismatched.push(MismatchedKey {
                key: key.to_string(),
                expected: shape.to_vec(),
                found: t.shape.clone(),
            });
            return None;
        }
        Some(t)
    }

    pub fn tensor<const D: usize>(&self, data: Vec<f32>, shape: [usize; D]) -> Tensor<D> {
        Tensor::from_data(TensorData::new(data, shape), &self.device)
    }

    /// Replaces a parameter with the stored tensor, keeping whether it trains.
    pub fn param<const D: usize>(&mut self, target: &mut Param<Tensor<D>>, key: &str) {
        let shape: [usize; D] = target.shape().dims();
        if let Some(t) = self.take(key, &shape) {
            let require_grad = target.is_require_grad();
            *target = Param::from_tensor(self.tensor(t.data.clone(), shape)).set_require_grad(require_grad);
        }
    }

    /// `{prefix}.weight` and `{prefix}.bias` of a LayerNorm.
    pub fn norm(&mut self, norm: &mut LayerNorm, prefix: &str) {
        self.param(&mut norm.gamma, &format!("{prefix}.weight"));
        if let Some(beta) = norm.beta.as_mut() {
            self.param(beta, &format!("{prefix}.bias"));
        }
    }

    /// torch `[out, in]` values -> burn `[in, out]`.
    pub fn transposed(data: &[f32], d_out: usize, d_in: usize) -> Vec<f32> {
        let mut w = vec![0.0; data.len()];
        for o in 0..d_out {
            for i in 0..d_in {
                w[i * d_out + o] = data[o * d_in + i];
            }
        }
        w
    }

    /// Ok when every needed key was found with its shape and every stored key (but the
    /// `ignored` ones) was used; otherwise one error listing all of them.
    pub fn finish(self, ignored: &[&str]) -> Result<()> {
        let unexpected: Vec<String> =
            self.dict.keys().filter(|k| !self.used.contains(*k) && !ignored.contains(&k.as_str())).cloned().collect();
        if self.missing.is_empty() && unexpected.is_empty() && self.mismatched.is_empty() {
            Ok(())
        } else {
            Err(ModelError::Weights { missing: self.missing, unexpected, mismatched: self.mismatched })
        }
    }
}
