//! Grid pooling at the start of stages 1..: `f' = GELU(LN(segment_max(Linear(x))))` over
//! the clusters `unique(cloud, grid // 2)`. The segment max is a gather of the argmax rows,
//! so its gradient reaches the maximal parent of each cluster and channel, as
//! `torch_scatter.segment_csr(reduce="max")` does.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::clusters::Clusters;
use crate::error::{ModelError, Result};
use crate::init::{linear, SeededRng};

/// State-dict `down.proj` and `down.norm.0`.
#[derive(Module, Debug)]
pub struct GridPooling {
    /// Linear C_prev -> C.
    pub proj: Linear,
    /// LayerNorm over C.
    pub norm: LayerNorm,
}

impl GridPooling {
    /// A randomly initialised pooling from `c_in` to `c_out` channels.
    pub fn new(c_in: usize, c_out: usize, eps: f64, rng: &mut SeededRng, device: &Device) -> Self {
        Self {
            proj: linear(c_in, c_out, rng, device),
            norm: LayerNormConfig::new(c_out).with_epsilon(eps).init(device),
        }
    }

    /// x: [N, C_in] -> [M, C_out], M = clusters.
    pub fn forward(&self, x: Tensor<2>, clusters: &Clusters) -> Result<Tensor<2>> {
        let h = self.proj.forward(x);
        let pooled = segment_max(h, clusters)?;
        Ok(gelu(self.norm.forward(pooled)))
    }
}

/// Per cluster and channel, the maximum over the cluster's rows: h [N, C] -> [M, C].
pub fn segment_max(h: Tensor<2>, clusters: &Clusters) -> Result<Tensor<2>> {
    let [n, c] = h.dims();
    if n != clusters.cluster_of.len() {
        return Err(ModelError::shape(clusters.cluster_of.len(), n));
    }
    let values = h.clone().into_data().convert::<f32>().try_into_vec::<f32>().map_err(ModelError::readback)?;
    let index = clusters.argmax(&values, c);
    let device = h.device();
    let index: Tensor<2, Int> = Tensor::from_data(TensorData::new(index, [clusters.len(), c]), &device);
    Ok(h.gather(0, index))
}
