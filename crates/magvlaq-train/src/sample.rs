//! A seeded sample of training queries and tiles, read as the run's encoders take them:
//! what the k-means query start ([`crate::query_init`]) and the input statistics
//! ([`crate::input_stats`]) run the encoders on before the first step.

use burn::tensor::{Device, Tensor};
use magvlaq_data::lidar::colour::PointColours;
use magvlaq_data::lidar::UtoniaInputConfig;
use magvlaq_data::SplitView;
use magvlaq_model::embed::{tile_batch, SensorDrop};
use magvlaq_model::lidar_cache::Scan;
use magvlaq_model::magvlaq::{BranchCaches, MagVlaq};
use magvlaq_model::preprocess::Preprocess;
use magvlaq_model::scan_source::load_ground_scans;

use crate::config::RunConfig;
use crate::error::{Result, TrainError};
use crate::rng::Rng;

/// A tensor's values, row-major.
pub(crate) fn rows_of<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| TrainError::Invalid(format!("readback: {e:?}")))
}

/// The seeded sample: up to `items` query rows and `items` tile rows of `view`, drawn
/// (queries first) from random stream `stream` of the run's seed.
pub(crate) struct Sample {
    pub queries: Vec<usize>,
    pub tiles: Vec<usize>,
    drop: Option<SensorDrop>,
    ground: Preprocess,
    aerial: Preprocess,
    lidar: UtoniaInputConfig,
    colours: PointColours,
}

impl Sample {
    pub fn draw(cfg: &RunConfig, view: &SplitView, stream: u64, items: usize) -> Self {
        let mut rng = Rng::derive(cfg.train.seed, &[stream]);
        let queries = rng.sample(view.queries.len(), items);
        let tiles = rng.sample(view.tiles.len(), items);
        Self {
            queries,
            tiles,
            drop: cfg.train.sensors.dropped(),
            ground: cfg.model.image.preprocess(),
            aerial: cfg.model.aerial.preprocess(),
            lidar: cfg.model.lidar.input_config(Default::default()),
            colours: cfg.model.lidar.colours,
        }
    }

    /// Query row `q`'s camera image `[1, 3, H, W]` and scan, each `None` where the run
    /// trains without that sensor (or the frame has none); with `caches` the scan is
    /// looked up by source first and not read when the cache holds its tokens (see
    /// `magvlaq_model::scan_source::load_ground_scans`).
    pub fn ground_scan(
        &self,
        view: &SplitView,
        q: usize,
        model: &MagVlaq,
        caches: Option<&mut BranchCaches>,
        device: &Device,
    ) -> Result<(Option<Tensor<4>>, Option<Scan>)> {
        let lookup = match caches {
            Some(c) => c.lidar.prepare(&model.lidar).then_some(&c.lidar),
            None => None,
        };
        let (images, mut scans) = load_ground_scans(
            view,
            &[q],
            self.drop,
            Some(self.colours),
            &self.lidar,
            lookup.map(|c| (c, &model.lidar)),
        )?;
        let img = images.first().map(|i| self.ground.image(i, device)).transpose()?;
        Ok((img, scans.pop()))
    }

    /// Tile row `t`, one `[1, 3, H, W]` tensor per map type.
    pub fn tile(&self, view: &SplitView, t: usize, device: &Device) -> Result<Vec<Tensor<4>>> {
        Ok(tile_batch(view, &[t], &self.aerial, device)?)
    }
}
