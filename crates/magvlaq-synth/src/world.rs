//! One sequence's world: streets, city, the primitives' BVH, the sun, and surface
//! queries (ray casts with materials) shared by every sensor.

use crate::bvh::Bvh;
use crate::city::{self, Building, City};
use crate::color::Rgb;
use crate::config::SynthConfig;
use crate::error::SynthError;
use crate::ground::{self, GroundClass};
use crate::math::{v2, V3};
use crate::noise;
use crate::raycast::{Prim, PrimKind, Shape};
use crate::rng::{tag, Rng};
use crate::roads::RoadNet;
use crate::trajectory::{self, Path, Pose};

/// Distance of the first frame from the start of the path (m).
pub const START_MARGIN_M: f64 = 12.0;
/// Route points are taken every this many metres for the populate distance (m).
const ROUTE_PROBE_M: f64 = 5.0;
/// Extra length of shadow rays beyond the geometric bound (m).
const SHADOW_MARGIN_M: f32 = 2.0;
/// Minimum grid size (intersections per side).
const MIN_GRID: usize = 4;
/// Maximum grid size.
const MAX_GRID: usize = 60;

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HitKind {
    Ground,
    Facade,
    Roof,
    Trunk,
    Foliage,
    Car,
}

/// A surface hit with its material.
#[derive(Debug, Clone, Copy)]
pub struct Surface {
    pub t: f32,
    pub p: V3,
    pub n: V3,
    pub kind: HitKind,
    pub albedo: Rgb,
    /// For ground hits, the ground class.
    pub ground: Option<GroundClass>,
}

/// One sequence's world.
#[derive(Debug, Clone)]
pub struct World {
    pub net: RoadNet,
    pub city: City,
    pub bvh: Bvh,
    pub path: Path,
    pub poses: Vec<Pose>,
    /// Unit vector towards the sun.
    pub sun: V3,
    /// Longest shadow any object can cast (m): shadow rays stop there.
    pub shadow_ray_m: f32,
    pub texture_seed: u64,
}

impl World {
    /// Builds sequence `seq` of a config: streets, route, frames, city.
    pub fn build(cfg: &SynthConfig, seq: usize) -> Result<Self, SynthError> {
        let seq_seed = crate::rng::hash_keys(&[cfg.seed, tag::SEQUENCE, seq as u64]);
        let needed = trajectory::needed_length(&cfg.trajectory, cfg.frames_per_sequence, START_MARGIN_M);
        let edges_needed = needed / f64::from(cfg.city.block_size_m);
        let n = ((edges_needed.sqrt().ceil() as usize) + 3).clamp(MIN_GRID, MAX_GRID);
        let net = RoadNet::generate(&cfg.city, n, &mut Rng::derive(&[seq_seed, tag::ROADS]));
        let route = trajectory::plan_route(&net, needed, &mut Rng::derive(&[seq_seed, tag::ROUTE]))?;
        let path = trajectory::build_path(&net, &route, &cfg.trajectory);
        let poses = trajectory::sample_frames(
            &path,
            &cfg.trajectory,
            cfg.frames_per_sequence,
            START_MARGIN_M,
            &mut Rng::derive(&[seq_seed, tag::FRAMES]),
        );
        let probes: Vec<[f32; 2]> = {
            let steps = (path.length() / ROUTE_PROBE_M).ceil() as usize;
            (0..=steps)
                .map(|k| {
                    let p = path.at(k as f64 * ROUTE_PROBE_M);
                    [p.x as f32, p.y as f32]
                })
                .collect()
        };
        let route_dist = |p: [f32; 2]| probes.iter().map(|q| v2::dist(*q, p)).fold(f32::MAX, f32::min);
        let city = city::populate(&cfg.city, &net, &route_dist, &mut Rng::derive(&[seq_seed, tag::CITY]));
        let bvh = Bvh::build(city.prims.clone());
        let mut light = Rng::derive(&[seq_seed, tag::LIGHT]);
        let azimuth = light.range(0.0, std::f64::consts::TAU);
        let elevation = light.range(35.0f64.to_radians(), 60.0f64.to_radians());
        let sun = V3::new(
            (elevation.cos() * azimuth.cos()) as f32,
            (elevation.cos() * azimuth.sin()) as f32,
            elevation.sin() as f32,
        );
        let tallest = bvh.prims.iter().map(|p| p.shape.bounds().1.z).fold(1.0f32, f32::max);
        let shadow_ray_m = tallest / sun.z.max(0.1) + SHADOW_MARGIN_M;
        Ok(Self {
            net,
            city,
            bvh,
            path,
            poses,
            sun,
            shadow_ray_m,
            texture_seed: crate::rng::hash_keys(&[seq_seed, tag::TEXTURE]),
        })
    }

    /// The building footprints.
    pub fn buildings(&self) -> &[Building] {
        &self.city.buildings
    }

    /// The nearest surface along a ray (ground plane included) before `tmax`.
    pub fn trace(&self, o: V3, d: V3, tmax: f32) -> Option<Surface> {
        let ground_t = if d.z < -1e-6 && o.z > 0.0 { -o.z / d.z } else { f32::INFINITY };
        let limit = tmax.min(ground_t);
        if let Some((i, h)) = self.bvh.intersect(o, d, limit, |_| true) {
            let prim = &self.bvh.prims[i];
            let p = o + d * h.t;
            let (kind, albedo) = self.material(prim, &h, p);
            return Some(Surface { t: h.t, p, n: h.normal, kind, albedo, ground: None });
        }
        if ground_t < tmax {
            let p = o + d * ground_t;
            let (class, q) = ground::classify(&self.net, &self.city.blocks, [p.x, p.y]);
            let albedo = ground::albedo(self.texture_seed, class, q, [p.x, p.y]);
            return Some(Surface {
                t: ground_t,
                p: V3::new(p.x, p.y, 0.0),
                n: V3::new(0.0, 0.0, 1.0),
                kind: HitKind::Ground,
                albedo,
                ground: Some(class),
            });
        }
        None
    }

    /// Whether the segment from `o` along `d` (unit) for `tmax` is blocked by a primitive.
    pub fn occluded(&self, o: V3, d: V3, tmax: f32) -> bool {
        self.bvh.occluded(o, d, tmax, |_| true)
    }

    /// Whether a building covers ground point `p` (roof seen from above).
    pub fn building_at(&self, p: [f32; 2]) -> bool {
        let o = V3::new(p[0], p[1], 1000.0);
        self.bvh.occluded(o, V3::new(0.0, 0.0, -1.0), 2000.0, |prim| prim.kind == PrimKind::Building)
    }

    /// The ground class at a point (ignoring objects).
    pub fn ground_class(&self, p: [f32; 2]) -> GroundClass {
        ground::classify(&self.net, &self.city.blocks, p).0
    }

    fn material(&self, prim: &Prim, h: &crate::raycast::PrimHit, p: V3) -> (HitKind, Rgb) {
        match prim.kind {
            PrimKind::Building => {
                if h.normal.z > 0.5 {
                    let n = noise::fbm(self.texture_seed ^ 0x71, p.x * 0.8, p.y * 0.8, 3);
                    let mut c = prim.roof.scale(0.88 + 0.24 * n);
                    if let Shape::Box { half, .. } = prim.shape {
                        let edge = (half[0] - h.local[0].abs()).min(half[1] - h.local[1].abs());
                        if edge < 0.35 {
                            c = c.scale(1.25);
                        }
                    }
                    (HitKind::Roof, c)
                } else {
                    (HitKind::Facade, facade(prim, h, p))
                }
            }
            PrimKind::Trunk => (HitKind::Trunk, prim.albedo),
            PrimKind::Foliage => {
                let n = noise::fbm(self.texture_seed ^ 0x83, p.x * 1.3 + p.z, p.y * 1.3 - p.z, 3);
                (HitKind::Foliage, prim.albedo.scale(0.7 + 0.6 * n))
            }
            PrimKind::CarBody => (HitKind::Car, prim.albedo),
            PrimKind::CarCabin => (HitKind::Car, if h.normal.z > 0.5 { prim.roof } else { prim.albedo }),
        }
    }
}

/// Window grid on a facade.
fn facade(prim: &Prim, h: &crate::raycast::PrimHit, p: V3) -> Rgb {
    if prim.windows == 0 {
        return prim.albedo;
    }
    let u = if h.face == 0 { h.local[1] } else { h.local[0] };
    let spacing = 2.4 + (prim.windows % 8) as f32 * 0.15;
    let storey = p.z / city::STOREY_M;
    let floor = storey.floor();
    let fz = storey - floor;
    let fu = (u / spacing).rem_euclid(1.0);
    let column = (u / spacing).floor() as i64;
    let shop = matches!(prim.windows % 3, 0);
    let is_window = if floor < 1.0 {
        if shop {
            fz > 0.12 && fz < 0.82 && fu > 0.06 && fu < 0.94
        } else {
            fz > 0.3 && fz < 0.75 && fu > 0.28 && fu < 0.72
        }
    } else {
        fz > 0.3 && fz < 0.78 && fu > 0.22 && fu < 0.78
    };
    if is_window {
        let lit = noise::cell(u64::from(prim.windows), column, floor as i64);
        Rgb::new(0.14, 0.17, 0.22).scale(0.8 + 0.7 * lit)
    } else if fz < 0.06 && floor >= 1.0 {
        // Storey band.
        prim.albedo.scale(0.85)
    } else {
        prim.albedo
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::presets::Preset;

    #[test]
    fn the_car_drives_on_free_carriageway() {
        let cfg = SynthConfig::preset(Preset::Tiny, 4);
        for seq in 0..cfg.sequences {
            let w = World::build(&cfg, seq).expect("world");
            assert_eq!(w.poses.len(), cfg.frames_per_sequence);
            assert!(!w.buildings().is_empty());
            for p in &w.poses {
                let xy = [p.x as f32, p.y as f32];
                assert!(w.ground_class(xy).is_road(), "pose off the road at {xy:?}");
                assert!(!w.building_at(xy));
                // Nothing within a car's half width at sensor height.
                for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
                    let o = V3::new(xy[0] + dx, xy[1] + dy, 5.0);
                    let hit = w.trace(o, V3::new(0.0, 0.0, -1.0), 10.0).expect("ground below");
                    assert_eq!(hit.kind, HitKind::Ground, "an object stands on the driving lane at {xy:?}");
                }
            }
        }
    }

    #[test]
    fn bad_configs_are_refused() {
        let mut cfg = SynthConfig::preset(Preset::Tiny, 0);
        cfg.frames_per_sequence = 1;
        assert!(cfg.validate().is_err());
        let mut cfg = SynthConfig::preset(Preset::Tiny, 0);
        cfg.city.block_size_m = 20.0;
        assert!(matches!(cfg.validate(), Err(SynthError::BadConfig { field: "city.block_size_m", .. })));
        let mut cfg = SynthConfig::preset(Preset::Tiny, 0);
        cfg.lidar.elevation_min_deg = 5.0;
        assert!(cfg.validate().is_err());
        let mut cfg = SynthConfig::preset(Preset::Tiny, 0);
        cfg.trajectory.frame_spacing_m = f64::NAN;
        assert!(cfg.validate().is_err());
        assert!(SynthConfig::preset(Preset::Medium, 0).validate().is_ok());
        assert!(SynthConfig::preset(Preset::Demo, 0).validate().is_ok());
    }
}
