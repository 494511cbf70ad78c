//! A row gather as one differentiable operation on the flex backend: out[i] = x[index[i]]
//! (the ground tokens' layout: every token set's rows and the padding's zero row into one
//! padded batch), a parallel copy forward and a scatter-add backward. burn's `select`
//! on this backend copies element by element, several times slower for 10^4 rows.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Flex, GradientCheckpointingStrategy};
use burn::tensor::{Int, Tensor, TensorData};

use super::autodiff::{autodiff_flex, contiguous_f32, f32_slice, flex, flex_values, on_flex, strategy, wrap, AdTensor};
use super::gather_rows;

/// What the backward needs: the source's row count and the index.
#[derive(Debug)]
struct SavedIndex {
    rows: usize,
    cols: usize,
    index: Vec<usize>,
}

/// `dx[index[i]] += dy[i]` over rows of `cols`. dy: [M, C] -> dx [rows, C]
fn scatter_add_rows(dy: &[f32], cols: usize, index: &[usize], rows: usize) -> Vec<f32> {
    let mut dx = vec![0f32; rows * cols];
    for (row, &i) in dy.chunks_exact(cols).zip(index) {
        for (d, g) in dx[i * cols..(i + 1) * cols].iter_mut().zip(row) {
            *d += g;
        }
    }
    dx
}

#[derive(Debug)]
struct GatherOp;

impl Backward<Flex, 1> for GatherOp {
    type State = Arc<SavedIndex>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let [parent] = ops.parents;
        let (Some(node), Some(dy)) = (parent, flex_values(dy)) else {
            return;
        };
        let s = &ops.state;
        grads.register::<Flex>(node.id, flex(scatter_add_rows(&dy, s.cols, &s.index, s.rows), &[s.rows, s.cols]));
    }
}

fn run_gather<C: CheckpointStrategy>(x: AdTensor, index: &[usize]) -> Option<AdTensor> {
    let [rows, cols]: [usize; 2] = x.primitive().layout().shape().to_vec().try_into().ok()?;
    let values = contiguous_f32(x.primitive().clone())?;
    let out = flex(gather_rows(f32_slice(&values), cols, index), &[index.len(), cols]);
    Some(match GatherOp.prepare::<C>([x.node()]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(Arc::new(SavedIndex { rows, cols, index: index.to_vec() }), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    })
}

/// Rows `index` of `x`, in that order (an index may repeat). On the flex backend a
/// parallel copy (and with autodiff a scatter-add backward); elsewhere burn's `select`.
/// Every index must be below x's row count (checked: Err names the first that is not).
/// x: [R, C], index: [M] -> [M, C]
pub fn select_rows(x: Tensor<2>, index: &[usize]) -> crate::error::Result<Tensor<2>> {
    let [rows, cols] = x.dims();
    if let Some(bad) = index.iter().find(|&&i| i >= rows) {
        return Err(crate::error::ModelError::shape(format!("row indices below {rows}"), bad));
    }
    let device = x.device();
    if on_flex(&x) {
        if !x.is_tracked() {
            if let Ok(values) = x.clone().into_data().convert::<f32>().try_into_vec::<f32>() {
                let out = gather_rows(&values, cols, index);
                return Ok(Tensor::from_data(TensorData::new(out, [index.len(), cols]), &device));
            }
        } else {
            let dispatch = x.clone().into_dispatch();
            if let Some(strategy) = strategy(std::slice::from_ref(&dispatch)) {
                let out = autodiff_flex(dispatch).and_then(|t| match strategy {
                    GradientCheckpointingStrategy::Disabled => run_gather::<NoCheckpointing>(t, index),
                    GradientCheckpointingStrategy::Balanced => run_gather::<BalancedCheckpointing>(t, index),
                });
                if let Some(out) = out {
                    return Ok(wrap(out, strategy));
                }
            }
        }
    }
    let idx: Vec<i64> = index.iter().map(|&i| i as i64).collect();
    Ok(x.select(0, Tensor::<1, Int>::from_data(TensorData::new(idx, [index.len()]), &device)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default()
    }

    /// Forward and gradient against burn's `select` (repeated rows accumulate).
    #[test]
    fn matches_burn_select_forward_and_backward() {
        let dev = Device::flex().autodiff();
        let x: Vec<f32> = (0..5 * 3).map(|v| v as f32 * 0.5 - 2.0).collect();
        let index = [4usize, 0, 2, 2, 4, 1];
        let coef = Tensor::<2>::from_data(
            TensorData::new((0..index.len() * 3).map(|v| 1.0 + v as f32).collect::<Vec<_>>(), [index.len(), 3]),
            &dev,
        );
        let a = Tensor::<2>::from_data(TensorData::new(x.clone(), [5, 3]), &dev).require_grad();
        let b = Tensor::<2>::from_data(TensorData::new(x, [5, 3]), &dev).require_grad();
        // A computed input (not a leaf), as the head's tokens are.
        let fused = select_rows(a.clone().mul_scalar(1.0), &index).unwrap_or_else(|e| panic!("{e}"));
        let idx = Tensor::<1, Int>::from_data(TensorData::new(index.map(|i| i as i64).to_vec(), [6]), &dev);
        let want = b.clone().select(0, idx);
        assert_eq!(values(fused.clone()), values(want.clone()));
        let ga = (fused * coef.clone()).sum().backward();
        let gb = (want * coef).sum().backward();
        let (da, db) = (a.grad(&ga).map(values), b.grad(&gb).map(values));
        assert!(da.is_some());
        assert_eq!(da, db);
        // Row 3 is never read: its gradient is 0; row 4 is read twice: the sum.
        let da = da.unwrap_or_default();
        assert_eq!(&da[9..12], &[0.0, 0.0, 0.0]);
        assert_eq!(da[12], 1.0 + 13.0);
    }

    #[test]
    fn plain_tensors_and_bad_indices() {
        let dev = Device::flex();
        let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [2, 2]), &dev);
        let y = select_rows(x.clone(), &[1, 1, 0]).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(values(y), vec![3.0, 4.0, 3.0, 4.0, 1.0, 2.0]);
        let err = select_rows(x, &[0, 2]).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("below 2"), "{err}");
    }
}
