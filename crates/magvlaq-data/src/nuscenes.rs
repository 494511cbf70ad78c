//! nuScenes-AG (released as radar.zip): the devkit tables, LIDAR_TOP points, the six
//! resized cameras and the per-version, per-location aerial tiles.
//!
//! Position of a sample = LIDAR_TOP ego-pose translation (x, y), rotated clockwise by
//! 1.5 degrees in Boston, plus the UTM of the location's map origin (REFERENCE 6).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use magvlaq_geo::{latlon_to_utm, utm_to_latlon, Utm, UtmZone};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::fsutil::list_files;
use crate::nuscenes_camera::{DevkitPose, PinholeView};
use crate::points::check_point_file;
use crate::split::SplitConfig;
use crate::tiles::parse_tile_name;
use crate::types::{MapSelection, PointFormat, QueryRecord, Split, TileRecord};

/// Devkit versions: train (and validation) come from trainval, test from test.
pub const TRAINVAL_VERSION: &str = "v1.0-trainval";
pub const TEST_VERSION: &str = "v1.0-test";
/// The six cameras in the reference's concatenation order.
pub const CAMERAS: [&str; 6] =
    ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];
pub const LIDAR_CHANNEL: &str = "LIDAR_TOP";
/// Camera folders hold the images resized to 256 px (`samples/CAM_FRONT_size256/`).
pub const CAMERA_SIZE_SUFFIX: &str = "_size256";
/// Boston's local map frame is rotated clockwise by this angle before the origin is added.
pub const BOSTON_ROTATION_DEG: f64 = 1.5;

/// Map origins (lat, lon) of the four locations.
pub const LOCATION_ORIGINS: [(&str, f64, f64); 4] = [
    ("boston-seaport", 42.336849169438615, -71.05785369873047),
    ("singapore-onenorth", 1.2882100868743724, 103.78475189208984),
    ("singapore-hollandvillage", 1.2993652317780957, 103.78217697143555),
    ("singapore-queenstown", 1.2782562240223188, 103.76741409301758),
];

/// Both devkit versions, trainval first.
pub const VERSIONS: [&str; 2] = [TRAINVAL_VERSION, TEST_VERSION];
/// The one location whose map frame is rotated ([`BOSTON_ROTATION_DEG`]).
pub const BOSTON: &str = "boston-seaport";

/// The folder of one version, location and map type's tiles.
pub fn aerial_dir(root: &Path, version: &str, location: &str, map: crate::types::MapType) -> PathBuf {
    root.join(format!("aerial_{version}_{location}_1_20_320_{}", map.suffix()))
}

/// Options of the nuScenes-AG reader.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[derive(Default)]
pub struct NuscenesOptions {
    /// Locations to read; empty means all four.
    pub locations: Vec<String>,
}

#[derive(Debug, Deserialize)]
struct Sample {
    token: String,
    scene_token: String,
}
#[derive(Debug, Deserialize)]
struct SampleData {
    sample_token: String,
    ego_pose_token: String,
    calibrated_sensor_token: String,
    filename: String,
    is_key_frame: bool,
    /// The image size `camera_intrinsic` is for (0 for the LiDAR, or when unknown).
    #[serde(default)]
    width: u32,
    #[serde(default)]
    height: u32,
}
#[derive(Debug, Deserialize)]
struct EgoPose {
    token: String,
    translation: [f64; 3],
    /// `[w, x, y, z]`; needed only to colour the points.
    #[serde(default)]
    rotation: Option<[f64; 4]>,
}
#[derive(Debug, Deserialize)]
struct CalibratedSensor {
    token: String,
    sensor_token: String,
    #[serde(default)]
    translation: Option<[f64; 3]>,
    #[serde(default)]
    rotation: Option<[f64; 4]>,
    /// 3 x 3 for cameras, empty for the LiDAR.
    #[serde(default)]
    camera_intrinsic: Vec<[f64; 3]>,
}

impl CalibratedSensor {
    fn pose(&self) -> Option<DevkitPose> {
        Some(DevkitPose { rotation: self.rotation?, translation: self.translation? })
    }
}

impl EgoPose {
    fn pose(&self) -> Option<DevkitPose> {
        Some(DevkitPose { rotation: self.rotation?, translation: self.translation })
    }
}
#[derive(Debug, Deserialize)]
struct Sensor {
    token: String,
    channel: String,
}
#[derive(Debug, Deserialize)]
struct Scene {
    token: String,
    log_token: String,
}
#[derive(Debug, Deserialize)]
struct Log {
    token: String,
    location: String,
}

fn read_table<T: DeserializeOwned>(dir: &Path, name: &str) -> Result<Vec<T>> {
    let path = dir.join(format!("{name}.json"));
    if !path.is_file() {
        return Err(DataError::MissingFile { path, hint: "nuScenes devkit table".into() });
    }
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::BadTable { path, reason: e.to_string() })
}

fn lookup<'a, T>(map: &'a HashMap<&str, &'a T>, token: &str, table: &Path, what: &str) -> Result<&'a T> {
    map.get(token).copied().ok_or_else(|| DataError::BadTable {
        path: table.to_path_buf(),
        reason: format!("{what} token {token:?} is referenced but not defined"),
    })
}

/// UTM of a location's map origin (None for a location that is not one of the four).
pub fn location_origin(location: &str) -> Option<Utm> {
    let (_, lat0, lon0) = LOCATION_ORIGINS.iter().find(|(l, _, _)| *l == location)?;
    latlon_to_utm(*lat0, *lon0).ok()
}

/// (sin, cos) of the rotation between a location's map frame and UTM (no rotation but in
/// Boston).
fn map_rotation(location: &str) -> (f64, f64) {
    if location == BOSTON {
        BOSTON_ROTATION_DEG.to_radians().sin_cos()
    } else {
        (0.0, 1.0)
    }
}

/// UTM of a local map position: the reference's origin + (Boston-rotated) translation.
pub fn local_to_utm(location: &str, x: f64, y: f64) -> Option<Utm> {
    let origin = location_origin(location)?;
    let (mut x, mut y) = (x, y);
    if location == BOSTON {
        // Row vector times [[c, -s], [s, c]]: a clockwise rotation.
        let (s, c) = map_rotation(location);
        (x, y) = (x * c + y * s, -x * s + y * c);
    }
    Some(Utm { easting: origin.easting + x, northing: origin.northing + y, zone: origin.zone })
}

/// The inverse of [`local_to_utm`]: the map-frame position of a UTM (east, north), as a
/// writer of the layout places its samples.
pub fn utm_to_local(location: &str, east: f64, north: f64) -> Option<[f64; 2]> {
    let o = location_origin(location)?;
    let (dx, dy) = (east - o.easting, north - o.northing);
    let (s, c) = map_rotation(location);
    Some([dx * c - dy * s, dx * s + dy * c])
}

/// The map-frame yaw of a heading measured from UTM east (radians).
pub fn local_yaw(location: &str, utm_yaw: f64) -> f64 {
    if location == BOSTON {
        utm_yaw + BOSTON_ROTATION_DEG.to_radians()
    } else {
        utm_yaw
    }
}

fn version_for(split: Split) -> &'static str {
    match split {
        Split::Train | Split::Val => TRAINVAL_VERSION,
        Split::Test => TEST_VERSION,
    }
}

fn selected_locations(opts: &NuscenesOptions) -> Result<Vec<String>> {
    if opts.locations.is_empty() {
        return Ok(LOCATION_ORIGINS.iter().map(|(l, _, _)| l.to_string()).collect());
    }
    for l in &opts.locations {
        if !LOCATION_ORIGINS.iter().any(|(k, _, _)| k == l) {
            return Err(DataError::BadConfig(format!("unknown nuScenes location {l:?}")));
        }
    }
    Ok(opts.locations.clone())
}

/// Reads one split. Train keeps every `train_downsample`-th sample of `sample.json`
/// (over all samples, as the reference); validation takes the last `val_fraction` of
/// each location's trainval samples (before downsampling) and is removed from train.
pub fn read_split(
    root: &Path,
    split: Split,
    maps: MapSelection,
    split_cfg: &SplitConfig,
    opts: &NuscenesOptions,
) -> Result<(Vec<QueryRecord>, Vec<TileRecord>)> {
    split_cfg.validate()?;
    let version = version_for(split);
    let tdir = root.join(version);
    if !tdir.is_dir() {
        return Err(DataError::MissingDir { path: tdir, hint: format!("nuScenes devkit tables of {version}") });
    }
    let locations = selected_locations(opts)?;
    let samples: Vec<Sample> = read_table(&tdir, "sample")?;
    let sample_data: Vec<SampleData> = read_table(&tdir, "sample_data")?;
    let ego_poses: Vec<EgoPose> = read_table(&tdir, "ego_pose")?;
    let calibrated: Vec<CalibratedSensor> = read_table(&tdir, "calibrated_sensor")?;
    let sensors: Vec<Sensor> = read_table(&tdir, "sensor")?;
    let scenes: Vec<Scene> = read_table(&tdir, "scene")?;
    let logs: Vec<Log> = read_table(&tdir, "log")?;
    let ego: HashMap<&str, &EgoPose> = ego_poses.iter().map(|e| (e.token.as_str(), e)).collect();
    let cal: HashMap<&str, &CalibratedSensor> = calibrated.iter().map(|c| (c.token.as_str(), c)).collect();
    let sen: HashMap<&str, &Sensor> = sensors.iter().map(|s| (s.token.as_str(), s)).collect();
    let sce: HashMap<&str, &Scene> = scenes.iter().map(|s| (s.token.as_str(), s)).collect();
    let log: HashMap<&str, &Log> = logs.iter().map(|l| (l.token.as_str(), l)).collect();
    let sd_table = tdir.join("sample_data.json");
    // sample token -> channel -> key-frame sample_data (the devkit's sample['data']).
    let mut data: HashMap<&str, HashMap<&str, &SampleData>> = HashMap::new();
    for sd in sample_data.iter().filter(|s| s.is_key_frame) {
        let c = lookup(&cal, &sd.calibrated_sensor_token, &sd_table, "calibrated_sensor")?;
        let s = lookup(&sen, &c.sensor_token, &tdir.join("calibrated_sensor.json"), "sensor")?;
        data.entry(sd.sample_token.as_str()).or_default().insert(s.channel.as_str(), sd);
    }
    let sample_table = tdir.join("sample.json");
    // Candidates in sample.json order with their location.
    let mut per_location: HashMap<String, Vec<(usize, &Sample)>> = HashMap::new();
    for (i, s) in samples.iter().enumerate() {
        let scene = lookup(&sce, &s.scene_token, &sample_table, "scene")?;
        let l = lookup(&log, &scene.log_token, &tdir.join("scene.json"), "log")?;
        if locations.contains(&l.location) {
            per_location.entry(l.location.clone()).or_default().push((i, s));
        }
    }
    let keep = |i: usize, pos: usize, n: usize| -> bool {
        let val_start = n - ((n as f64) * split_cfg.val_fraction).floor() as usize;
        match split {
            Split::Train => i.is_multiple_of(split_cfg.train_downsample) && pos < val_start,
            Split::Val => pos >= val_start && (pos - val_start).is_multiple_of(split_cfg.val_downsample),
            Split::Test => true,
        }
    };
    let mut queries = Vec::new();
    let mut chosen: Vec<(usize, &Sample, String)> = Vec::new();
    for (location, list) in &per_location {
        for (pos, (i, s)) in list.iter().enumerate() {
            if keep(*i, pos, list.len()) {
                chosen.push((*i, s, location.clone()));
            }
        }
    }
    chosen.sort_by_key(|c| c.0);
    for (_, s, location) in chosen {
        let channels = data.get(s.token.as_str()).ok_or_else(|| DataError::CountMismatch {
            sequence: location.clone(),
            detail: format!("sample {} has no key-frame sample_data in {}", s.token, sd_table.display()),
        })?;
        let get = |ch: &str| -> Result<&SampleData> {
            channels.get(ch).copied().ok_or_else(|| DataError::CountMismatch {
                sequence: location.clone(),
                detail: format!("sample {} has no {ch} record in {}", s.token, sd_table.display()),
            })
        };
        let lidar_sd = get(LIDAR_CHANNEL)?;
        let pose = lookup(&ego, &lidar_sd.ego_pose_token, &sd_table, "ego_pose")?;
        let utm = local_to_utm(&location, pose.translation[0], pose.translation[1])
            .ok_or_else(|| DataError::BadConfig(format!("no map origin for location {location:?}")))?;
        let ll = utm_to_latlon(&utm).map_err(|e| DataError::Geo { path: tdir.join("ego_pose.json"), source: e })?;
        let lidar = root.join(&lidar_sd.filename);
        if !lidar.is_file() {
            return Err(DataError::MissingFile { path: lidar, hint: format!("LIDAR_TOP of sample {}", s.token) });
        }
        check_point_file(&lidar, PointFormat::NuScenes5)?;
        let lidar_sensor = lookup(&cal, &lidar_sd.calibrated_sensor_token, &sd_table, "calibrated_sensor")?.pose();
        let lidar_ego = pose.pose();
        let mut images = Vec::with_capacity(CAMERAS.len());
        let mut camera_views = Vec::with_capacity(CAMERAS.len());
        for cam in CAMERAS {
            let sd = get(cam)?;
            let p = resized_camera_path(root, &sd.filename);
            if !p.is_file() {
                return Err(DataError::MissingFile { path: p, hint: format!("{cam} of sample {}", s.token) });
            }
            images.push(p);
            let cs = lookup(&cal, &sd.calibrated_sensor_token, &sd_table, "calibrated_sensor")?;
            let ego = lookup(&ego, &sd.ego_pose_token, &sd_table, "ego_pose")?;
            let size = (sd.width > 0 && sd.height > 0).then_some([sd.width, sd.height]);
            let view = match (lidar_sensor, lidar_ego, cs.pose(), ego.pose(), cs.camera_intrinsic.as_slice()) {
                (Some(ls), Some(le), Some(cs), Some(ce), &[k0, k1, k2]) => {
                    Some(PinholeView::new(&ls, &le, &cs, &ce, [k0, k1, k2], size))
                }
                _ => None,
            };
            camera_views.push(view);
        }
        queries.push(QueryRecord {
            sequence: location.clone(),
            frame: s.token.clone(),
            lat: ll.lat,
            lon: ll.lon,
            utm: utm.en(),
            zone: utm.zone,
            images,
            lidar,
            point_format: PointFormat::NuScenes5,
            pose_source: tdir.join("ego_pose.json"),
            fisheye_pair: None,
            camera_views,
        });
    }
    let mut tiles = Vec::new();
    for location in &locations {
        tiles.extend(read_tiles(root, version, location, split, maps, split_cfg)?);
    }
    Ok((queries, tiles))
}

/// `samples/CAM_FRONT/x.jpg` -> `<root>/samples/CAM_FRONT_size256/x.jpg`.
pub fn resized_camera_path(root: &Path, filename: &str) -> PathBuf {
    let mut parts: Vec<String> = filename.split('/').map(str::to_string).collect();
    let n = parts.len();
    if n >= 2 {
        parts[n - 2].push_str(CAMERA_SIZE_SUFFIX);
    }
    root.join(parts.join("/"))
}

fn read_tiles(
    root: &Path,
    version: &str,
    location: &str,
    split: Split,
    maps: MapSelection,
    split_cfg: &SplitConfig,
) -> Result<Vec<TileRecord>> {
    let types = maps.types();
    let first = aerial_dir(root, version, location, types[0]);
    if !first.is_dir() {
        // A location without tiles in this version contributes none (the test version
        // need not cover every city); a selected location with queries is checked by
        // the caller through the empty-split rule.
        return Ok(Vec::new());
    }
    let names = list_files(&first, ".png", "nuScenes-AG aerial tiles")?;
    for t in &types[1..] {
        let dir = aerial_dir(root, version, location, *t);
        let other = list_files(&dir, ".png", "nuScenes-AG aerial tiles")?;
        if let Some(missing) = names.iter().find(|n| other.binary_search(n).is_err()) {
            return Err(DataError::MissingFile {
                path: dir.join(missing),
                hint: format!("tile present in {}", first.display()),
            });
        }
    }
    let zone: UtmZone = local_to_utm(location, 0.0, 0.0)
        .ok_or_else(|| DataError::BadConfig(format!("no map origin for location {location:?}")))?
        .zone;
    let parsed: Vec<_> = names.iter().map(|n| parse_tile_name(&first.join(n), Some(zone))).collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (i, (name, t)) in names.iter().zip(parsed).enumerate() {
        // The reference does not cut nuScenes tiles 85/15; train keeps every n-th.
        if split == Split::Train && i % split_cfg.train_downsample != 0 {
            continue;
        }
        out.push(TileRecord {
            sequence: location.to_string(),
            name: name.trim_end_matches(".png").to_string(),
            lat: t.lat,
            lon: t.lon,
            utm: [t.east, t.north],
            zone,
            images: types.iter().map(|m| (*m, aerial_dir(root, version, location, *m).join(name))).collect(),
        });
    }
    Ok(out)
}
