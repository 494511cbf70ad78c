//! The nuScenes-AG writer: the same worlds, ray caster and tiles as the KITTI writer,
//! written as nuScenes devkit tables (`v1.0-trainval`, `v1.0-test`), six resized cameras,
//! LIDAR_TOP `.pcd.bin` clouds and per-version, per-location aerial tiles.
//!
//! - **Drives**: config sequence `k` is assigned to location `nuscenes.locations[k % n]`
//!   and gives two drives in separate areas of that location's map: a trainval drive (the
//!   KITTI writer's world `k`, `frames_per_sequence` samples) and a test drive (its own
//!   world, `ceil(frames_per_sequence * test_fraction)` samples). Trainval and test are
//!   therefore different drives over geographically distinct streets. Each drive is one
//!   log, cut into scenes of about `samples_per_scene` consecutive samples.
//! - **Placement**: the drives of one UTM zone (Singapore 48N, Boston 19T) are laid side
//!   by side eastwards, 500 m apart, north-east of every map origin of that zone, so
//!   that areas never overlap across drives or locations (the test index holds all cities).
//! - **Positions**: ego-pose translations invert the reader's rule: UTM = origin UTM of
//!   the location + (x, y), with (x, y) first rotated clockwise by 1.5 degrees in Boston;
//!   the writer applies the counter-clockwise rotation. Ego yaw is the heading in the map
//!   frame (the world heading, plus 1.5 degrees in Boston); ego z = 0 on the ground.
//! - **Frames**: ego x forward, y left, z up, origin on the ground at the trajectory
//!   point (the rear axle). LIDAR_TOP has nuScenes axes, x right, y forward, z up: its
//!   calibrated_sensor rotation (sensor -> ego) is a -90 degree turn about z,
//!   `[w, x, y, z] = [0.7071, 0, 0, -0.7071]`. Cameras have x right, y down, z along the
//!   optical axis; mounting yaws +55, 0, -55, +110, 180, -110 degrees.
//! - **Files**: `sample_data.filename` is `samples/<CHANNEL>/<log>__<CHANNEL>__<t>.jpg`;
//!   the JPEG is written at `samples/<CHANNEL>_size256/...` (what the reader opens), and
//!   `width`, `height` and `camera_intrinsic` describe that resized image. Points are
//!   float32 x y z intensity ring (ring 0 = top beam). Only key frames are written.
//! - **Tiles**: `aerial_<version>_<location>_1_20_320_{satellite,roadmap}/`, named
//!   `<idx>@<east>@<north>@<lat>@<lon>.png` in the location's zone, at the zoom's ground
//!   resolution at the location's latitude, placed along the drives every 2-3.5 m (the
//!   reader keeps every 4th train tile).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magvlaq_data::nuscenes::{local_to_utm, local_yaw, location_origin, utm_to_local};
use magvlaq_data::tiles::{format_tile_name, tile_id};
use magvlaq_data::types::MapType;
use magvlaq_geo::{utm_to_latlon, Utm, UtmZone};
use serde::{Deserialize, Serialize};

use crate::aerial::{self, TileSpec};
use crate::camera::{self, Pinhole};
use crate::config::{AerialConfig, CameraConfig, LidarConfig, SynthConfig};
use crate::error::SynthError;
use crate::io::{mkdirs, write_atomic, write_jpeg, write_png};
use crate::layout_kitti::{prepare_root, write_summary};
use crate::lidar;
use crate::math::{mat3_to_quat, Mat3};
use crate::rig::Mount;
use crate::rng::{hash_keys, mix64, tag, Rng};
use crate::world::World;
use crate::{Progress, SequenceSummary, Stage, SynthSummary};

/// The layout's names and constants, owned by the reader (magvlaq-data).
pub use magvlaq_data::nuscenes::{
    BOSTON, BOSTON_ROTATION_DEG, CAMERAS, CAMERA_SIZE_SUFFIX, LIDAR_CHANNEL, LOCATION_ORIGINS, TEST_VERSION,
    TRAINVAL_VERSION, VERSIONS,
};

mod plan;
mod rig;
mod tables;

pub use plan::*;
pub use rig::*;
pub use tables::*;

/// Whether a top-level folder name belongs to a nuScenes-AG output of this generator.
pub fn owns_dir(name: &str) -> bool {
    VERSIONS.contains(&name) || name == "samples" || (name.starts_with("aerial_v1.0-") && name.contains("_1_20_320_"))
}

/// A tile folder: `aerial_<version>_<location>_1_20_320_{satellite,roadmap}` (the
/// reader's [`magvlaq_data::nuscenes::aerial_dir`]).
pub fn aerial_dir(root: &Path, version: &str, location: &str, satellite: bool) -> PathBuf {
    let map = if satellite { MapType::Satellite } else { MapType::Roadmap };
    magvlaq_data::nuscenes::aerial_dir(root, version, location, map)
}

/// Where the image of a camera `sample_data.filename` is written (`_size256` folder).
pub use magvlaq_data::nuscenes::resized_camera_path;

fn unknown_location(location: &str) -> SynthError {
    SynthError::BadConfig {
        field: "nuscenes.locations",
        value: location.to_string(),
        reason: "must be one of the four nuScenes locations",
    }
}

/// UTM of a location's map origin.
pub fn map_origin(location: &str) -> Result<Utm, SynthError> {
    location_origin(location).ok_or_else(|| unknown_location(location))
}

/// The reader's rule: UTM (east, north) of a map-frame position.
pub fn map_to_utm(location: &str, x: f64, y: f64) -> Result<[f64; 2], SynthError> {
    local_to_utm(location, x, y).map(|u| [u.easting, u.northing]).ok_or_else(|| unknown_location(location))
}

/// The inverse of [`map_to_utm`]: the map-frame position of a UTM (east, north).
pub fn utm_to_map(location: &str, east: f64, north: f64) -> Result<[f64; 2], SynthError> {
    utm_to_local(location, east, north).ok_or_else(|| unknown_location(location))
}

/// The map-frame yaw of a heading measured from UTM east (radians).
pub fn map_yaw(location: &str, utm_yaw: f64) -> f64 {
    local_yaw(location, utm_yaw)
}

/// Generates the nuScenes-AG tree under `out`.
pub fn generate(cfg: &SynthConfig, out: &Path, progress: &dyn Fn(Progress)) -> Result<SynthSummary, SynthError> {
    cfg.validate()?;
    prepare_root(out)?;
    progress(Progress { stage: Stage::World, sequence: 0, done: 0, total: 0 });
    let drives = plan(cfg)?;
    let rig = NuscenesRig::new(cfg);
    let total: usize = drives.iter().map(|d| d.world.poses.len() + d.tiles.len()).sum();
    let mut done = 0usize;
    let chans = channels();
    let mut tables: [Tables; 2] = Default::default();
    for (v, t) in tables.iter_mut().enumerate() {
        for (c, ch) in chans.iter().enumerate() {
            t.sensor.push(SensorRow {
                token: token(cfg.seed, &[T_SENSOR, v as u64, c as u64]),
                channel: ch,
                modality: if c == 0 { "lidar" } else { "camera" },
            });
        }
    }
    // Only the folders that hold files: the cameras' `_size256` copies and LIDAR_TOP.
    mkdirs(&out.join("samples").join(LIDAR_CHANNEL))?;
    for ch in CAMERAS {
        mkdirs(&out.join("samples").join(format!("{ch}{CAMERA_SIZE_SUFFIX}")))?;
    }
    let intrinsic = rig.intrinsic();
    let frame_us = 1e6 / cfg.trajectory.frame_rate_hz;
    // Running tile index per (version, location) folder.
    let mut tile_count: BTreeMap<(usize, String), usize> = BTreeMap::new();
    let mut scene_count = [0usize; 2];
    let mut parts: Vec<NuscenesDrive> = Vec::with_capacity(drives.len());
    let mut points = vec![0usize; drives.len()];
    let mut gsds: Vec<f64> = Vec::with_capacity(drives.len());
    for (di, drive) in drives.iter().enumerate() {
        let v = drive.version;
        let dk = di as u64;
        let t = &mut tables[v];
        let log_token = token(cfg.seed, &[T_LOG, v as u64, dk]);
        t.log.push(LogRow {
            token: log_token.clone(),
            logfile: drive.logfile.clone(),
            vehicle: drive.vehicle,
            date_captured: drive.date.clone(),
            location: drive.location.clone(),
        });
        let mounts: Vec<&Mount> = std::iter::once(&rig.lidar).chain(rig.cameras.iter()).collect();
        let cal_tokens: Vec<String> =
            (0..chans.len()).map(|c| token(cfg.seed, &[T_CALIBRATED, v as u64, dk, c as u64])).collect();
        for (c, m) in mounts.iter().enumerate() {
            t.calibrated_sensor.push(CalibratedSensorRow {
                token: cal_tokens[c].clone(),
                sensor_token: t.sensor[c].token.clone(),
                translation: m.pos,
                rotation: mat3_to_quat(&m.rot),
                camera_intrinsic: if c == 0 { Vec::new() } else { intrinsic.clone() },
            });
        }
        let n = drive.world.poses.len();
        let sample_token = |f: usize| token(cfg.seed, &[T_SAMPLE, v as u64, dk, f as u64]);
        let sd_token = |f: usize, c: usize| token(cfg.seed, &[T_SAMPLE_DATA, v as u64, dk, f as u64, c as u64]);
        let lengths = scene_lengths(n, cfg.nuscenes.samples_per_scene);
        let mut first = 0usize;
        for (j, len) in lengths.iter().enumerate() {
            let last = first + len - 1;
            scene_count[v] += 1;
            let scene_token = token(cfg.seed, &[T_SCENE, v as u64, dk, j as u64]);
            t.scene.push(SceneRow {
                token: scene_token.clone(),
                log_token: log_token.clone(),
                nbr_samples: *len,
                first_sample_token: sample_token(first),
                last_sample_token: sample_token(last),
                name: format!("scene-{:04}", scene_count[v]),
                description: format!(
                    "synthetic {} drive {} (sequence {}), part {} of {}",
                    drive.location,
                    drive.logfile,
                    drive.sequence,
                    j + 1,
                    lengths.len()
                ),
            });
            for f in first..=last {
                let timestamp = drive.start_us + (f as f64 * frame_us).round() as u64;
                let prev = (f > first).then(|| f - 1);
                let next = (f < last).then(|| f + 1);
                t.sample.push(SampleRow {
                    token: sample_token(f),
                    timestamp,
                    prev: opt_token(prev.map(sample_token)),
                    next: opt_token(next.map(sample_token)),
                    scene_token: scene_token.clone(),
                });
                let pose = &drive.world.poses[f];
                let utm = drive.sample_utm(f);
                let xy = utm_to_map(&drive.location, utm[0], utm[1])?;
                let yaw = map_yaw(&drive.location, pose.yaw);
                let rotation = [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()];
                for (c, ch) in chans.iter().enumerate() {
                    let tok = sd_token(f, c);
                    let is_cam = c > 0;
                    let filename = if is_cam {
                        format!("samples/{ch}/{}__{ch}__{timestamp}.jpg", drive.logfile)
                    } else {
                        format!("samples/{ch}/{}__{ch}__{timestamp}.pcd.bin", drive.logfile)
                    };
                    if is_cam {
                        let img = camera::render_pinhole(&drive.world, &rig.pinhole, mounts[c], pose);
                        write_jpeg(&resized_camera_path(out, &filename), &img, rig.pinhole.width, rig.pinhole.height)?;
                    } else {
                        let key = hash_keys(&[drive.seed, tag::LIDAR_NOISE, f as u64]);
                        let raw = lidar::scan_returns(&drive.world, &rig.lidar_cfg, &rig.lidar, pose, key);
                        let kept = lidar::voxel_keep(&raw, cfg.lidar.voxel_m, |r| r.p);
                        points[di] += kept.len();
                        write_atomic(&out.join(&filename), &lidar::to_bin5(&kept))?;
                    }
                    t.ego_pose.push(EgoPoseRow {
                        token: tok.clone(),
                        timestamp,
                        rotation,
                        translation: [xy[0], xy[1], 0.0],
                    });
                    t.sample_data.push(SampleDataRow {
                        token: tok.clone(),
                        sample_token: sample_token(f),
                        ego_pose_token: tok,
                        calibrated_sensor_token: cal_tokens[c].clone(),
                        timestamp,
                        fileformat: if is_cam { "jpg" } else { "pcd" },
                        is_key_frame: true,
                        height: if is_cam { rig.pinhole.height } else { 0 },
                        width: if is_cam { rig.pinhole.width } else { 0 },
                        filename,
                        prev: opt_token(prev.map(|p| sd_token(p, c))),
                        next: opt_token(next.map(|p| sd_token(p, c))),
                    });
                }
                done += 1;
                progress(Progress { stage: Stage::Frames, sequence: drive.sequence, done, total });
            }
            first = last + 1;
        }
        let lat0 = LOCATION_ORIGINS.iter().find(|(l, _, _)| *l == drive.location).map_or(0.0, |o| o.1);
        let gsd = aerial::ground_resolution(lat0, cfg.aerial.zoom);
        gsds.push(gsd);
        let sat_dir = aerial_dir(out, VERSIONS[v], &drive.location, true);
        let map_dir = aerial_dir(out, VERSIONS[v], &drive.location, false);
        mkdirs(&sat_dir)?;
        mkdirs(&map_dir)?;
        let counter = tile_count.entry((v, drive.location.clone())).or_insert(0);
        for spec in &drive.tiles {
            let tile = TileSpec { index: *counter + spec.index, ..*spec };
            let east = drive.utm_origin[0] + tile.x;
            let north = drive.utm_origin[1] + tile.y;
            let ll = utm_to_latlon(&Utm { easting: east, northing: north, zone: drive.zone })?;
            let name = format_tile_name(&tile_id(tile.index), east, north, ll.lat, ll.lon);
            let sat = aerial::render_satellite(
                &drive.world,
                &cfg.aerial,
                &tile,
                gsd,
                hash_keys(&[drive.seed, tag::SAT_NOISE]),
            );
            write_png(&sat_dir.join(&name), &sat, cfg.aerial.tile_px, cfg.aerial.tile_px)?;
            let map = aerial::render_roadmap(&drive.world, &cfg.aerial, &tile, gsd);
            write_png(&map_dir.join(&name), &map, cfg.aerial.tile_px, cfg.aerial.tile_px)?;
            done += 1;
            progress(Progress { stage: Stage::Tiles, sequence: drive.sequence, done, total });
        }
        *counter += drive.tiles.len();
        parts.push(NuscenesDrive {
            version: VERSIONS[v].to_string(),
            logfile: drive.logfile.clone(),
            samples: n,
            scenes: lengths.len(),
            tiles: drive.tiles.len(),
            utm_origin: drive.utm_origin,
            path_length_m: drive.world.poses.last().map_or(0.0, |p| p.s)
                - drive.world.poses.first().map_or(0.0, |p| p.s),
        });
    }
    for (v, t) in tables.iter().enumerate() {
        t.write(&out.join(VERSIONS[v]))?;
    }
    // One summary per sequence: its trainval drive (2k) and test drive (2k + 1).
    let mut summaries = Vec::with_capacity(cfg.sequences);
    for k in 0..cfg.sequences {
        let (tv, te) = (&drives[2 * k], &drives[2 * k + 1]);
        let (ptv, pte) = (parts[2 * k].clone(), parts[2 * k + 1].clone());
        summaries.push(SequenceSummary {
            name: format!("{}-{}", tv.location, tv.logfile),
            frames: ptv.samples + pte.samples,
            tiles: ptv.tiles + pte.tiles,
            buildings: tv.world.buildings().len() + te.world.buildings().len(),
            primitives: tv.world.bvh.prims.len() + te.world.bvh.prims.len(),
            mean_points: (points[2 * k] + points[2 * k + 1]) as f64 / (ptv.samples + pte.samples).max(1) as f64,
            origin_easting: tv.utm_origin[0],
            origin_northing: tv.utm_origin[1],
            path_length_m: ptv.path_length_m + pte.path_length_m,
            nuscenes: Some(NuscenesSequence {
                location: tv.location.clone(),
                zone: tv.zone.number,
                ground_resolution_m_per_px: gsds[2 * k],
                trainval: ptv,
                test: pte,
            }),
        });
    }
    let gsd = gsds.first().copied().unwrap_or(0.0);
    write_summary(out, cfg, "nuscenes-ag", gsd, &summaries)?;
    progress(Progress { stage: Stage::Done, sequence: cfg.sequences.saturating_sub(1), done, total });
    Ok(SynthSummary { root: out.to_path_buf(), ground_resolution_m_per_px: gsd, sequences: summaries })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_and_utm_are_inverse_and_match_the_reader_rule() {
        for (l, _, _) in LOCATION_ORIGINS {
            let o = map_origin(l).expect("origin");
            let u = map_to_utm(l, 120.0, -35.0).expect("utm");
            let m = utm_to_map(l, u[0], u[1]).expect("map");
            assert!((m[0] - 120.0).abs() < 1e-9 && (m[1] + 35.0).abs() < 1e-9);
            if l == BOSTON {
                // Clockwise: a step along map x goes slightly south in UTM.
                let a = map_to_utm(l, 100.0, 0.0).expect("utm");
                assert!(a[1] < o.northing && (a[1] - o.northing + 100.0 * 1.5f64.to_radians().sin()).abs() < 1e-9);
                assert_eq!(o.zone.number, 19);
            } else {
                assert_eq!((u[0] - o.easting, u[1] - o.northing), (120.0, -35.0));
                assert_eq!(o.zone.number, 48);
            }
        }
    }

    #[test]
    fn scenes_cover_the_drive() {
        assert_eq!(scene_lengths(40, 20), vec![20, 20]);
        assert_eq!(scene_lengths(45, 20), vec![15, 15, 15]);
        assert_eq!(scene_lengths(10, 20), vec![10]);
        assert_eq!(scene_lengths(401, 40).iter().sum::<usize>(), 401);
    }

    #[test]
    fn dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(FIRST_DAY_UNIX_S / 86_400), (2018, 7, 23));
        assert_eq!(civil_from_days(FIRST_DAY_UNIX_S / 86_400 + 40), (2018, 9, 1));
    }

    #[test]
    fn tokens_are_hex_and_distinct() {
        let a = token(1, &[T_SAMPLE, 0, 0, 3]);
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, token(1, &[T_SAMPLE, 0, 0, 4]));
        assert_ne!(a, token(2, &[T_SAMPLE, 0, 0, 3]));
    }

    #[test]
    fn lidar_rotation_is_the_nuscenes_one() {
        let rig = NuscenesRig::new(&SynthConfig::preset(crate::Preset::Tiny, 0));
        let q = mat3_to_quat(&rig.lidar.rot);
        let h = 0.5f64.sqrt();
        assert!((q[0] - h).abs() < 1e-12 && q[1].abs() < 1e-12 && q[2].abs() < 1e-12 && (q[3] + h).abs() < 1e-12);
        // CAM_FRONT looks forward, CAM_BACK backward, CAM_FRONT_LEFT to the front left.
        let axis = |i: usize| [rig.cameras[i].rot[0][2], rig.cameras[i].rot[1][2], rig.cameras[i].rot[2][2]];
        assert!((axis(1)[0] - 1.0).abs() < 1e-12);
        assert!((axis(4)[0] + 1.0).abs() < 1e-12);
        assert!(axis(0)[0] > 0.5 && axis(0)[1] > 0.8);
    }
}
