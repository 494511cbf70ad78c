//! Submanifold 3x3x3 sparse convolution (spconv `SubMConv3d` semantics): for every active
//! voxel p, `y[p] = b + sum_k W_k x[p + offset_k]` over active neighbours only, offset
//! `k = 9a + 3b + c <-> (a - 1, b - 1, c - 1)` on the grid axes (x, y, z), a
//! cross-correlation. Computed as gather -> matmul -> scatter-add per offset, all burn ops,
//! so autodiff differentiates it.

use burn::module::{Module, Param};
use burn::tensor::{Device, IndexingUpdateOp, Tensor};

use super::geometry::OffsetTensors;
use super::neighbours::{CENTRE, KERNEL_VOLUME};
use crate::init::{normal_tensor, SeededRng};

/// Standard deviation of the reference's truncated-normal init.
const INIT_STD: f64 = 0.02;

/// The convolution: weight `[27, C_in, C_out]` (burn layout of spconv's
/// `[C_out, 3, 3, 3, C_in]`), bias `[C_out]`.
#[derive(Module, Debug)]
pub struct SubMConv3d {
    /// `[27, C_in, C_out]`, offset-major.
    pub weight: Param<Tensor<3>>,
    /// `[C_out]`.
    pub bias: Param<Tensor<1>>,
}

impl SubMConv3d {
    /// A randomly initialised convolution, drawn from `rng`.
    pub fn new(c_in: usize, c_out: usize, rng: &mut SeededRng, device: &Device) -> Self {
        Self {
            weight: Param::from_tensor(normal_tensor([KERNEL_VOLUME, c_in, c_out], INIT_STD, rng, device)),
            bias: Param::from_tensor(Tensor::zeros([c_out], device)),
        }
    }

    /// `[C_in, C_out]` weight of offset k.
    fn offset_weight(&self, w: &Tensor<3>, k: usize) -> Tensor<2> {
        let [_, c_in, c_out] = w.dims();
        w.clone().narrow(0, k, 1).reshape([c_in, c_out])
    }

    /// x: [N, C_in] -> [N, C_out]; `offsets` are the stage's non-centre neighbour lists.
    pub fn forward(&self, x: Tensor<2>, offsets: &[OffsetTensors]) -> Tensor<2> {
        let w = self.weight.val();
        let mut y = x.clone().matmul(self.offset_weight(&w, CENTRE));
        for o in offsets {
            let rows = x.clone().select(0, o.input.clone()).matmul(self.offset_weight(&w, o.k));
            y = y.select_assign(0, o.output.clone(), rows, IndexingUpdateOp::Add);
        }
        y + self.bias.val().unsqueeze::<2>()
    }
}
