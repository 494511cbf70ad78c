//! Descriptors of a whole dataset split, ground or aerial side, batch by batch: the
//! library call behind `magvlaq embed` (and the evaluation that follows it).

use burn::tensor::{Device, Tensor};
use magvlaq_data::imageio::{hconcat, RgbImage};
use magvlaq_data::kitti360::FISHEYE_SUBDIR;
use magvlaq_data::lidar::colour::{colour_points, split_fisheye_pair, ColourSource};
use magvlaq_data::lidar::{utonia_input, UtoniaInput, UtoniaInputConfig};
use magvlaq_data::{DatasetKind, Modalities, SplitView};
use magvlaq_geo::UtmZone;
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::magvlaq::MagVlaq;
use crate::preprocess::Preprocess;

/// Which branch embeds the split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Ground,
    Aerial,
}

/// A sensor dropped at test time (the paper's "camera fail" / "LiDAR fail").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Drop {
    Camera,
    Lidar,
}

/// How a split is embedded.
#[derive(Debug, Clone, PartialEq)]
pub struct EmbedOptions {
    pub batch: usize,
    pub drop: Option<Drop>,
    pub lidar: UtoniaInputConfig,
    /// Colour the points from the ground camera when calibration allows it.
    pub colour_points: bool,
}

impl Default for EmbedOptions {
    fn default() -> Self {
        Self { batch: 8, drop: None, lidar: UtoniaInputConfig::default(), colour_points: true }
    }
}

/// Descriptors `[N][D]` with the ids and positions of their rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Embeddings {
    /// Row-major `[N, D]`.
    pub data: Vec<f32>,
    pub dim: usize,
    pub ids: Vec<String>,
    pub utm: Vec<[f64; 2]>,
    pub zones: Vec<UtmZone>,
}

fn to_rows(t: Tensor<2>) -> Result<Vec<f32>> {
    t.into_data().try_to_vec::<f32>().map_err(|e| ModelError::Config(format!("tensor readback: {e:?}")))
}

fn data_err(e: magvlaq_data::DataError) -> ModelError {
    ModelError::Config(e.to_string())
}

/// One ground sample's inputs: the (concatenated) image and the Utonia cloud.
fn ground_inputs(view: &SplitView, i: usize, opts: &EmbedOptions) -> Result<(Option<RgbImage>, Option<UtoniaInput>)> {
    let modalities = Modalities { camera: opts.drop != Some(Drop::Camera), lidar: opts.drop != Some(Drop::Lidar) };
    // The camera is also read when only the LiDAR is used, to colour the points.
    let want_colour = opts.colour_points && modalities.lidar && view.calib.is_some();
    let obs = view
        .load_query(i, Modalities { camera: modalities.camera || want_colour, lidar: modalities.lidar })
        .map_err(data_err)?;
    let image = if obs.images.is_empty() {
        None
    } else {
        Some(if obs.images.len() == 1 { obs.images[0].clone() } else { hconcat(&obs.images) })
    };
    let cloud = match &obs.points {
        None => None,
        Some(p) => {
            let colours = match (&view.calib, &image) {
                (Some(calib), Some(img)) if want_colour && view.kind == DatasetKind::Kitti360Ag => {
                    let fisheye =
                        view.queries[i].images.first().is_some_and(|p| p.to_string_lossy().contains(FISHEYE_SUBDIR));
                    let c = if fisheye {
                        let (left, right) = split_fisheye_pair(img);
                        colour_points(&p.xyz, ColourSource::FisheyePair { left: &left, right: &right }, calib)
                    } else {
                        colour_points(&p.xyz, ColourSource::Perspective(img), calib)
                    };
                    Some(c.map_err(data_err)?)
                }
                _ => None,
            };
            Some(utonia_input(&p.xyz, colours.as_deref(), &opts.lidar).map_err(data_err)?)
        }
    };
    Ok((if modalities.camera { image } else { None }, cloud))
}

/// Embeds every query (ground) or tile (aerial) of `view`. `progress(done, total)` is
/// called after each batch.
pub fn embed_split(
    model: &MagVlaq,
    cfg: &ModelConfig,
    view: &SplitView,
    side: Side,
    opts: &EmbedOptions,
    device: &Device,
    progress: &dyn Fn(usize, usize),
) -> Result<Embeddings> {
    if opts.batch == 0 {
        return Err(ModelError::Config("batch must be >= 1".into()));
    }
    let (n, pre) = match side {
        Side::Ground => (view.queries.len(), Preprocess::square(cfg.image.input_size)),
        Side::Aerial => (view.tiles.len(), Preprocess::square(cfg.aerial.input_size)),
    };
    if side == Side::Aerial && view.maps.types().len() != cfg.head.map_types {
        return Err(ModelError::Config(format!(
            "the model fuses {} map types, the split was opened with {} ({:?})",
            cfg.head.map_types,
            view.maps.types().len(),
            view.maps
        )));
    }
    let mut out = Embeddings {
        data: Vec::new(),
        dim: cfg.head.descriptor_dim,
        ids: Vec::new(),
        utm: Vec::new(),
        zones: Vec::new(),
    };
    let mut start = 0;
    while start < n {
        let end = (start + opts.batch).min(n);
        let desc = match side {
            Side::Ground => {
                let mut images = Vec::new();
                let mut clouds = Vec::new();
                for i in start..end {
                    let (img, cloud) = ground_inputs(view, i, opts)?;
                    images.extend(img);
                    clouds.extend(cloud);
                }
                let images = if images.is_empty() { None } else { Some(pre.batch(&images, device)?) };
                let clouds = if clouds.is_empty() { None } else { Some(clouds) };
                model.ground(images, clouds.as_deref(), device)?.descriptor
            }
            Side::Aerial => {
                let types = view.maps.types().len();
                let mut per_type: Vec<Vec<RgbImage>> = vec![Vec::new(); types];
                for i in start..end {
                    let tile = view.load_tile(i).map_err(data_err)?;
                    for (k, (_, img)) in tile.images.into_iter().enumerate() {
                        per_type[k].push(img);
                    }
                }
                let tensors: Vec<Tensor<4>> =
                    per_type.iter().map(|imgs| pre.batch(imgs, device)).collect::<Result<_>>()?;
                model.aerial(&tensors)?
            }
        };
        out.data.extend(to_rows(desc)?);
        for i in start..end {
            match side {
                Side::Ground => {
                    let q = &view.queries[i];
                    out.ids.push(format!("{}/{}", q.sequence, q.frame));
                    out.utm.push(q.utm);
                    out.zones.push(q.zone);
                }
                Side::Aerial => {
                    let t = &view.tiles[i];
                    out.ids.push(format!("{}/{}", t.sequence, t.name));
                    out.utm.push(t.utm);
                    out.zones.push(t.zone);
                }
            }
        }
        progress(end, n);
        start = end;
    }
    Ok(out)
}
