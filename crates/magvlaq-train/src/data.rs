//! Which dataset a run trains on, and its three splits opened once.

use std::path::PathBuf;

use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Split, SplitView};
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// The dataset of a run (saved in the run directory so `eval` and `--resume` reopen it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSpec {
    pub kind: DatasetKind,
    pub root: PathBuf,
    pub maps: MapSelection,
}

impl DataSpec {
    pub fn dataset_config(&self) -> DatasetConfig {
        DatasetConfig { maps: self.maps, ..DatasetConfig::default() }
    }

    /// Opens one split with these maps.
    pub fn open(&self, split: Split) -> Result<SplitView> {
        Ok(SplitView::open(self.kind, &self.root, split, &self.dataset_config())?)
    }

    /// Opens one split with other maps (evaluation against road maps, say).
    pub fn open_with_maps(&self, split: Split, maps: MapSelection) -> Result<SplitView> {
        let cfg = DatasetConfig { maps, ..DatasetConfig::default() };
        Ok(SplitView::open(self.kind, &self.root, split, &cfg)?)
    }
}

/// Training and validation splits (the test split is opened once, at the end).
#[derive(Debug, Clone)]
pub struct TrainData {
    pub train: SplitView,
    /// None when the validation split is empty (then the last epoch is kept).
    pub val: Option<SplitView>,
}

impl TrainData {
    pub fn open(spec: &DataSpec) -> Result<Self> {
        let train = spec.open(Split::Train)?;
        let val = SplitView::open_allow_empty(spec.kind, &spec.root, Split::Val, &spec.dataset_config())?;
        let val = (!val.queries.is_empty() && !val.tiles.is_empty()).then_some(val);
        Ok(Self { train, val })
    }
}
