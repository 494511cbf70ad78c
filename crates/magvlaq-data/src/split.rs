//! Splits: the reference's per-sequence 85/15 train/test cut with every 4th training
//! sample kept, plus a validation part carved from the end of each training part.

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::types::Split;

/// Fraction of each sequence's sorted frames (and tiles) that is training (REFERENCE 6).
pub const DEFAULT_TRAIN_RATIO: f64 = 0.85;
/// The training part keeps every n-th query and tile.
pub const DEFAULT_TRAIN_DOWNSAMPLE: usize = 4;
/// Fraction of each training part, from its end, that becomes the validation split.
pub const DEFAULT_VAL_FRACTION: f64 = 0.10;

/// How a sorted list of frames or tiles is split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitConfig {
    pub train_ratio: f64,
    pub train_downsample: usize,
    pub val_fraction: f64,
    /// Validation keeps every n-th item (1: all, like the test split).
    pub val_downsample: usize,
}

impl Default for SplitConfig {
    fn default() -> Self {
        Self {
            train_ratio: DEFAULT_TRAIN_RATIO,
            train_downsample: DEFAULT_TRAIN_DOWNSAMPLE,
            val_fraction: DEFAULT_VAL_FRACTION,
            val_downsample: 1,
        }
    }
}

impl SplitConfig {
    /// Checks the values are usable.
    pub fn validate(&self) -> Result<()> {
        if !(self.train_ratio > 0.0 && self.train_ratio <= 1.0) {
            return Err(DataError::BadConfig(format!("train_ratio {} must be in (0, 1]", self.train_ratio)));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(DataError::BadConfig(format!("val_fraction {} must be in [0, 1)", self.val_fraction)));
        }
        if self.train_downsample == 0 || self.val_downsample == 0 {
            return Err(DataError::BadConfig("downsample factors must be >= 1".into()));
        }
        Ok(())
    }

    /// Boundaries `(val_start, train_end)` of a list of `n` sorted items: train is
    /// `[0, val_start)`, val `[val_start, train_end)`, test `[train_end, n)`. The train
    /// end is `int(n * train_ratio)` as in the reference.
    pub fn bounds(&self, n: usize) -> (usize, usize) {
        let train_end = ((n as f64) * self.train_ratio).floor() as usize;
        let n_val = ((train_end as f64) * self.val_fraction).floor() as usize;
        (train_end - n_val, train_end)
    }

    /// Indices of the items of `split` among `n` sorted items of one sequence.
    pub fn indices(&self, n: usize, split: Split) -> Vec<usize> {
        let (val_start, train_end) = self.bounds(n);
        match split {
            Split::Train => (0..val_start).step_by(self.train_downsample).collect(),
            Split::Val => (val_start..train_end).step_by(self.val_downsample).collect(),
            Split::Test => (train_end..n).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_cut_without_validation() {
        let c = SplitConfig { val_fraction: 0.0, ..Default::default() };
        // int(100 * 0.85) = 85: train 0..85 every 4th, test 85..100.
        assert_eq!(c.indices(100, Split::Train), (0..85).step_by(4).collect::<Vec<_>>());
        assert_eq!(c.indices(100, Split::Test), (85..100).collect::<Vec<_>>());
        assert!(c.indices(100, Split::Val).is_empty());
    }

    #[test]
    fn validation_is_carved_from_the_end_of_train() {
        let c = SplitConfig::default();
        // train part 0..85, val = last int(85 * 0.1) = 8 -> 77..85.
        assert_eq!(c.bounds(100), (77, 85));
        assert_eq!(c.indices(100, Split::Val), (77..85).collect::<Vec<_>>());
        assert_eq!(*c.indices(100, Split::Train).last().unwrap(), 76);
        // The three splits never overlap and the test split is untouched.
        let mut all: Vec<usize> = Split::ALL.iter().flat_map(|s| c.indices(100, *s)).collect();
        let n = all.len();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), n);
    }

    #[test]
    fn bad_configs_are_rejected() {
        assert!(SplitConfig { train_ratio: 0.0, ..Default::default() }.validate().is_err());
        assert!(SplitConfig { val_fraction: 1.0, ..Default::default() }.validate().is_err());
        assert!(SplitConfig { train_downsample: 0, ..Default::default() }.validate().is_err());
        assert!(SplitConfig::default().validate().is_ok());
    }
}
