//! The road network: a jittered grid of streets, a few diagonal avenues through grid
//! nodes, and a spatial hash for nearest-street queries.

use crate::config::CityConfig;
use crate::math::v2;
use crate::rng::Rng;

/// Cell size of the street hash (m).
const HASH_CELL_M: f32 = 16.0;

/// One street between two intersections.
#[derive(Debug, Clone)]
pub struct Road {
    pub a: usize,
    pub b: usize,
    /// Half of the carriageway width (m).
    pub half_width: f32,
    /// A diagonal avenue (drawn as a major road on the map).
    pub major: bool,
}

/// The nearest street to a point.
#[derive(Debug, Clone, Copy)]
pub struct RoadQuery {
    pub edge: usize,
    /// Distance to the street axis (m).
    pub dist: f32,
    /// Signed distance (positive on the left of a -> b).
    pub signed: f32,
    /// Distance along the street from node a (m, clamped to the segment).
    pub along: f32,
    /// Street length (m).
    pub len: f32,
    /// Distance to the nearer end node (m).
    pub node_dist: f32,
    pub half_width: f32,
}

/// The street graph.
#[derive(Debug, Clone)]
pub struct RoadNet {
    /// Intersections per side of the grid.
    pub n: usize,
    pub nodes: Vec<[f32; 2]>,
    pub roads: Vec<Road>,
    /// Road ids touching each node.
    pub adjacency: Vec<Vec<usize>>,
    /// Widest half carriageway plus sidewalk (m): how far a street's influence reaches.
    pub reach: f32,
    pub sidewalk: f32,
    hash_origin: [f32; 2],
    hash_dims: [usize; 2],
    hash: Vec<Vec<u32>>,
}

impl RoadNet {
    /// A jittered `n x n` grid of intersections with spacing `block_size_m`, centred on 0.
    pub fn generate(cfg: &CityConfig, n: usize, rng: &mut Rng) -> Self {
        let n = n.max(2);
        let half = (n - 1) as f32 * cfg.block_size_m / 2.0;
        let mut nodes = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                let jx = rng.range_f32(-cfg.node_jitter_m, cfg.node_jitter_m);
                let jy = rng.range_f32(-cfg.node_jitter_m, cfg.node_jitter_m);
                nodes.push([i as f32 * cfg.block_size_m - half + jx, j as f32 * cfg.block_size_m - half + jy]);
            }
        }
        let id = |i: usize, j: usize| j * n + i;
        let hw = cfg.road_width_m / 2.0;
        let mut roads = Vec::new();
        let mut degree = vec![0usize; n * n];
        let mut candidates = Vec::new();
        for j in 0..n {
            for i in 0..n {
                if i + 1 < n {
                    candidates.push((id(i, j), id(i + 1, j), j == 0 || j == n - 1));
                }
                if j + 1 < n {
                    candidates.push((id(i, j), id(i, j + 1), i == 0 || i == n - 1));
                }
            }
        }
        for &(a, b, _) in &candidates {
            degree[a] += 1;
            degree[b] += 1;
        }
        for (a, b, border) in candidates {
            // Inner streets may be missing; both ends keep at least three streets so the
            // network has no dead ends.
            let drop = !border && degree[a] > 3 && degree[b] > 3 && rng.chance(cfg.missing_street_prob);
            if drop {
                degree[a] -= 1;
                degree[b] -= 1;
            } else {
                roads.push(Road { a, b, half_width: hw, major: false });
            }
        }
        // Diagonal avenues run node to node through the block cells, one per cell, so they
        // only meet other streets at intersections.
        let mut cell_used = vec![false; (n - 1) * (n - 1)];
        let ahw = cfg.avenue_width_m / 2.0;
        for _ in 0..cfg.diagonal_roads {
            let rising = rng.chance(0.5);
            let start = rng.below(n.saturating_sub(2).max(1));
            let (mut i, mut j) = if rng.chance(0.5) { (start, 0usize) } else { (0usize, start) };
            let mut path = Vec::new();
            while i + 1 < n && j + 1 < n {
                // The cell the avenue crosses (a falling avenue mirrors rows).
                let row = if rising { j } else { n - 2 - j };
                let cell = row * (n - 1) + i;
                if cell_used[cell] {
                    break;
                }
                path.push((i, j, cell));
                i += 1;
                j += 1;
            }
            if path.len() < 2 {
                continue;
            }
            for (i, j, cell) in path {
                cell_used[cell] = true;
                // A rising avenue goes (i, j) -> (i+1, j+1); a falling one mirrors in y.
                let (a, b) =
                    if rising { (id(i, j), id(i + 1, j + 1)) } else { (id(i, n - 1 - j), id(i + 1, n - 2 - j)) };
                roads.push(Road { a, b, half_width: ahw, major: true });
            }
        }
        let mut adjacency = vec![Vec::new(); n * n];
        for (r, road) in roads.iter().enumerate() {
            adjacency[road.a].push(r);
            adjacency[road.b].push(r);
        }
        let reach = hw.max(ahw) + cfg.sidewalk_m;
        let mut net = Self {
            n,
            nodes,
            roads,
            adjacency,
            reach,
            sidewalk: cfg.sidewalk_m,
            hash_origin: [0.0; 2],
            hash_dims: [0; 2],
            hash: Vec::new(),
        };
        net.build_hash();
        net
    }

    fn build_hash(&mut self) {
        let margin = self.reach + HASH_CELL_M * 2.0;
        let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
        for p in &self.nodes {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let origin = [lo[0] - margin, lo[1] - margin];
        let dims = [
            ((hi[0] - lo[0] + 2.0 * margin) / HASH_CELL_M).ceil() as usize + 1,
            ((hi[1] - lo[1] + 2.0 * margin) / HASH_CELL_M).ceil() as usize + 1,
        ];
        let mut hash = vec![Vec::new(); dims[0] * dims[1]];
        for (r, road) in self.roads.iter().enumerate() {
            let pa = self.nodes[road.a];
            let pb = self.nodes[road.b];
            let len = v2::dist(pa, pb).max(1e-3);
            let steps = (len / (HASH_CELL_M * 0.25)).ceil() as usize + 1;
            let ext = road.half_width + self.sidewalk + 1.0;
            let cells = (ext / HASH_CELL_M).ceil() as i64 + 1;
            for s in 0..=steps {
                let t = s as f32 / steps as f32;
                let p = [pa[0] + (pb[0] - pa[0]) * t, pa[1] + (pb[1] - pa[1]) * t];
                let cx = ((p[0] - origin[0]) / HASH_CELL_M).floor() as i64;
                let cy = ((p[1] - origin[1]) / HASH_CELL_M).floor() as i64;
                for dy in -cells..=cells {
                    for dx in -cells..=cells {
                        let (x, y) = (cx + dx, cy + dy);
                        if x < 0 || y < 0 || x as usize >= dims[0] || y as usize >= dims[1] {
                            continue;
                        }
                        let slot = &mut hash[y as usize * dims[0] + x as usize];
                        if slot.last() != Some(&(r as u32)) && !slot.contains(&(r as u32)) {
                            slot.push(r as u32);
                        }
                    }
                }
            }
        }
        self.hash_origin = origin;
        self.hash_dims = dims;
        self.hash = hash;
    }

    /// Node index of grid position (i, j).
    pub fn node_id(&self, i: usize, j: usize) -> usize {
        j * self.n + i
    }

    /// The four corner intersections of block cell (i, j), counter-clockwise.
    pub fn block_corners(&self, i: usize, j: usize) -> [[f32; 2]; 4] {
        [
            self.nodes[self.node_id(i, j)],
            self.nodes[self.node_id(i + 1, j)],
            self.nodes[self.node_id(i + 1, j + 1)],
            self.nodes[self.node_id(i, j + 1)],
        ]
    }

    /// Which block cell contains `p` (None outside the grid).
    pub fn block_of(&self, p: [f32; 2]) -> Option<(usize, usize)> {
        if self.n < 2 {
            return None;
        }
        let first = self.nodes[0];
        let last = self.nodes[self.nodes.len() - 1];
        let bs = (last[0] - first[0]) / (self.n - 1) as f32;
        let bsy = (last[1] - first[1]) / (self.n - 1) as f32;
        let gi = ((p[0] - first[0]) / bs).floor() as i64;
        let gj = ((p[1] - first[1]) / bsy).floor() as i64;
        let cells = (self.n - 1) as i64;
        for dj in -1..=1 {
            for di in -1..=1 {
                let (i, j) = (gi + di, gj + dj);
                if i < 0 || j < 0 || i >= cells || j >= cells {
                    continue;
                }
                let (i, j) = (i as usize, j as usize);
                if point_in_convex(&self.block_corners(i, j), p) {
                    return Some((i, j));
                }
            }
        }
        None
    }

    /// The nearest street within reach of `p`, if any.
    pub fn nearest(&self, p: [f32; 2]) -> Option<RoadQuery> {
        let cx = ((p[0] - self.hash_origin[0]) / HASH_CELL_M).floor();
        let cy = ((p[1] - self.hash_origin[1]) / HASH_CELL_M).floor();
        if cx < 0.0 || cy < 0.0 || cx as usize >= self.hash_dims[0] || cy as usize >= self.hash_dims[1] {
            return None;
        }
        let slot = &self.hash[cy as usize * self.hash_dims[0] + cx as usize];
        let mut best: Option<RoadQuery> = None;
        for &r in slot {
            let q = self.query_road(r as usize, p);
            let better = match &best {
                None => true,
                // Prefer the street whose carriageway is closer (wider avenues win ties).
                Some(b) => q.dist - q.half_width < b.dist - b.half_width,
            };
            if better {
                best = Some(q);
            }
        }
        best
    }

    /// Distance of `p` to street `r`.
    pub fn query_road(&self, r: usize, p: [f32; 2]) -> RoadQuery {
        let road = &self.roads[r];
        let a = self.nodes[road.a];
        let b = self.nodes[road.b];
        let ab = v2::sub(b, a);
        let len = v2::len(ab).max(1e-6);
        let u = v2::scale(ab, 1.0 / len);
        let ap = v2::sub(p, a);
        let along = v2::dot(ap, u).clamp(0.0, len);
        let foot = v2::add(a, v2::scale(u, along));
        let dist = v2::dist(p, foot);
        let signed = v2::cross(u, ap);
        let node_dist = v2::dist(p, a).min(v2::dist(p, b));
        RoadQuery { edge: r, dist, signed, along, len, node_dist, half_width: road.half_width }
    }

    /// Distance from `p` to the nearest carriageway edge (negative on the carriageway);
    /// `f32::MAX` beyond reach.
    pub fn clearance(&self, p: [f32; 2]) -> f32 {
        self.nearest(p).map_or(f32::MAX, |q| q.dist - q.half_width)
    }

    /// The other end of road `r` seen from `node`.
    pub fn other_end(&self, r: usize, node: usize) -> usize {
        let road = &self.roads[r];
        if road.a == node {
            road.b
        } else {
            road.a
        }
    }
}

/// Whether `p` lies inside a convex polygon given counter-clockwise.
pub fn point_in_convex(poly: &[[f32; 2]], p: [f32; 2]) -> bool {
    (0..poly.len()).all(|k| {
        let a = poly[k];
        let b = poly[(k + 1) % poly.len()];
        v2::cross(v2::sub(b, a), v2::sub(p, a)) >= 0.0
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::presets::Preset;
    use crate::SynthConfig;

    #[test]
    fn grid_has_no_dead_ends_and_nearest_works() {
        let cfg = SynthConfig::preset(Preset::Small, 3).city;
        let net = RoadNet::generate(&cfg, 6, &mut Rng::derive(&[1]));
        assert!(net.adjacency.iter().all(|a| a.len() >= 2));
        let r = &net.roads[0];
        let a = net.nodes[r.a];
        let b = net.nodes[r.b];
        let mid = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
        let q = net.nearest(mid).expect("street at its own midpoint");
        assert!(q.dist < 1e-3);
        let (i, j) = net.block_of([net.nodes[0][0] + 40.0, net.nodes[0][1] + 40.0]).expect("inside the grid");
        assert_eq!((i, j), (0, 0));
    }
}
