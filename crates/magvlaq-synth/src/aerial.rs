//! Aerial tiles: where they are (sampled along the trajectory with jitter) and how they
//! look (an orthographic satellite view with shadows, noise and misregistration; a flat
//! road map with outlines).

use rayon::prelude::*;

use crate::color::{roadmap, Rgb};
use crate::config::AerialConfig;
use crate::ground::GroundClass;
use crate::math::V3;
use crate::rng::{hash_keys, Rng};
use crate::world::World;

/// Web-Mercator ground resolution at the equator for zoom 0 (m/px).
const MERCATOR_EQUATOR_M_PER_PX: f64 = 156_543.033_92;
/// Height the orthographic satellite rays start from (m).
const SKY_Z_M: f32 = 300.0;
/// Satellite lighting: sky light and sun strength.
const SAT_AMBIENT: f32 = 0.45;
const SAT_SUN: f32 = 0.5;
/// Standard deviation of the per-tile colour cast.
const SAT_CAST: f64 = 0.025;

/// A tile to render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileSpec {
    /// Running index along the trajectory.
    pub index: usize,
    /// Centre in the local metric frame.
    pub x: f64,
    pub y: f64,
    /// Satellite content offset (m), the misregistration.
    pub shift: [f64; 2],
}

/// Ground resolution of a web-map zoom level at a latitude (m/px).
pub fn ground_resolution(lat_deg: f64, zoom: u32) -> f64 {
    MERCATOR_EQUATOR_M_PER_PX * lat_deg.to_radians().cos() / f64::from(1u32 << zoom.min(30))
}

/// Tile centres along the path between arc lengths `s_first` and `s_last`.
pub fn place_tiles(world: &World, cfg: &AerialConfig, s_first: f64, s_last: f64, rng: &mut Rng) -> Vec<TileSpec> {
    let mut tiles = Vec::new();
    let mut s = (s_first - rng.range(0.0, cfg.spacing_max_m)).max(0.0);
    while s <= s_last + cfg.spacing_min_m {
        let p = world.path.at(s);
        let jx = rng.normal() * cfg.jitter_m;
        let jy = rng.normal() * cfg.jitter_m;
        let shift = [rng.normal() * cfg.misregistration_m, rng.normal() * cfg.misregistration_m];
        tiles.push(TileSpec { index: tiles.len(), x: p.x + jx, y: p.y + jy, shift });
        s += rng.range(cfg.spacing_min_m, cfg.spacing_max_m);
    }
    tiles
}

fn pixel_to_world(tile: &TileSpec, px: u32, gsd: f64, i: usize, j: usize, shift: [f64; 2]) -> [f32; 2] {
    let half = f64::from(px) / 2.0;
    let x = tile.x + (i as f64 + 0.5 - half) * gsd + shift[0];
    let y = tile.y + (half - j as f64 - 0.5) * gsd + shift[1];
    [x as f32, y as f32]
}

/// The satellite tile (RGB8, north up).
pub fn render_satellite(world: &World, cfg: &AerialConfig, tile: &TileSpec, gsd: f64, noise_key: u64) -> Vec<u8> {
    let n = cfg.tile_px as usize;
    let mut cast = Rng::derive(&[noise_key, tile.index as u64, 0xCA57]);
    let tint = [
        1.0 + (cast.normal() * SAT_CAST) as f32,
        1.0 + (cast.normal() * SAT_CAST) as f32,
        1.0 + (cast.normal() * SAT_CAST) as f32,
    ];
    let mut img = vec![[0f32; 3]; n * n];
    img.par_chunks_mut(n).enumerate().for_each(|(j, row)| {
        for (i, px) in row.iter_mut().enumerate() {
            let p = pixel_to_world(tile, cfg.tile_px, gsd, i, j, tile.shift);
            let o = V3::new(p[0], p[1], SKY_Z_M);
            let d = V3::new(0.0, 0.0, -1.0);
            let c = match world.trace(o, d, SKY_Z_M * 2.0) {
                Some(s) => {
                    let lambert = s.n.dot(world.sun).max(0.0);
                    let shadow = lambert > 0.0 && world.occluded(s.p + s.n * 0.02, world.sun, world.shadow_ray_m);
                    let light = SAT_AMBIENT + if shadow { 0.0 } else { SAT_SUN * lambert };
                    s.albedo.scale(light)
                }
                None => Rgb::default(),
            };
            *px = c.0;
        }
    });
    // A light [1 2 1] blur: real imagery at this scale is soft.
    let blurred = blur121(&img, n);
    let mut out = vec![0u8; n * n * 3];
    for (k, c) in blurred.iter().enumerate() {
        let mut col = [0u8; 3];
        for ch in 0..3 {
            let noise = pixel_noise(noise_key, tile.index, k, ch) * cfg.pixel_noise;
            col[ch] = ((c[ch] * tint[ch] + noise).clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        }
        out[k * 3..k * 3 + 3].copy_from_slice(&col);
    }
    out
}

/// Zero-mean, unit-variance noise (sum of four uniforms) for a pixel channel.
fn pixel_noise(key: u64, tile: usize, pixel: usize, channel: usize) -> f32 {
    let h = hash_keys(&[key, tile as u64, pixel as u64, channel as u64]);
    let sum: u32 = (0..4).map(|k| ((h >> (16 * k)) & 0xFFFF) as u32).sum();
    // Four uniforms on [0, 1) have mean 2 and variance 1/3.
    (sum as f32 / 65536.0 - 2.0) * 3.0f32.sqrt()
}

fn blur121(img: &[[f32; 3]], n: usize) -> Vec<[f32; 3]> {
    let at = |v: &[[f32; 3]], i: isize, j: isize| {
        v[(j.clamp(0, n as isize - 1) as usize) * n + i.clamp(0, n as isize - 1) as usize]
    };
    let mut h = vec![[0f32; 3]; n * n];
    for j in 0..n as isize {
        for i in 0..n as isize {
            let (a, b, c) = (at(img, i - 1, j), at(img, i, j), at(img, i + 1, j));
            h[j as usize * n + i as usize] = [0, 1, 2].map(|k| 0.25 * a[k] + 0.5 * b[k] + 0.25 * c[k]);
        }
    }
    let mut v = vec![[0f32; 3]; n * n];
    for j in 0..n as isize {
        for i in 0..n as isize {
            let (a, b, c) = (at(&h, i, j - 1), at(&h, i, j), at(&h, i, j + 1));
            v[j as usize * n + i as usize] = [0, 1, 2].map(|k| 0.25 * a[k] + 0.5 * b[k] + 0.25 * c[k]);
        }
    }
    v
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MapLabel {
    Background,
    Sidewalk,
    Park,
    Road,
    MajorRoad,
    Building,
}

/// The road-map tile (RGB8, north up, exact registration).
pub fn render_roadmap(world: &World, cfg: &AerialConfig, tile: &TileSpec, gsd: f64) -> Vec<u8> {
    let n = cfg.tile_px as usize;
    let mut labels = vec![MapLabel::Background; n * n];
    labels.par_chunks_mut(n).enumerate().for_each(|(j, row)| {
        for (i, l) in row.iter_mut().enumerate() {
            let p = pixel_to_world(tile, cfg.tile_px, gsd, i, j, [0.0, 0.0]);
            *l = if world.building_at(p) {
                MapLabel::Building
            } else {
                match world.ground_class(p) {
                    GroundClass::Road { major: true } | GroundClass::Marking { major: true } => MapLabel::MajorRoad,
                    GroundClass::Road { .. } | GroundClass::Marking { .. } => MapLabel::Road,
                    GroundClass::Curb | GroundClass::Sidewalk => MapLabel::Sidewalk,
                    GroundClass::Park => MapLabel::Park,
                    GroundClass::Lot(_) | GroundClass::Meadow => MapLabel::Background,
                }
            };
        }
    });
    let mut out = vec![0u8; n * n * 3];
    let get = |i: isize, j: isize| -> Option<MapLabel> {
        if i < 0 || j < 0 || i >= n as isize || j >= n as isize {
            None
        } else {
            Some(labels[j as usize * n + i as usize])
        }
    };
    for j in 0..n {
        for i in 0..n {
            let l = labels[j * n + i];
            let edge = |same: &dyn Fn(MapLabel) -> bool| {
                [(-1isize, 0isize), (1, 0), (0, -1), (0, 1)]
                    .iter()
                    .any(|(di, dj)| get(i as isize + di, j as isize + dj).is_some_and(|m| !same(m)))
            };
            let c = match l {
                MapLabel::Building if edge(&|m| m == MapLabel::Building) => roadmap::BUILDING_OUTLINE,
                MapLabel::Building => roadmap::BUILDING,
                MapLabel::Road | MapLabel::MajorRoad
                    if edge(&|m| matches!(m, MapLabel::Road | MapLabel::MajorRoad)) =>
                {
                    roadmap::ROAD_CASING
                }
                MapLabel::Road => roadmap::ROAD,
                MapLabel::MajorRoad => roadmap::MAJOR_ROAD,
                MapLabel::Sidewalk => roadmap::SIDEWALK,
                MapLabel::Park => roadmap::PARK,
                MapLabel::Background => roadmap::BACKGROUND,
            };
            out[(j * n + i) * 3..(j * n + i) * 3 + 3].copy_from_slice(&c);
        }
    }
    out
}
