//! Tiny, valid dataset trees written from code (no binary blobs), for tests of this crate
//! and the ones above it. Positions follow straight tracks so expected counts are easy to
//! compute by hand.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use magvlaq_geo::{latlon_to_utm, utm_to_latlon, Utm};
use serde_json::json;

use crate::atomic::write_atomic;
use crate::calib::{write_calibration, Kitti360Calib, Perspective};
use crate::error::{DataError, Result};
use crate::kitti360::{self, sequence_name};
use crate::nuscenes::{self, local_to_utm, CAMERAS, LIDAR_CHANNEL};
use crate::points::{encode_points, PointCloud};
use crate::tiles::{format_tile_name, tile_id};
use crate::types::{MapType, PointFormat};

/// Start of the KITTI fixture tracks (Karlsruhe, UTM 32U).
pub const KITTI_ORIGIN_LATLON: (f64, f64) = (48.985, 8.39);
/// Sequences are this far apart (north) so they never share tiles.
pub const SEQUENCE_SPACING_M: f64 = 1000.0;

/// A KITTI360-AG fixture: per sequence, `frames` queries every `frame_step_m` metres
/// along east, and `tiles` tiles every `tile_step_m` metres along the same line.
#[derive(Debug, Clone)]
pub struct KittiFixture {
    pub drives: Vec<String>,
    pub frames: usize,
    pub frame_step_m: f64,
    pub tiles: usize,
    pub tile_step_m: f64,
    pub points_per_frame: usize,
    pub roadmap: bool,
    pub fisheye: bool,
    pub calibration: bool,
}

impl Default for KittiFixture {
    fn default() -> Self {
        Self {
            drives: vec!["0000".into(), "0003".into()],
            frames: 40,
            frame_step_m: 2.0,
            tiles: 20,
            tile_step_m: 4.0,
            points_per_frame: 16,
            roadmap: true,
            fisheye: true,
            calibration: true,
        }
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DataError + '_ {
    move |e| DataError::io(path, e)
}

fn mkdir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(io(path))
}

/// A small image whose colour encodes `seed`.
pub fn tiny_image(w: u32, h: u32, seed: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| Rgb([(seed * 37 % 256) as u8, (x * 16 % 256) as u8, (y * 16 % 256) as u8]))
}

fn save_as(path: &Path, img: &RgbImage, format: image::ImageFormat) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), format)
        .map_err(|e| DataError::BadImage { path: path.to_path_buf(), reason: e.to_string() })?;
    write_atomic(path, &bytes)
}

fn save_png(path: &Path, img: &RgbImage) -> Result<()> {
    save_as(path, img, image::ImageFormat::Png)
}

fn save_jpg(path: &Path, img: &RgbImage) -> Result<()> {
    save_as(path, img, image::ImageFormat::Jpeg)
}

fn cloud(n: usize, seed: usize) -> PointCloud {
    let xyz = (0..n).map(|i| [i as f32 * 0.5 + seed as f32, (i % 3) as f32 - 1.0, 0.1 * (i % 5) as f32]).collect();
    PointCloud { xyz, intensity: Some((0..n).map(|i| (i % 7) as f32 / 7.0).collect()) }
}

/// A camera-00 calibration that makes the fixture's points project into its image.
pub fn fixture_calibration() -> Kitti360Calib {
    let cam0_to_velo = [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    Kitti360Calib {
        cam0_to_velo,
        cam_to_pose: [("image_00".to_string(), cam0_to_velo)].into_iter().collect(),
        perspective: Some(Perspective {
            p_rect: [[552.5, 0.0, 682.0, 0.0], [0.0, 552.5, 238.8, 0.0], [0.0, 0.0, 1.0, 0.0]],
            r_rect: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            size: [1408, 376],
        }),
        fisheye: Default::default(),
    }
}

/// UTM of the KITTI fixture's frame `i` of sequence `s`.
pub fn kitti_frame_utm(spec: &KittiFixture, s: usize, i: usize) -> Result<Utm> {
    let o =
        latlon_to_utm(KITTI_ORIGIN_LATLON.0, KITTI_ORIGIN_LATLON.1).map_err(|e| DataError::BadConfig(e.to_string()))?;
    Ok(Utm {
        easting: o.easting + i as f64 * spec.frame_step_m,
        northing: o.northing + s as f64 * SEQUENCE_SPACING_M,
        zone: o.zone,
    })
}

/// UTM of the KITTI fixture's tile `j` of sequence `s`.
pub fn kitti_tile_utm(spec: &KittiFixture, s: usize, j: usize) -> Result<Utm> {
    let mut u = kitti_frame_utm(spec, s, 0)?;
    u.easting += j as f64 * spec.tile_step_m;
    Ok(u)
}

/// Writes a KITTI360-AG tree under `root`.
pub fn write_kitti(root: &Path, spec: &KittiFixture) -> Result<()> {
    for (s, drive) in spec.drives.iter().enumerate() {
        let seq = sequence_name(drive);
        let lidar = root.join(kitti360::LIDAR_DIR).join(&seq).join(kitti360::LIDAR_SUBDIR);
        let poses = root.join(kitti360::POSES_DIR).join(&seq).join(kitti360::POSES_SUBDIR);
        let img00 = root.join(kitti360::IMAGE00_DIR).join(&seq).join(kitti360::IMAGE00_SUBDIR);
        let fish = root.join(kitti360::FISHEYE_DIR).join(&seq).join(kitti360::FISHEYE_SUBDIR);
        for d in [&lidar, &poses, &img00] {
            mkdir(d)?;
        }
        for i in 0..spec.frames {
            let frame = kitti360::frame_name(i);
            let u = kitti_frame_utm(spec, s, i)?;
            let ll = utm_to_latlon(&u).map_err(|e| DataError::BadConfig(e.to_string()))?;
            let line = format!("{:.12} {:.12} 116.0 0.0 0.0 0.0{}\n", ll.lat, ll.lon, " 0".repeat(24));
            write_atomic(&poses.join(format!("{frame}.txt")), line.as_bytes())?;
            write_atomic(
                &lidar.join(format!("{frame}.bin")),
                &encode_points(&cloud(spec.points_per_frame, i), PointFormat::Xyz),
            )?;
            save_png(&img00.join(format!("{frame}.png")), &tiny_image(16, 8, i as u32))?;
            if spec.fisheye {
                mkdir(&fish)?;
                save_png(&fish.join(format!("{frame}.png")), &tiny_image(16, 8, i as u32 + 1))?;
            }
        }
        let mut maps = vec![MapType::Satellite];
        if spec.roadmap {
            maps.push(MapType::Roadmap);
        }
        for m in maps {
            let dir = kitti360::aerial_dir(root, m, &seq);
            mkdir(&dir)?;
            for j in 0..spec.tiles {
                let u = kitti_tile_utm(spec, s, j)?;
                let ll = utm_to_latlon(&u).map_err(|e| DataError::BadConfig(e.to_string()))?;
                let name = format_tile_name(&tile_id(j), u.easting, u.northing, ll.lat, ll.lon);
                save_png(&dir.join(name), &tiny_image(8, 8, j as u32))?;
            }
        }
    }
    if spec.calibration {
        write_calibration(&root.join(kitti360::CALIB_DIR), &fixture_calibration())?;
    }
    Ok(())
}

/// A nuScenes-AG fixture: for each version, `samples` samples per location along x in
/// the local map frame every `step_m`; tiles every `tile_step_m` along the same track.
#[derive(Debug, Clone)]
pub struct NuscenesFixture {
    pub locations: Vec<String>,
    pub samples: usize,
    pub step_m: f64,
    pub tiles: usize,
    pub tile_step_m: f64,
    pub points_per_sample: usize,
}

impl Default for NuscenesFixture {
    fn default() -> Self {
        Self {
            locations: vec!["singapore-onenorth".into(), "boston-seaport".into()],
            samples: 12,
            step_m: 3.0,
            tiles: 8,
            tile_step_m: 5.0,
            points_per_sample: 10,
        }
    }
}

/// Writes a nuScenes-AG tree (both versions) under `root`.
pub fn write_nuscenes(root: &Path, spec: &NuscenesFixture) -> Result<()> {
    for version in [nuscenes::TRAINVAL_VERSION, nuscenes::TEST_VERSION] {
        write_nuscenes_version(root, version, spec)?;
    }
    Ok(())
}

fn write_nuscenes_version(root: &Path, version: &str, spec: &NuscenesFixture) -> Result<()> {
    let tdir = root.join(version);
    mkdir(&tdir)?;
    let channels: Vec<&str> = std::iter::once(LIDAR_CHANNEL).chain(CAMERAS).collect();
    let sensor: Vec<_> = channels
        .iter()
        .map(|c| json!({"token": format!("sensor-{c}"), "channel": c, "modality": if *c == LIDAR_CHANNEL {"lidar"} else {"camera"}}))
        .collect();
    let calibrated: Vec<_> = channels
        .iter()
        .map(|c| {
            // Cameras look along ego x (camera z forward, x right, y down), the 16 x 9
            // fixture images at f = 8; the LiDAR has the ego's axes.
            let (rotation, intrinsic) = if *c == LIDAR_CHANNEL {
                (json!([1.0, 0.0, 0.0, 0.0]), json!([]))
            } else {
                (json!([0.5, -0.5, 0.5, -0.5]), json!([[8.0, 0.0, 8.0], [0.0, 8.0, 4.5], [0.0, 0.0, 1.0]]))
            };
            json!({"token": format!("cs-{c}"), "sensor_token": format!("sensor-{c}"), "translation": [0.0, 0.0, 1.8], "rotation": rotation, "camera_intrinsic": intrinsic})
        })
        .collect();
    let (mut samples, mut sample_data, mut ego, mut scenes, mut logs) = (vec![], vec![], vec![], vec![], vec![]);
    for (li, loc) in spec.locations.iter().enumerate() {
        let scene = format!("{version}-scene-{li}");
        let log = format!("{version}-log-{li}");
        logs.push(json!({"token": log, "logfile": "fixture", "vehicle": "n000", "date_captured": "2018-01-01", "location": loc}));
        scenes.push(json!({"token": scene, "log_token": log, "nbr_samples": spec.samples, "name": scene, "description": "fixture",
            "first_sample_token": format!("{scene}-s0"), "last_sample_token": format!("{scene}-s{}", spec.samples.saturating_sub(1))}));
        for i in 0..spec.samples {
            let st = format!("{scene}-s{i}");
            samples.push(json!({"token": st, "timestamp": i, "scene_token": scene,
                "prev": if i == 0 { String::new() } else { format!("{scene}-s{}", i - 1) },
                "next": if i + 1 == spec.samples { String::new() } else { format!("{scene}-s{}", i + 1) }}));
            for c in &channels {
                let sd = format!("{st}-{c}");
                let (filename, is_cam) = if *c == LIDAR_CHANNEL {
                    (format!("samples/{c}/{sd}.pcd.bin"), false)
                } else {
                    (format!("samples/{c}/{sd}.jpg"), true)
                };
                let x = i as f64 * spec.step_m;
                ego.push(json!({"token": sd, "timestamp": i, "rotation": [1.0, 0.0, 0.0, 0.0], "translation": [x, 0.0, 0.0]}));
                sample_data.push(json!({"token": sd, "sample_token": st, "ego_pose_token": sd, "calibrated_sensor_token": format!("cs-{c}"),
                    "timestamp": i, "fileformat": if is_cam {"jpg"} else {"pcd"}, "is_key_frame": true, "height": 0, "width": 0,
                    "filename": filename, "prev": "", "next": ""}));
                if is_cam {
                    let path = nuscenes::resized_camera_path(root, &filename);
                    mkdir(path.parent().unwrap_or(root))?;
                    save_jpg(&path, &tiny_image(16, 9, i as u32))?;
                } else {
                    let path = root.join(&filename);
                    mkdir(path.parent().unwrap_or(root))?;
                    write_atomic(&path, &encode_points(&cloud(spec.points_per_sample, i), PointFormat::NuScenes5))?;
                }
            }
        }
        for m in [MapType::Satellite, MapType::Roadmap] {
            let dir = nuscenes::aerial_dir(root, version, loc, m);
            mkdir(&dir)?;
            for j in 0..spec.tiles {
                let u = nuscenes_tile_utm(loc, spec, j)?;
                let ll = utm_to_latlon(&u).map_err(|e| DataError::BadConfig(e.to_string()))?;
                save_png(
                    &dir.join(format_tile_name(&tile_id(j), u.easting, u.northing, ll.lat, ll.lon)),
                    &tiny_image(8, 8, j as u32),
                )?;
            }
        }
    }
    for (name, rows) in [
        ("sample", samples),
        ("sample_data", sample_data),
        ("ego_pose", ego),
        ("calibrated_sensor", calibrated),
        ("sensor", sensor),
        ("scene", scenes),
        ("log", logs),
    ] {
        let path: PathBuf = tdir.join(format!("{name}.json"));
        let text = serde_json::to_vec_pretty(&rows)
            .map_err(|e| DataError::BadTable { path: path.clone(), reason: e.to_string() })?;
        write_atomic(&path, &text)?;
    }
    Ok(())
}

/// UTM of nuScenes fixture tile `j` of a location (on the sample track).
pub fn nuscenes_tile_utm(location: &str, spec: &NuscenesFixture, j: usize) -> Result<Utm> {
    local_to_utm(location, j as f64 * spec.tile_step_m, 0.0)
        .ok_or_else(|| DataError::BadConfig(format!("unknown location {location}")))
}

/// Where an installed Python package keeps a file: `<site>/<rel>` for the first `python3`
/// on PATH that imports `package`, if that file exists (None without python3 or the
/// package). Runs `python3 -c` once, never pip: for the parity tests, which need
/// tools/ci_python_deps.sh's packages, and for the CLI's `weights get`.
pub fn python_package_file(package: &str, rel: &str) -> Option<PathBuf> {
    let probe = format!(
        "import importlib.util, os; s = importlib.util.find_spec({package:?}); \
         print(os.path.dirname(os.path.dirname(s.origin)) if s and s.origin else '')"
    );
    let out = std::process::Command::new("python3").args(["-c", &probe]).output().ok()?;
    let site = String::from_utf8_lossy(&out.stdout).trim().to_string();
    if !out.status.success() || site.is_empty() {
        return None;
    }
    Some(PathBuf::from(site).join(rel)).filter(|p| p.is_file())
}
