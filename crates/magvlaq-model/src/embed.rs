//! Descriptors of a whole dataset split, ground or aerial side, batch by batch: the
//! library call behind `magvlaq embed` (and the evaluation that follows it).

use std::path::Path;

use burn::tensor::{Device, Tensor};
use magvlaq_data::calib::Kitti360Calib;
use magvlaq_data::imageio::{hconcat, read_rgb, RgbImage};
use magvlaq_data::kitti360::FISHEYE_SUBDIR;
use magvlaq_data::lidar::colour::{
    colour_points, colour_points_pinhole, split_fisheye_pair, ColourSource, PointColours,
};
use magvlaq_data::lidar::{utonia_input, UtoniaInput, UtoniaInputConfig};
use magvlaq_data::{DatasetKind, Modalities, SplitView};
use magvlaq_geo::UtmZone;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::lidar_cache::Scan;
use crate::magvlaq::{BranchCaches, MagVlaq};
use crate::preprocess::Preprocess;
use crate::scan_source::{file_identity, load_ground_scans};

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
pub enum SensorDrop {
    Camera,
    Lidar,
}

/// How a split is embedded.
#[derive(Debug, Clone, PartialEq)]
pub struct EmbedOptions {
    pub batch: usize,
    pub drop: Option<SensorDrop>,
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
    t.into_data().try_to_vec::<f32>().map_err(ModelError::readback)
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
    /// Vehicle heading (rad, east = 0, counter-clockwise) when the pose gives one (KITTI
    /// oxts), or why not.
    pub heading: std::result::Result<f64, String>,
}

/// Reads query `i` of `view` without the `drop`ped sensor; with `colour` the points are
/// coloured from that camera (the ground camera: perspective or fisheye pair; or the
/// fisheye pair whatever the ground camera) when the camera and the calibration allow.
pub fn load_ground_raw(
    view: &SplitView,
    i: usize,
    drop: Option<SensorDrop>,
    colour: Option<PointColours>,
) -> Result<GroundRaw> {
    let modalities = Modalities { camera: drop != Some(SensorDrop::Camera), lidar: drop != Some(SensorDrop::Lidar) };
    // A failed camera gives no point colours either (the RGB channels are zeros).
    let colour = colour.filter(|c| *c != PointColours::Uncoloured && modalities.lidar && modalities.camera);
    let obs = view.load_query(i, modalities).map_err(ModelError::Data)?;
    let q = &view.queries[i];
    let colours = match (view.kind, &obs.points, colour) {
        (_, None, _) | (_, _, None) => None,
        (DatasetKind::Kitti360Ag, Some(p), Some(source)) => match (&view.calib, obs.images.first()) {
            (Some(calib), Some(img)) => Some(colour_kitti(view, q, &p.xyz, img, calib, source)?),
            _ => None,
        },
        (DatasetKind::NuscenesAg, Some(p), Some(source)) => {
            Some(colour_nuscenes(view, q, &p.xyz, &obs.images, source)?)
        }
    };
    let image = ground_image(&obs.images);
    let heading = heading_of(view, i);
    Ok(GroundRaw { image, xyz: obs.points.map(|p| p.xyz), colours, heading })
}

/// KITTI360-AG colours: from the ground camera (perspective 00, or the fisheye pair when
/// that is the ground camera) or the fisheye pair whatever the ground camera.
fn colour_kitti(
    view: &SplitView,
    q: &magvlaq_data::QueryRecord,
    xyz: &[[f32; 3]],
    img: &RgbImage,
    calib: &Kitti360Calib,
    source: PointColours,
) -> Result<Vec<[f32; 3]>> {
    let ground_is_fisheye = q.images.first().is_some_and(|p| p.to_string_lossy().contains(FISHEYE_SUBDIR));
    match source {
        PointColours::GroundCamera | PointColours::Uncoloured => colour_from_camera(xyz, img, calib, ground_is_fisheye),
        PointColours::FisheyePair if ground_is_fisheye => colour_from_camera(xyz, img, calib, true),
        PointColours::FisheyePair => {
            let path = q.fisheye_pair.as_ref().ok_or_else(|| {
                ModelError::MissingData(format!(
                    "lidar.colours = \"fisheye_pair\": frame {} of {} has no fisheye pair image \
                     (data_2d_cat0203 missing under {})",
                    q.frame,
                    q.sequence,
                    view.root.display()
                ))
            })?;
            let pair = magvlaq_data::imageio::read_rgb(path).map_err(ModelError::Data)?;
            colour_from_camera(xyz, &pair, calib, true)
        }
    }
}

/// nuScenes-AG colours: the mean over the sample's cameras that see each point (the
/// official loader's); a camera without calibration is refused, naming it.
fn colour_nuscenes(
    view: &SplitView,
    q: &magvlaq_data::QueryRecord,
    xyz: &[[f32; 3]],
    images: &[RgbImage],
    source: PointColours,
) -> Result<Vec<[f32; 3]>> {
    if source == PointColours::FisheyePair {
        return Err(ModelError::Unsupported(
            "lidar.colours = \"fisheye_pair\" is KITTI360-AG's fisheye pair; nuScenes-AG points are coloured \
             from its cameras (`ground_camera`) or not at all (`none`)"
                .into(),
        ));
    }
    if images.len() != q.camera_views.len() {
        return Err(ModelError::MissingData(format!(
            "sample {} of {}: {} camera images but {} camera calibrations",
            q.frame,
            view.root.display(),
            images.len(),
            q.camera_views.len()
        )));
    }
    let views = images
        .iter()
        .zip(&q.camera_views)
        .zip(magvlaq_data::nuscenes::CAMERAS)
        .map(|((img, v), cam)| {
            v.as_ref().map(|v| (img, v)).ok_or_else(|| {
                ModelError::MissingData(format!(
                    "sample {} of {}: {cam} has no complete calibration (calibrated_sensor rotation, \
                     translation and camera_intrinsic; ego_pose rotation), so its points cannot be \
                     coloured; set lidar.colours = \"none\" to leave them uncoloured",
                    q.frame,
                    view.root.display()
                ))
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(colour_points_pinhole(xyz, &views))
}

/// The camera image of a query: its one image, the side-by-side concatenation of
/// several (nuScenes' six, in order), or None without any (camera dropped).
pub(crate) fn ground_image(images: &[RgbImage]) -> Option<RgbImage> {
    match images {
        [] => None,
        [one] => Some(one.clone()),
        many => Some(hconcat(many)),
    }
}

/// The heading of query `i` from its KITTI oxts pose, or why there is none.
pub(crate) fn heading_of(view: &SplitView, i: usize) -> std::result::Result<f64, String> {
    let q = &view.queries[i];
    if view.kind != DatasetKind::Kitti360Ag {
        return Err(format!("headings are read from KITTI oxts poses only, not {}", view.kind));
    }
    let pose = magvlaq_data::oxts::read_oxts(&q.pose_source).map_err(|e| e.to_string())?;
    pose.yaw.ok_or_else(|| format!("{}: the oxts line has no yaw field", q.pose_source.display()))
}

/// `xyz` rotated about z by `yaw`: sensor x forward / y left -> x east / y north.
pub fn rotate_north_up(xyz: &[[f32; 3]], yaw: f64) -> Vec<[f32; 3]> {
    let (s, c) = yaw.sin_cos();
    let (s, c) = (s as f32, c as f32);
    xyz.iter().map(|&[x, y, z]| [c * x - s * y, s * x + c * y, z]).collect()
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
    c.map_err(ModelError::Data)
}

/// The Utonia input of a raw sample (None without LiDAR).
/// With `cfg.north_up` the scan is first rotated by the sample's heading.
pub fn cloud_of(raw: &GroundRaw, cfg: &UtoniaInputConfig) -> Result<Option<UtoniaInput>> {
    let heading = raw.heading.as_ref().map(|h| *h).map_err(String::as_str);
    raw.xyz.as_ref().map(|xyz| scan_input(xyz, raw.colours.as_deref(), heading, cfg)).transpose()
}

/// The Utonia input of one scan `[N][3]` (sensor frame) with optional colours; with
/// `cfg.north_up` it is first rotated by `heading` (or refused, saying why there is none).
pub fn scan_input(
    xyz: &[[f32; 3]],
    colours: Option<&[[f32; 3]]>,
    heading: std::result::Result<f64, &str>,
    cfg: &UtoniaInputConfig,
) -> Result<UtoniaInput> {
    let cloud = if cfg.north_up {
        let yaw = heading.map_err(|why| {
            ModelError::MissingData(format!("lidar.north_up needs each scan's heading, and this one has none: {why}"))
        })?;
        utonia_input(&rotate_north_up(xyz, yaw), colours, cfg)
    } else {
        utonia_input(xyz, colours, cfg)
    };
    cloud.map_err(ModelError::Data)
}

/// The camera images and Utonia inputs of queries `rows` of `view`, in row order, read
/// and preprocessed in parallel (decoding, colouring and normals are per sample).
pub fn load_ground_batch(
    view: &SplitView,
    rows: &[usize],
    drop: Option<SensorDrop>,
    colour: Option<PointColours>,
    lidar: &UtoniaInputConfig,
) -> Result<(Vec<RgbImage>, Vec<UtoniaInput>)> {
    // Without a cache every scan is read.
    let (images, scans) = load_ground_scans(view, rows, drop, colour, lidar, None)?;
    let clouds = scans
        .into_iter()
        .map(|s| match s {
            Scan::Loaded { cloud, .. } => Ok(cloud),
            Scan::Cached(_) => Err(ModelError::Cache("a scan was served by a cache that was not given".into())),
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((images, clouds))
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
        return Err(ModelError::Input("batch must be >= 1".into()));
    }
    cfg.check_cameras(view.kind)?;
    let (n, pre) = match side {
        Side::Ground => (view.queries.len(), cfg.image.preprocess()),
        Side::Aerial => (view.tiles.len(), cfg.aerial.preprocess()),
    };
    if let Some(&bad) = rows.iter().find(|&&r| r >= n) {
        return Err(ModelError::Input(format!("row {bad} out of range: the split has {n}")));
    }
    if side == Side::Aerial && view.maps.types().len() != cfg.head.map_types {
        return Err(ModelError::Input(format!(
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
                let colour = opts.colour_points.then_some(cfg.lidar.colours);
                match caches.as_deref_mut() {
                    // Scans whose tokens the cache holds are not read.
                    Some(c) => {
                        let lookup = c.lidar.prepare(&model.lidar).then_some((&c.lidar, &model.lidar));
                        let (images, scans) = load_ground_scans(view, chunk, opts.drop, colour, &lidar_cfg, lookup)?;
                        let images = if images.is_empty() { None } else { Some(pre.batch(&images, device)?) };
                        let refs: Vec<_> = scans.iter().map(Scan::as_ref).collect();
                        let scans = if refs.is_empty() { None } else { Some(refs.as_slice()) };
                        model.ground_forward_scans(images, scans, c, false, device, None)?.output.descriptor
                    }
                    None => {
                        let (images, clouds) = load_ground_batch(view, chunk, opts.drop, colour, &lidar_cfg)?;
                        let images = if images.is_empty() { None } else { Some(pre.batch(&images, device)?) };
                        let clouds = if clouds.is_empty() { None } else { Some(clouds) };
                        model.ground_forward(images, clouds.as_deref(), None, false, device, None)?.output.descriptor
                    }
                }
            }
            Side::Aerial => aerial_rows(model, view, chunk, &pre, caches.as_deref_mut(), device)?,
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

/// The aerial descriptors of tile `rows` of `view` (preprocessed by `pre`), the frozen
/// DINOv2 blocks served from `caches` when given. With caches, each tile is first looked
/// up by its file (path, size, modification time; see
/// [`MagVlaq::aerial_sources`]): a tile whose features the caches hold is not read or
/// resized, and only the others are decoded (the same descriptors either way).
/// rows: B tile rows -> [B, D]
pub fn aerial_rows(
    model: &MagVlaq,
    view: &SplitView,
    rows: &[usize],
    pre: &Preprocess,
    caches: Option<&mut BranchCaches>,
    device: &Device,
) -> Result<Tensor<2>> {
    let Some(caches) = caches else {
        return model.aerial(&tile_batch(view, rows, pre, device)?);
    };
    let types = view.maps.types().len();
    let mut paths: Vec<Vec<&Path>> = vec![Vec::with_capacity(rows.len()); types];
    for &r in rows {
        let tile = view
            .tiles
            .get(r)
            .ok_or_else(|| ModelError::Input(format!("tile {r} out of range ({})", view.tiles.len())))?;
        if tile.images.len() != types {
            return Err(ModelError::Input(format!(
                "tile {} has {} map images, the split selects {types}",
                tile.name,
                tile.images.len()
            )));
        }
        for (k, (_, p)) in tile.images.iter().enumerate() {
            paths[k].push(p.as_path());
        }
    }
    // A file that cannot be stat'ed has no source: it is read, and the read says why.
    let sources: Vec<Vec<Option<String>>> =
        paths.iter().map(|of_type| of_type.iter().map(|p| file_identity(p)).collect()).collect();
    let mut load = |k: usize, missing: &[usize]| -> Result<Tensor<4>> {
        // Decoded in parallel, kept in row order.
        let images =
            missing.par_iter().map(|&j| read_rgb(paths[k][j]).map_err(ModelError::Data)).collect::<Result<Vec<_>>>()?;
        pre.batch(&images, device)
    };
    model.aerial_sources(&sources, &mut load, caches, device)
}

/// Tiles `rows` of `view` as one `[B, 3, H, W]` tensor per map type.
pub fn tile_batch(view: &SplitView, rows: &[usize], pre: &Preprocess, device: &Device) -> Result<Vec<Tensor<4>>> {
    let types = view.maps.types().len();
    let mut per_type: Vec<Vec<RgbImage>> = vec![Vec::new(); types];
    // Decoded in parallel, kept in row order.
    let tiles = rows.par_iter().map(|&i| view.load_tile(i).map_err(ModelError::Data)).collect::<Result<Vec<_>>>()?;
    for tile in tiles {
        for (k, (_, img)) in tile.images.into_iter().enumerate() {
            per_type[k].push(img);
        }
    }
    per_type.iter().map(|imgs| pre.batch(imgs, device)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOL: f32 = 1e-6;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < TOL)
    }

    #[test]
    fn north_up_turns_the_sensor_frame_by_the_heading() {
        let forward_left = [[1.0, 0.0, 0.5], [0.0, 1.0, -0.5]];
        // Heading east (0): the sensor frame is already east / north.
        let east = rotate_north_up(&forward_left, 0.0);
        assert!(close(east[0], [1.0, 0.0, 0.5]) && close(east[1], [0.0, 1.0, -0.5]));
        // Heading north: forward is north, left is west; heights unchanged.
        let north = rotate_north_up(&forward_left, std::f64::consts::FRAC_PI_2);
        assert!(close(north[0], [0.0, 1.0, 0.5]), "{:?}", north[0]);
        assert!(close(north[1], [-1.0, 0.0, -0.5]), "{:?}", north[1]);
    }

    #[test]
    fn north_up_without_a_heading_is_a_clear_error() {
        let raw = GroundRaw {
            image: None,
            xyz: Some(vec![[1.0, 2.0, 0.0]; 4]),
            colours: None,
            heading: Err("headings are read from KITTI oxts poses only, not nuscenes-ag".into()),
        };
        let cfg = UtoniaInputConfig { north_up: true, ..Default::default() };
        let err = cloud_of(&raw, &cfg).expect_err("no heading").to_string();
        assert!(err.contains("north_up") && err.contains("nuscenes-ag"), "{err}");
        assert!(cloud_of(&raw, &UtoniaInputConfig::default()).expect("sensor frame").is_some());
    }
}
