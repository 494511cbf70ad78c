//! City blocks on the street grid: buildings along the block edges (styles with
//! correlated facade and roof colours), parks, street trees and parked cars.

use crate::color::{Rgb, CAR_PAINTS, STYLES};
use crate::config::CityConfig;
use crate::math::{v2, V3};
use crate::raycast::{Prim, PrimKind, Shape};
use crate::rng::Rng;
use crate::roads::{point_in_convex, RoadNet};

/// Storey height (m).
pub const STOREY_M: f32 = 3.2;
/// Building frontage range (m).
const FRONTAGE_M: (f32, f32) = (8.0, 24.0);
/// Building depth range (m).
const DEPTH_M: (f32, f32) = (8.0, 18.0);
/// Slot length of a parked car (m).
const CAR_SLOT_M: f32 = 6.5;
/// Street tree spacing range (m).
const TREE_STEP_M: (f32, f32) = (7.0, 12.0);
/// Park tree density (trees per square metre).
const PARK_TREE_DENSITY: f32 = 1.0 / 110.0;
/// Footprint samples per side for the street clearance check.
const FOOTPRINT_SAMPLES: usize = 5;

/// Per-block attributes.
#[derive(Debug, Clone)]
pub struct Block {
    pub park: bool,
    /// Index into [`STYLES`].
    pub style: usize,
    /// Ground of the block's interior: 0 grass, 1 paving, 2 gravel.
    pub lot: u8,
    pub populated: bool,
}

/// A building footprint (for maps and tests).
#[derive(Debug, Clone, Copy)]
pub struct Building {
    pub c: [f32; 2],
    pub half: [f32; 2],
    pub yaw: f32,
    pub height: f32,
    pub block: usize,
}

impl Building {
    fn corners(&self) -> [[f32; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let ax = [c * self.half[0], s * self.half[0]];
        let ay = [-s * self.half[1], c * self.half[1]];
        [
            v2::sub(v2::sub(self.c, ax), ay),
            v2::sub(v2::add(self.c, ax), ay),
            v2::add(v2::add(self.c, ax), ay),
            v2::add(v2::sub(self.c, ax), ay),
        ]
    }

    /// Whether a point lies in the footprint.
    pub fn contains(&self, p: [f32; 2]) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let d = v2::sub(p, self.c);
        let lx = c * d[0] + s * d[1];
        let ly = -s * d[0] + c * d[1];
        lx.abs() <= self.half[0] && ly.abs() <= self.half[1]
    }
}

fn overlaps(a: &Building, b: &Building, gap: f32) -> bool {
    // Separating-axis test of two rectangles, each shrunk by `gap` / 2.
    let ca = a.corners();
    let cb = b.corners();
    for yaw in [a.yaw, b.yaw] {
        let (s, c) = yaw.sin_cos();
        for axis in [[c, s], [-s, c]] {
            let proj = |pts: &[[f32; 2]; 4]| {
                pts.iter().fold((f32::MAX, f32::MIN), |(lo, hi), p| {
                    let d = v2::dot(*p, axis);
                    (lo.min(d), hi.max(d))
                })
            };
            let (a0, a1) = proj(&ca);
            let (b0, b1) = proj(&cb);
            if a1 - gap < b0 || b1 - gap < a0 {
                return false;
            }
        }
    }
    true
}

/// The populated city.
#[derive(Debug, Clone, Default)]
pub struct City {
    pub blocks: Vec<Block>,
    pub buildings: Vec<Building>,
    pub prims: Vec<Prim>,
}

fn rgb(c: [u8; 3]) -> Rgb {
    Rgb::from_u8(c[0], c[1], c[2])
}

fn jitter(rng: &mut Rng, c: Rgb, amount: f32) -> Rgb {
    let l = rng.range_f32(-amount, amount);
    c.offset([
        l + rng.range_f32(-amount, amount) * 0.3,
        l + rng.range_f32(-amount, amount) * 0.3,
        l + rng.range_f32(-amount, amount) * 0.3,
    ])
}

/// Builds the city around a route; `route_dist` gives a point's distance to the route.
pub fn populate(cfg: &CityConfig, net: &RoadNet, route_dist: &dyn Fn([f32; 2]) -> f32, rng: &mut Rng) -> City {
    let cells = net.n.saturating_sub(1);
    let mut city = City::default();
    let centre_scale = (cells as f32 * cfg.block_size_m / 2.0).max(1.0);
    for j in 0..cells {
        for i in 0..cells {
            let corners = net.block_corners(i, j);
            let centroid = v2::scale(corners.iter().fold([0.0, 0.0], |a, c| v2::add(a, *c)), 0.25);
            // Modern, taller blocks near the city centre; old town and pastel outside.
            let central = 1.0 - (v2::len(centroid) / centre_scale).min(1.0);
            let style = if rng.chance(f64::from(0.2 + 0.5 * central)) { 2 } else { [0usize, 1, 3][rng.below(3)] };
            let park = rng.chance(cfg.park_fraction);
            let lot = rng.below(3) as u8;
            let populated = route_dist(centroid) < cfg.populate_radius_m + cfg.block_size_m * 0.75;
            city.blocks.push(Block { park, style, lot, populated });
        }
    }
    for j in 0..cells {
        for i in 0..cells {
            let b = j * cells + i;
            // Always draw the block's random numbers, populated or not, so areas do not
            // change with the route.
            let mut brng = Rng::derive(&[rng.next_u64(), b as u64]);
            if !city.blocks[b].populated {
                continue;
            }
            if city.blocks[b].park {
                park_trees(cfg, net, (i, j), &mut brng, &mut city.prims);
            } else {
                block_buildings(cfg, net, (i, j), b, &mut brng, &mut city);
            }
        }
    }
    for r in 0..net.roads.len() {
        let mut rrng = Rng::derive(&[rng.next_u64(), r as u64]);
        let road = &net.roads[r];
        let mid = v2::scale(v2::add(net.nodes[road.a], net.nodes[road.b]), 0.5);
        let len = v2::dist(net.nodes[road.a], net.nodes[road.b]);
        if route_dist(mid) > cfg.populate_radius_m + len / 2.0 {
            continue;
        }
        street_furniture(cfg, net, r, &mut rrng, &mut city.prims);
    }
    city
}

fn block_buildings(cfg: &CityConfig, net: &RoadNet, (i, j): (usize, usize), b: usize, rng: &mut Rng, city: &mut City) {
    let corners = net.block_corners(i, j);
    let style = &STYLES[city.blocks[b].style.min(STYLES.len() - 1)];
    let facade_base = rgb(*rng.pick(style.facades).unwrap_or(&[200, 200, 200]));
    let roof_base = rgb(*rng.pick(style.roofs).unwrap_or(&[120, 120, 120]));
    let base_storeys = rng.range(f64::from(style.storeys.0), f64::from(style.storeys.1) + 1.0) as f32;
    let first = city.buildings.len();
    let edge_offset = cfg.road_width_m / 2.0 + cfg.sidewalk_m;
    for k in 0..4 {
        let a = corners[k];
        let bpt = corners[(k + 1) % 4];
        let side = v2::sub(bpt, a);
        let side_len = v2::len(side);
        let dir = v2::normalized(side);
        let inward = v2::left(dir);
        let yaw = dir[1].atan2(dir[0]);
        let mut t = edge_offset + rng.range_f32(0.0, 3.0);
        while t < side_len - edge_offset {
            let w = rng.range_f32(FRONTAGE_M.0, FRONTAGE_M.1);
            let depth = rng.range_f32(DEPTH_M.0, DEPTH_M.1);
            let setback = if rng.chance(0.6) { rng.range_f32(0.0, 0.8) } else { rng.range_f32(1.0, 4.0) };
            let gap = if rng.chance(0.55) { 0.05 } else { rng.range_f32(1.5, 6.0) };
            let storeys = (base_storeys * rng.range_f32(0.7, 1.4)).round().max(1.0);
            let height = (storeys * STOREY_M + rng.range_f32(0.3, 1.2))
                .clamp(cfg.min_building_height_m, cfg.max_building_height_m);
            let c = v2::add(
                v2::add(a, v2::scale(dir, t + w / 2.0)),
                v2::scale(inward, edge_offset + setback + depth / 2.0),
            );
            let candidate = Building { c, half: [w / 2.0, depth / 2.0], yaw, height, block: b };
            t += w + gap;
            if !fits(net, &corners, &candidate) || city.buildings[first..].iter().any(|o| overlaps(o, &candidate, 0.1))
            {
                continue;
            }
            let facade = jitter(rng, facade_base, 0.05);
            let roof = jitter(rng, roof_base, 0.04);
            let id = city.buildings.len() as u32;
            let (s, co) = yaw.sin_cos();
            city.prims.push(Prim {
                shape: Shape::Box { c, half: candidate.half, cos: co, sin: s, z0: 0.0, z1: height },
                kind: PrimKind::Building,
                albedo: facade,
                roof,
                id,
                windows: 1 + (rng.next_u64() % 1000) as u32,
            });
            // Roof structures (stairwells, plant) for the satellite view.
            if rng.chance(0.45) {
                let hw = rng.range_f32(0.8, 2.5).min(candidate.half[0] * 0.5);
                let hd = rng.range_f32(0.8, 2.5).min(candidate.half[1] * 0.5);
                let ox = rng.range_f32(-candidate.half[0] + hw, candidate.half[0] - hw);
                let oy = rng.range_f32(-candidate.half[1] + hd, candidate.half[1] - hd);
                let pc = [c[0] + co * ox - s * oy, c[1] + s * ox + co * oy];
                city.prims.push(Prim {
                    shape: Shape::Box {
                        c: pc,
                        half: [hw, hd],
                        cos: co,
                        sin: s,
                        z0: height - 0.1,
                        z1: height + rng.range_f32(1.0, 3.0),
                    },
                    kind: PrimKind::Building,
                    albedo: facade.scale(0.9),
                    roof: roof.scale(0.75),
                    id,
                    windows: 0,
                });
            }
            city.buildings.push(candidate);
        }
    }
}

fn fits(net: &RoadNet, block: &[[f32; 2]; 4], b: &Building) -> bool {
    let (s, c) = b.yaw.sin_cos();
    let n = FOOTPRINT_SAMPLES;
    for iy in 0..n {
        for ix in 0..n {
            let fx = (ix as f32 / (n - 1) as f32 * 2.0 - 1.0) * b.half[0];
            let fy = (iy as f32 / (n - 1) as f32 * 2.0 - 1.0) * b.half[1];
            let p = [b.c[0] + c * fx - s * fy, b.c[1] + s * fx + c * fy];
            if !point_in_convex(block, p) || net.clearance(p) < net.sidewalk + 0.2 {
                return false;
            }
        }
    }
    true
}

fn tree(pos: [f32; 2], rng: &mut Rng, id: u32, out: &mut Vec<Prim>) {
    let trunk_h = rng.range_f32(1.8, 3.2);
    let r_xy = rng.range_f32(1.6, 3.2);
    let r_z = r_xy * rng.range_f32(0.9, 1.3);
    let leaf = Rgb::new(rng.range_f32(0.16, 0.26), rng.range_f32(0.30, 0.42), rng.range_f32(0.10, 0.16));
    out.push(Prim {
        shape: Shape::Cylinder { c: pos, r: rng.range_f32(0.14, 0.24), z0: 0.0, z1: trunk_h + r_z * 0.5 },
        kind: PrimKind::Trunk,
        albedo: Rgb::new(0.30, 0.22, 0.15),
        roof: Rgb::new(0.30, 0.22, 0.15),
        id,
        windows: 0,
    });
    out.push(Prim {
        shape: Shape::Ellipsoid { c: V3::new(pos[0], pos[1], trunk_h + r_z * 0.8), r_xy, r_z },
        kind: PrimKind::Foliage,
        albedo: leaf,
        roof: leaf,
        id,
        windows: 0,
    });
}

fn park_trees(cfg: &CityConfig, net: &RoadNet, (i, j): (usize, usize), rng: &mut Rng, out: &mut Vec<Prim>) {
    let corners = net.block_corners(i, j);
    let area = cfg.block_size_m * cfg.block_size_m;
    let count = (area * PARK_TREE_DENSITY) as usize;
    let mut placed: Vec<[f32; 2]> = Vec::new();
    for _ in 0..count * 3 {
        if placed.len() >= count {
            break;
        }
        let (u, v) = (rng.range_f32(0.0, 1.0), rng.range_f32(0.0, 1.0));
        let bottom = v2::add(corners[0], v2::scale(v2::sub(corners[1], corners[0]), u));
        let top = v2::add(corners[3], v2::scale(v2::sub(corners[2], corners[3]), u));
        let p = v2::add(bottom, v2::scale(v2::sub(top, bottom), v));
        if net.clearance(p) < net.sidewalk + 2.5 || placed.iter().any(|q| v2::dist(*q, p) < 4.5) {
            continue;
        }
        placed.push(p);
        tree(p, rng, out.len() as u32, out);
    }
}

fn street_furniture(cfg: &CityConfig, net: &RoadNet, r: usize, rng: &mut Rng, out: &mut Vec<Prim>) {
    let road = &net.roads[r];
    let a = net.nodes[road.a];
    let b = net.nodes[road.b];
    let len = v2::dist(a, b);
    let dir = v2::normalized(v2::sub(b, a));
    let left = v2::left(dir);
    let yaw = dir[1].atan2(dir[0]);
    let keep_clear = net.reach + 4.0;
    for side in [1.0f32, -1.0] {
        // Parked cars in the parking strip.
        let mut t = keep_clear + rng.range_f32(0.0, CAR_SLOT_M);
        while t < len - keep_clear {
            if rng.chance(cfg.parked_car_prob) {
                let lateral = side * (road.half_width - 1.15);
                let p = v2::add(v2::add(a, v2::scale(dir, t)), v2::scale(left, lateral));
                if net.nearest(p).is_some_and(|q| q.edge == r) {
                    car(p, yaw + if rng.chance(0.5) { 0.0 } else { std::f32::consts::PI }, rng, out);
                }
            }
            t += CAR_SLOT_M + rng.range_f32(-0.3, 0.8);
        }
        // Trees on the outer edge of the sidewalk.
        let mut t = keep_clear + rng.range_f32(0.0, TREE_STEP_M.1);
        let lateral = side * (road.half_width + net.sidewalk - 0.8);
        while t < len - keep_clear {
            if rng.chance(cfg.street_tree_prob) {
                let p = v2::add(v2::add(a, v2::scale(dir, t)), v2::scale(left, lateral));
                if net.clearance(p) > 0.5 {
                    tree(p, rng, out.len() as u32, out);
                }
            }
            t += rng.range_f32(TREE_STEP_M.0, TREE_STEP_M.1);
        }
    }
}

fn car(p: [f32; 2], yaw: f32, rng: &mut Rng, out: &mut Vec<Prim>) {
    let length = rng.range_f32(3.9, 4.9);
    let width = rng.range_f32(1.7, 1.9);
    let paint = rgb(*rng.pick(CAR_PAINTS).unwrap_or(&[128, 128, 128]));
    let (s, c) = yaw.sin_cos();
    let id = out.len() as u32;
    out.push(Prim {
        shape: Shape::Box { c: p, half: [length / 2.0, width / 2.0], cos: c, sin: s, z0: 0.2, z1: 0.95 },
        kind: PrimKind::CarBody,
        albedo: paint,
        roof: paint,
        id,
        windows: 0,
    });
    let cabin_len = length * rng.range_f32(0.45, 0.6);
    let shift = -length * 0.06;
    out.push(Prim {
        shape: Shape::Box {
            c: [p[0] + c * shift, p[1] + s * shift],
            half: [cabin_len / 2.0, width / 2.0 - 0.08],
            cos: c,
            sin: s,
            z0: 0.9,
            z1: rng.range_f32(1.4, 1.55),
        },
        kind: PrimKind::CarCabin,
        albedo: Rgb::new(0.12, 0.14, 0.17),
        roof: paint,
        id,
        windows: 0,
    });
}
