//! BoQ's transformer encoder layer over the real tokens only. Each sample's real tokens
//! are packed into one group of rows and its self-attention runs through
//! [`grouped_attention`] (the fused kernel; in training on the CPU a backward that
//! recomputes the probabilities), so memory grows with one `[n, n]` block per running
//! (sample, head) job instead of burn's `[B, H, N, N]` kept for the backward: the ground
//! side's ~10,000 tokens per sample (every scale) needed about 20 GB for a batch of 4.
//! Outputs at the real tokens equal burn's masked `TransformerEncoderLayer` (post-norm,
//! ReLU, no dropout); padding slots come back as zeros, which no attention reads (they
//! are masked as keys everywhere).

use burn::nn::transformer::TransformerEncoderLayer;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::encoders::utonia::patches::PatchGroup;
use crate::error::{ModelError, Result};
use crate::kernels::grouped::{grouped_attention, QKV};
/// A mask value at or above this marks a real token.
const REAL: f32 = 0.5;

/// The real tokens of a padded batch `[B, N]`, packed sample by sample.
#[derive(Debug, Clone)]
pub struct Packing {
    /// `[P]`: the slot of `[B * N]` of each packed row.
    gather: Tensor<1, Int>,
    /// `[B * N]`: the packed row of each slot; padding slots take row P (a zero row).
    scatter: Tensor<1, Int>,
    /// One group per run of samples with equal real counts (empty samples have none).
    groups: Vec<PatchGroup>,
    batch: usize,
    slots: usize,
}

impl Packing {
    /// mask: [B, N] (1 real, 0 padding; None: every token real)
    pub fn new(batch: usize, slots: usize, mask: Option<&Tensor<2>>, device: &Device) -> Result<Self> {
        let real: Vec<bool> = match mask {
            None => vec![true; batch * slots],
            Some(m) => {
                let [mb, mn] = m.dims();
                if (mb, mn) != (batch, slots) {
                    return Err(ModelError::Shape {
                        expected: format!("a BoQ mask [{batch}, {slots}]"),
                        found: format!("{:?}", [mb, mn]),
                    });
                }
                let v = m.clone().into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| {
                    ModelError::Shape { expected: "f32 BoQ mask values".into(), found: format!("{e:?}") }
                })?;
                v.iter().map(|&x| x >= REAL).collect()
            }
        };
        let mut gather: Vec<i64> = Vec::with_capacity(real.len());
        let mut groups: Vec<PatchGroup> = Vec::new();
        for (i, row) in real.chunks(slots.max(1)).take(batch).enumerate() {
            let before = gather.len();
            gather.extend(row.iter().enumerate().filter(|(_, &r)| r).map(|(j, _)| (i * slots + j) as i64));
            let n = gather.len() - before;
            match groups.last_mut() {
                Some(g) if g.len == n => g.count += 1,
                _ if n > 0 => groups.push(PatchGroup { len: n, count: 1 }),
                _ => {}
            }
        }
        let packed = gather.len();
        let mut scatter = vec![packed as i64; batch * slots];
        for (row, &slot) in gather.iter().enumerate() {
            scatter[slot as usize] = row as i64;
        }
        let ints = |v: Vec<i64>| {
            let n = v.len();
            Tensor::<1, Int>::from_data(TensorData::new(v, [n]), device)
        };
        Ok(Self { gather: ints(gather), scatter: ints(scatter), groups, batch, slots })
    }

    /// x: [B, N, C] -> [P, C] (the real tokens, sample by sample)
    pub fn pack(&self, x: Tensor<3>) -> Tensor<2> {
        let [b, n, c] = x.dims();
        x.reshape([b * n, c]).select(0, self.gather.clone())
    }

    /// x: [P, C] -> [B, N, C] (zeros at the padding slots)
    pub fn unpack(&self, x: Tensor<2>) -> Tensor<3> {
        let [_, c] = x.dims();
        let zero = Tensor::<2>::zeros([1, c], &x.device());
        Tensor::cat(vec![x, zero], 0).select(0, self.scatter.clone()).reshape([self.batch, self.slots, c])
    }

    /// Real tokens in all.
    pub fn packed(&self) -> usize {
        self.gather.dims()[0]
    }
}

/// One post-norm encoder layer on the packed real tokens:
/// x = LN1(x + SelfAttn(x)); x = LN2(x + FF(x)).
/// x: [P, d] -> [P, d]
pub fn encoder_layer(layer: &TransformerEncoderLayer, x: Tensor<2>, packing: &Packing) -> Tensor<2> {
    let mha = &layer.mha;
    let (heads, d) = (mha.n_heads, mha.d_k);
    let qkv =
        Tensor::cat(vec![mha.query.forward(x.clone()), mha.key.forward(x.clone()), mha.value.forward(x.clone())], 1);
    debug_assert_eq!(qkv.dims()[1], QKV * heads * d);
    let attended = grouped_attention(qkv, heads, d, &packing.groups);
    let x = layer.norm_1.forward(x + mha.output.forward(attended));
    layer.norm_2.forward(x.clone() + layer.pwff.forward(x))
}
