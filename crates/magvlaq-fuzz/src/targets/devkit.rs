//! nuScenes devkit tables: one table of a small nuScenes-AG tree replaced by the input,
//! then the split reader (joins of tokens, poses, the location origins).

use std::path::PathBuf;

use magvlaq_data::fixtures::{write_nuscenes, NuscenesFixture};
use magvlaq_data::nuscenes::TRAINVAL_VERSION;
use magvlaq_data::{DatasetConfig, DatasetKind, Split, SplitView};

use super::{outcome, select, setup, with_selector};
use crate::{FuzzError, Outcome, Target};

/// The tables the reader joins.
const TABLES: [&str; 7] = ["sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "scene", "log"];

pub struct Devkit {
    root: tempfile::TempDir,
    tables: Vec<(PathBuf, Vec<u8>)>,
}

impl Devkit {
    pub fn new() -> Result<Self, FuzzError> {
        let err = setup("devkit");
        let root = super::scratch_dir().map_err(|e| err(e.to_string()))?;
        // Small: one location, a few samples, so that each input reads fast.
        let spec = NuscenesFixture {
            locations: vec!["boston-seaport".into()],
            samples: 6,
            tiles: 4,
            points_per_sample: 4,
            ..NuscenesFixture::default()
        };
        write_nuscenes(root.path(), &spec).map_err(|e| err(e.to_string()))?;
        let dir = root.path().join(TRAINVAL_VERSION);
        let tables = TABLES
            .iter()
            .map(|t| {
                let p = dir.join(format!("{t}.json"));
                std::fs::read(&p).map(|b| (p, b)).map_err(|e| err(format!("{t}: {e}")))
            })
            .collect::<Result<_, _>>()?;
        Ok(Self { root, tables })
    }
}

impl Target for Devkit {
    fn name(&self) -> &'static str {
        "devkit"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        self.tables.iter().enumerate().map(|(i, (_, b))| with_selector(i, b)).collect()
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let (sel, rest) = select(input, self.tables.len());
        let (path, original) = &self.tables[sel];
        std::fs::write(path, rest).map_err(|e| format!("writing {}: {e}", path.display()))?;
        let view = SplitView::open_allow_empty(
            DatasetKind::NuscenesAg,
            self.root.path(),
            Split::Train,
            &DatasetConfig::default(),
        );
        std::fs::write(path, original).map_err(|e| format!("restoring {}: {e}", path.display()))?;
        Ok(outcome(view))
    }
}
