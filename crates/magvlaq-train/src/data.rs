//! Which dataset a run trains on, and its three splits opened once.

use std::path::PathBuf;

use magvlaq_data::kitti360::KittiOptions;
use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Split, SplitConfig, SplitView};
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// The dataset of a run (saved in the run directory so `eval` and `--resume` reopen it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSpec {
    pub kind: DatasetKind,
    pub root: PathBuf,
    pub maps: MapSelection,
    /// How sequences split into train / val / test (default: the reference's 85/15 cut,
    /// every 4th training query, 10% validation).
    #[serde(default)]
    pub split: SplitConfig,
    /// KITTI360-AG sequences to read; empty: the paper's seven among those found (the
    /// official code's; see `KittiOptions`).
    #[serde(default)]
    pub sequences: Vec<String>,
    /// With `sequences` empty: every KITTI360-AG sequence found.
    #[serde(default)]
    pub all_sequences: bool,
}

impl DataSpec {
    /// A dataset with the reference split.
    pub fn new(kind: DatasetKind, root: impl Into<PathBuf>, maps: MapSelection) -> Self {
        Self {
            kind,
            root: root.into(),
            maps,
            split: SplitConfig::default(),
            sequences: Vec::new(),
            all_sequences: false,
        }
    }

    pub fn dataset_config(&self) -> DatasetConfig {
        self.dataset_config_with_maps(self.maps)
    }

    fn dataset_config_with_maps(&self, maps: MapSelection) -> DatasetConfig {
        let kitti =
            KittiOptions { sequences: self.sequences.clone(), all_sequences: self.all_sequences, ..Default::default() };
        DatasetConfig { maps, split: self.split, kitti, ..DatasetConfig::default() }
    }

    /// Opens one split with these maps.
    pub fn open(&self, split: Split) -> Result<SplitView> {
        self.open_with_maps(split, self.maps)
    }

    /// Opens one split with other maps (evaluation against road maps, say).
    pub fn open_with_maps(&self, split: Split, maps: MapSelection) -> Result<SplitView> {
        Ok(say_skipped(SplitView::open(self.kind, &self.root, split, &self.dataset_config_with_maps(maps))?))
    }
}

/// Roots whose left-out sequences were already named in this process.
static WARNED_ROOTS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Warns once per root (per process) that `view` leaves sequences of its root out;
/// true when it warned now. Every command that opens a dataset calls it, so the choice
/// of the paper's seven KITTI360-AG sequences is never silent.
pub fn warn_skipped(view: &SplitView) -> bool {
    if view.skipped_sequences.is_empty() {
        return false;
    }
    // A poisoned lock only means another thread panicked while warning: warn again.
    let first = match WARNED_ROOTS.lock() {
        Ok(roots) if roots.contains(&view.root) => false,
        Ok(mut roots) => {
            roots.push(view.root.clone());
            true
        }
        Err(_) => true,
    };
    if first {
        tracing::warn!(
            "{}: not reading {} (not among the paper's KITTI360-AG sequences; name them with --sequences or pass \
             --all-sequences)",
            view.root.display(),
            view.skipped_sequences.join(", ")
        );
    }
    first
}

fn say_skipped(view: SplitView) -> SplitView {
    warn_skipped(&view);
    view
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
        let val = say_skipped(SplitView::open_allow_empty(spec.kind, &spec.root, Split::Val, &spec.dataset_config())?);
        let val = (!val.queries.is_empty() && !val.tiles.is_empty()).then_some(val);
        Ok(Self { train, val })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_out_sequences_are_named_once_per_root() {
        let view = |root: &str, skipped: &[&str]| SplitView {
            kind: DatasetKind::Kitti360Ag,
            root: PathBuf::from(root),
            split: Split::Test,
            maps: MapSelection::Satellite,
            queries: Vec::new(),
            tiles: Vec::new(),
            calib: None,
            skipped_sequences: skipped.iter().map(|s| s.to_string()).collect(),
        };
        assert!(!warn_skipped(&view("/warn-test/a", &[])), "nothing left out: no warning");
        assert!(warn_skipped(&view("/warn-test/a", &["2013_05_28_drive_0002_sync"])));
        assert!(!warn_skipped(&view("/warn-test/a", &["2013_05_28_drive_0002_sync"])), "the same root again");
        assert!(warn_skipped(&view("/warn-test/b", &["2013_05_28_drive_0002_sync"])), "another root");
    }

    #[test]
    fn a_spec_without_a_split_reads_as_the_reference_split() {
        // data.json of runs made before the split was recorded.
        let old = r#"{"kind": "kitti360-ag", "root": "/w", "maps": "satellite"}"#;
        let spec: DataSpec = serde_json::from_str(old).expect("old spec");
        assert_eq!(spec.split, SplitConfig::default());
        let new = DataSpec { split: SplitConfig { train_downsample: 1, ..SplitConfig::default() }, ..spec };
        let back: DataSpec = serde_json::from_str(&serde_json::to_string(&new).expect("json")).expect("parse");
        assert_eq!(back, new);
        assert_eq!(back.dataset_config().split.train_downsample, 1);
    }
}
