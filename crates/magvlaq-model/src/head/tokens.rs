//! Point tokens of a batch of clouds and their padded, masked form.

use burn::tensor::{Tensor, TensorData};

use crate::error::{ModelError, Result};

/// Features of a batch of clouds stacked along the rows, with offsets.
#[derive(Debug, Clone)]
pub struct PointTokens {
    /// `[N_total, C]`.
    pub feat: Tensor<2>,
    /// Cumulative row counts, `B + 1` entries starting at 0.
    pub offsets: Vec<usize>,
    /// `[N_total, 3]` token positions in metres in the scan's frame (sensor at the
    /// origin), when known: what `head.lidar_position_octaves` encodes.
    pub pos: Option<Tensor<2>>,
}

impl PointTokens {
    /// Checked construction.
    pub fn new(feat: Tensor<2>, offsets: Vec<usize>) -> Result<Self> {
        let [n, _] = feat.dims();
        if offsets.first() != Some(&0) || offsets.last() != Some(&n) || offsets.windows(2).any(|w| w[0] > w[1]) {
            return Err(ModelError::shape(format!("offsets from 0 to {n}, non-decreasing"), &offsets));
        }
        Ok(Self { feat, offsets, pos: None })
    }

    /// The same tokens with positions. pos: [N_total, 3] metres
    pub fn with_positions(mut self, pos: Tensor<2>) -> Result<Self> {
        let [n, _] = self.feat.dims();
        if pos.dims() != [n, 3] {
            return Err(ModelError::shape(format!("token positions [{n}, 3]"), pos.dims()));
        }
        self.pos = Some(pos);
        Ok(self)
    }

    /// Number of clouds.
    pub fn batch(&self) -> usize {
        self.offsets.len() - 1
    }

    /// The same offsets over transformed features.
    pub fn map(&self, f: impl FnOnce(Tensor<2>) -> Tensor<2>) -> Self {
        Self { feat: f(self.feat.clone()), offsets: self.offsets.clone(), pos: self.pos.clone() }
    }

    /// Mean over each cloud's rows. -> [B, C] (an empty cloud gives zeros).
    pub fn mean(&self) -> Tensor<2> {
        let [_, c] = self.feat.dims();
        let device = self.feat.device();
        let rows: Vec<Tensor<2>> = self
            .offsets
            .windows(2)
            .map(|w| {
                if w[1] > w[0] {
                    self.feat.clone().narrow(0, w[0], w[1] - w[0]).mean_dim(0)
                } else {
                    Tensor::zeros([1, c], &device)
                }
            })
            .collect();
        Tensor::cat(rows, 0)
    }

    /// Padded `[B, N_max, C]` with mask `[B, N_max]` (1 real, 0 padding).
    pub fn padded(&self) -> (Tensor<3>, Tensor<2>) {
        let [_, c] = self.feat.dims();
        let device = self.feat.device();
        let n_max = self.offsets.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0).max(1);
        let mut rows = Vec::with_capacity(self.batch());
        let mut mask = Vec::with_capacity(self.batch() * n_max);
        for w in self.offsets.windows(2) {
            let n = w[1] - w[0];
            let mut parts = Vec::new();
            if n > 0 {
                parts.push(self.feat.clone().narrow(0, w[0], n));
            }
            if n < n_max {
                parts.push(Tensor::zeros([n_max - n, c], &device));
            }
            rows.push(Tensor::cat(parts, 0).unsqueeze_dim::<3>(0));
            mask.extend((0..n_max).map(|i| if i < n { 1.0f32 } else { 0.0 }));
        }
        let b = self.batch();
        (Tensor::cat(rows, 0), Tensor::from_data(TensorData::new(mask, [b, n_max]), &device))
    }
}
