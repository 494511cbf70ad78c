//! Descriptors of a whole dataset split, ground or aerial side, batch by batch: the
//! library call behind `magvlaq embed` (and the evaluation that follows it).

use burn::tensor::{Device, Tensor};
use magvlaq_data::calib::Kitti360Calib;
use magvlaq_data::imageio::{hconcat, RgbImage};
use magvlaq_data::kitti360::FISHEYE_SUBDIR;
use magvlaq_data::lidar::colour::{colour_points, split_fisheye_pair, ColourSource};
use magvlaq_data::lidar::{utonia_input, UtoniaInput, UtoniaInputConfig};
use magvlaq_data::{DatasetKind, Modalities, SplitView};
use magvlaq_geo::UtmZone;
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::magvlaq::{BranchCaches, MagVlaq};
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
    /// Sampling and channels; the voxel size is always the model's (`lidar.voxel_m`).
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

/// One ground sample as read from disk, before the LiDAR preprocessing: the
/// (concatenated) camera image and the scan with its per-point colours.
#[derive(Debug, Clone)]
pub struct GroundRaw {
    /// None when the camera is dropped.
    pub image: Option<RgbImage>,
    /// `[N][3]` velodyne-frame points; None when the LiDAR is dropped.
    pub xyz: Option<Vec<[f32; 3]>>,
    /// `[N][3]` colours in [0, 1] from the camera, when calibration allows it.
    pub colours: Option<Vec<[f32; 3]>>,
}

/// Reads query `i` of `view` without the `drop`ped sensor; points are coloured from the
/// ground camera (perspective or fisheye pair) when `colour`, the camera and the
/// calibration allow.
pub fn load_ground_raw(view: &SplitView, i: usize, drop: Option<Drop>, colour: bool) -> Result<GroundRaw> {
    let modalities = Modalities { camera: drop != Some(Drop::Camera), lidar: drop != Some(Drop::Lidar) };
    // A failed camera gives no point colours either (the RGB channels are zeros).
    let want_colour = colour && modalities.lidar && modalities.camera && view.calib.is_some();
    let obs = view.load_query(i, modalities).map_err(data_err)?;
    let image = if obs.images.is_empty() {
        None
    } else {
        Some(if obs.images.len() == 1 { obs.images[0].clone() } else { hconcat(&obs.images) })
    };
    let colours = match (&view.calib, &image, &obs.points) {
        (Some(calib), Some(img), Some(p)) if want_colour && view.kind == DatasetKind::Kitti360Ag => {
            let fisheye = view.queries[i].images.first().is_some_and(|p| p.to_string_lossy().contains(FISHEYE_SUBDIR));
            Some(colour_from_camera(&p.xyz, img, calib, fisheye)?)
        }
        _ => None,
    };
    Ok(GroundRaw { image, xyz: obs.points.map(|p| p.xyz), colours })
}

/// Per-point colours `[N][3]` from the ground camera image: the perspective camera 00,
/// or the side-by-side fisheye pair 02 | 03 when `fisheye`.
pub fn colour_from_camera(
    xyz: &[[f32; 3]],
    image: &RgbImage,
    calib: &Kitti360Calib,
    fisheye: bool,
) -> Result<Vec<[f32; 3]>> {
    let c = if fisheye {
        let (left, right) = split_fisheye_pair(image);
        colour_points(xyz, ColourSource::FisheyePair { left: &left, right: &right }, calib)
    } else {
        colour_points(xyz, ColourSource::Perspective(image), calib)
    };
    c.map_err(data_err)
}

/// The Utonia input of a raw sample (None without LiDAR).
pub fn cloud_of(raw: &GroundRaw, cfg: &UtoniaInputConfig) -> Result<Option<UtoniaInput>> {
    raw.xyz.as_ref().map(|xyz| utonia_input(xyz, raw.colours.as_deref(), cfg).map_err(data_err)).transpose()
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
    let n = match side {
        Side::Ground => view.queries.len(),
        Side::Aerial => view.tiles.len(),
    };
    let rows: Vec<usize> = (0..n).collect();
    embed_rows(model, cfg, view, side, &rows, opts, None, device, progress)
}

/// Embeds the given query (ground) or tile (aerial) rows of `view`, in that order, the
/// frozen DINOv2 blocks served from `caches` when given.
#[allow(clippy::too_many_arguments)]
pub fn embed_rows(
    model: &MagVlaq,
    cfg: &ModelConfig,
    view: &SplitView,
    side: Side,
    rows: &[usize],
    opts: &EmbedOptions,
    mut caches: Option<&mut BranchCaches>,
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
    if let Some(&bad) = rows.iter().find(|&&r| r >= n) {
        return Err(ModelError::Config(format!("row {bad} out of range: the split has {n}")));
    }
    if side == Side::Aerial && view.maps.types().len() != cfg.head.map_types {
        return Err(ModelError::Config(format!(
            "the model fuses {} map types, the split was opened with {} ({:?})",
            cfg.head.map_types,
            view.maps.types().len(),
            view.maps
        )));
    }
    let mut out = Embeddings {
        data: Vec::with_capacity(rows.len() * cfg.head.descriptor_dim),
        dim: cfg.head.descriptor_dim,
        ids: Vec::new(),
        utm: Vec::new(),
        zones: Vec::new(),
    };
    let lidar_cfg = cfg.lidar.input_config(opts.lidar);
    for (chunk_no, chunk) in rows.chunks(opts.batch).enumerate() {
        let desc = match side {
            Side::Ground => {
                let mut images = Vec::new();
                let mut clouds = Vec::new();
                for &i in chunk {
                    let raw = load_ground_raw(view, i, opts.drop, opts.colour_points)?;
                    clouds.extend(cloud_of(&raw, &lidar_cfg)?);
                    images.extend(raw.image);
                }
                let images = if images.is_empty() { None } else { Some(pre.batch(&images, device)?) };
                let clouds = if clouds.is_empty() { None } else { Some(clouds) };
                model.ground_forward(images, clouds.as_deref(), caches.as_deref_mut(), false, device)?.output.descriptor
            }
            Side::Aerial => {
                let tensors = tile_batch(view, chunk, &pre, device)?;
                model.aerial_cached(&tensors, caches.as_deref_mut().map(|c| &mut c.aerial))?
            }
        };
        out.data.extend(to_rows(desc)?);
        for &i in chunk {
            let (id, utm, zone) = match side {
                Side::Ground => {
                    let q = &view.queries[i];
                    (format!("{}/{}", q.sequence, q.frame), q.utm, q.zone)
                }
                Side::Aerial => {
                    let t = &view.tiles[i];
                    (format!("{}/{}", t.sequence, t.name), t.utm, t.zone)
                }
            };
            out.ids.push(id);
            out.utm.push(utm);
            out.zones.push(zone);
        }
        progress(((chunk_no + 1) * opts.batch).min(rows.len()), rows.len());
    }
    Ok(out)
}

/// Tiles `rows` of `view` as one `[B, 3, H, W]` tensor per map type.
pub fn tile_batch(view: &SplitView, rows: &[usize], pre: &Preprocess, device: &Device) -> Result<Vec<Tensor<4>>> {
    let types = view.maps.types().len();
    let mut per_type: Vec<Vec<RgbImage>> = vec![Vec::new(); types];
    for &i in rows {
        let tile = view.load_tile(i).map_err(data_err)?;
        for (k, (_, img)) in tile.images.into_iter().enumerate() {
            per_type[k].push(img);
        }
    }
    per_type.iter().map(|imgs| pre.batch(imgs, device)).collect()
}
