//! 3D rotary position embedding of Utonia: a head of dim `3m` is split into one m-wide
//! slice per axis; slice a rotates by `theta = p_a * f` with `f = base^(-2j/m)`,
//! j < m/2, as `seg * [cos, cos] + cat(-seg[m/2:], seg[:m/2]) * [sin, sin]`.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};

/// Axes of the rotation.
const AXES: usize = 3;

/// The frequencies (a buffer in the reference, stored as `attn.rope.inv_freq`; never
/// trained).
#[derive(Module, Debug)]
pub struct Rope {
    /// `[head_dim / 6]`.
    pub inv_freq: Param<Tensor<1>>,
}

impl Rope {
    /// The frequencies `inv_freq` (see `UtoniaConfig::rope_inv_freq`).
    pub fn new(inv_freq: Vec<f32>, device: &Device) -> Self {
        let n = inv_freq.len();
        let t = Tensor::from_data(TensorData::new(inv_freq, [n]), device);
        Self { inv_freq: Param::from_tensor(t).set_require_grad(false) }
    }

    /// cos and sin of every angle: coord [N, 3] -> ([N, 1, head_dim], [N, 1, head_dim]).
    pub fn cos_sin(&self, coord: Tensor<2>) -> (Tensor<3>, Tensor<3>) {
        let [n, _] = coord.dims();
        let f = self.inv_freq.val().detach();
        let [half] = f.dims();
        // [N, 3, 1] * [1, 1, m/2] -> [N, 3, m/2] -> [N, 3, m] -> [N, 1, 3m]
        let emb = coord.reshape([n, AXES, 1]) * f.reshape([1, 1, half]);
        let emb = Tensor::cat(vec![emb.clone(), emb], 2).reshape([n, 1, AXES * 2 * half]);
        (emb.clone().cos(), emb.sin())
    }

    /// x: [N, H, head_dim] rotated by the angles of its points -> [N, H, head_dim]
    pub fn apply(x: Tensor<3>, cos: &Tensor<3>, sin: &Tensor<3>) -> Tensor<3> {
        let [n, h, d] = x.dims();
        let half = d / (2 * AXES);
        // [N, H, 3, 2, m/2]: per axis, the two halves.
        let parts = x.clone().reshape([n, h, AXES, 2, half]);
        let x1 = parts.clone().narrow(3, 0, 1);
        let x2 = parts.narrow(3, 1, 1);
        let rotated = Tensor::cat(vec![x2.neg(), x1], 3).reshape([n, h, d]);
        x * cos.clone() + rotated * sin.clone()
    }
}
