//! The spinning LiDAR: beams x azimuth steps ray-cast against the world, range noise,
//! misses dropped, optional voxel subsampling, points in the sensor frame (KITTI xyz
//! `.bin` or nuScenes x y z intensity ring `.pcd.bin`).

use std::collections::HashSet;

use rayon::prelude::*;

use crate::config::LidarConfig;
use crate::math::V3;
use crate::rig::{sensor_dir_to_world, sensor_to_world, Mount};
use crate::rng::{hash_normal, tag};
use crate::trajectory::Pose;
use crate::world::World;

/// Returns closer than this are discarded (m).
pub const MIN_RANGE_M: f32 = 1.0;

/// Beam elevations (radians), top beam first.
pub fn elevations(cfg: &LidarConfig) -> Vec<f32> {
    let n = cfg.beams.max(1);
    (0..n)
        .map(|k| {
            let t = if n == 1 { 0.0 } else { k as f32 / (n - 1) as f32 };
            (cfg.elevation_max_deg + (cfg.elevation_min_deg - cfg.elevation_max_deg) * t).to_radians()
        })
        .collect()
}

/// One LiDAR return: the point in the sensor frame, its beam and an intensity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LidarReturn {
    pub p: [f32; 3],
    /// Beam index, 0 = the top beam (the nuScenes `ring` field).
    pub beam: u32,
    /// Reflectance-like intensity in [0, 255] (albedo times the incidence cosine).
    pub intensity: f32,
}

/// One scan as sensor-frame returns in firing order (azimuth columns, then beams).
///
/// Beam directions are taken in the sensor frame (azimuth about its z from its x axis),
/// so the mount decides the axes of the written points.
pub fn scan_returns(world: &World, cfg: &LidarConfig, mount: &Mount, pose: &Pose, noise_key: u64) -> Vec<LidarReturn> {
    let origin_w = sensor_to_world(mount, [pose.x, pose.y], pose.yaw, [0.0; 3]);
    let origin = V3::new(origin_w[0] as f32, origin_w[1] as f32, origin_w[2] as f32);
    let elev = elevations(cfg);
    let steps = cfg.azimuth_steps as usize;
    let columns: Vec<Vec<LidarReturn>> = (0..steps)
        .into_par_iter()
        .map(|a| {
            let az = std::f64::consts::TAU * a as f64 / steps as f64;
            let (sa, ca) = az.sin_cos();
            let mut col = Vec::with_capacity(elev.len());
            for (b, &e) in elev.iter().enumerate() {
                let (se, ce) = f64::from(e).sin_cos();
                let dir_s = [ce * ca, ce * sa, se];
                let dw = sensor_dir_to_world(mount, pose.yaw, dir_s);
                let d = V3::new(dw[0] as f32, dw[1] as f32, dw[2] as f32);
                if let Some(hit) = world.trace(origin, d, cfg.max_range_m) {
                    let noise = hash_normal(&[noise_key, tag::LIDAR_NOISE, a as u64, b as u64]) as f32;
                    let r = hit.t + noise * cfg.range_noise_m;
                    if (MIN_RANGE_M..=cfg.max_range_m).contains(&r) {
                        let [cr, cg, cb] = hit.albedo.0;
                        let lum = (0.3 * cr + 0.59 * cg + 0.11 * cb).clamp(0.0, 1.0);
                        let cos = hit.n.dot(d).abs().clamp(0.0, 1.0);
                        col.push(LidarReturn {
                            p: [(dir_s[0] as f32) * r, (dir_s[1] as f32) * r, (dir_s[2] as f32) * r],
                            beam: b as u32,
                            intensity: (255.0 * lum * (0.25 + 0.75 * cos)).round(),
                        });
                    }
                }
            }
            col
        })
        .collect();
    columns.into_iter().flatten().collect()
}

/// One scan as velodyne-frame points (x forward, y left, z up), in firing order.
pub fn scan(world: &World, cfg: &LidarConfig, mount: &Mount, pose: &Pose, noise_key: u64) -> Vec<[f32; 3]> {
    scan_returns(world, cfg, mount, pose, noise_key).into_iter().map(|r| r.p).collect()
}

/// Keeps the first item (in order) of every voxel of its position; 0 keeps everything.
pub fn voxel_keep<T: Copy>(items: &[T], voxel_m: f32, pos: impl Fn(&T) -> [f32; 3]) -> Vec<T> {
    if voxel_m <= 0.0 {
        return items.to_vec();
    }
    let mut seen: HashSet<(i32, i32, i32)> = HashSet::with_capacity(items.len() / 2);
    let mut out = Vec::with_capacity(items.len() / 2);
    for it in items {
        let p = pos(it);
        let key = ((p[0] / voxel_m).floor() as i32, (p[1] / voxel_m).floor() as i32, (p[2] / voxel_m).floor() as i32);
        if seen.insert(key) {
            out.push(*it);
        }
    }
    out
}

/// Keeps the first point (in firing order) of every voxel; 0 keeps everything.
pub fn voxel_subsample(points: &[[f32; 3]], voxel_m: f32) -> Vec<[f32; 3]> {
    voxel_keep(points, voxel_m, |p| *p)
}

/// Little-endian float32 x y z intensity ring bytes (nuScenes `.pcd.bin`, N x 5).
pub fn to_bin5(returns: &[LidarReturn]) -> Vec<u8> {
    let mut out = Vec::with_capacity(returns.len() * 20);
    for r in returns {
        for c in [r.p[0], r.p[1], r.p[2], r.intensity, r.beam as f32] {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

/// Parses a nuScenes `.pcd.bin` of float32 x y z intensity ring (N x 5).
pub fn from_bin5(bytes: &[u8]) -> Option<Vec<[f32; 5]>> {
    if !bytes.chunks_exact(20).remainder().is_empty() {
        return None;
    }
    Some(
        bytes
            .chunks_exact(20)
            .map(|c| {
                let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
                [f(0), f(4), f(8), f(12), f(16)]
            })
            .collect(),
    )
}

/// Little-endian float32 x y z bytes.
pub fn to_bin(points: &[[f32; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * 12);
    for p in points {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

/// Parses a KITTI `.bin` of float32 x y z (N x 3).
pub fn from_bin(bytes: &[u8]) -> Option<Vec<[f32; 3]>> {
    if !bytes.chunks_exact(12).remainder().is_empty() {
        return None;
    }
    Some(
        bytes
            .chunks_exact(12)
            .map(|c| {
                let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
                [f(0), f(4), f(8)]
            })
            .collect(),
    )
}
