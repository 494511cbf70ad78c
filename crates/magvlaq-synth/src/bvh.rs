//! A bounding-volume hierarchy over the primitives (median split on the widest axis).

use crate::math::V3;
use crate::raycast::{Prim, PrimHit};

/// Primitives per leaf.
const LEAF_SIZE: usize = 4;
/// Traversal stack depth (a median-split tree over 2^32 primitives is 32 deep).
const STACK: usize = 64;

#[derive(Debug, Clone, Copy)]
struct Node {
    lo: V3,
    hi: V3,
    /// Leaf: first primitive index; inner: index of the left child (right = left + 1).
    start: u32,
    /// Leaf: primitive count; inner: 0.
    count: u32,
}

/// The hierarchy; primitives are reordered into leaf order.
#[derive(Debug, Clone)]
pub struct Bvh {
    nodes: Vec<Node>,
    pub prims: Vec<Prim>,
}

fn bounds_of(prims: &[Prim]) -> (V3, V3) {
    let mut lo = V3::new(f32::MAX, f32::MAX, f32::MAX);
    let mut hi = V3::new(f32::MIN, f32::MIN, f32::MIN);
    for p in prims {
        let (a, b) = p.shape.bounds();
        lo = lo.min(a);
        hi = hi.max(b);
    }
    (lo, hi)
}

fn centroid(p: &Prim) -> V3 {
    let (a, b) = p.shape.bounds();
    (a + b) * 0.5
}

/// Bins per axis of the surface-area-heuristic split.
const SAH_BINS: usize = 16;
/// Cost of a traversal step relative to a primitive test.
const SAH_TRAVERSAL: f32 = 1.0;

fn area(lo: V3, hi: V3) -> f32 {
    let d = (hi - lo).max(V3::new(0.0, 0.0, 0.0));
    2.0 * (d.x * d.y + d.y * d.z + d.z * d.x)
}

/// The best split (axis, count on the left after sorting by that axis) by the binned
/// surface-area heuristic; None when a leaf is cheaper.
fn sah_split(prims: &[Prim]) -> Option<(usize, usize)> {
    let n = prims.len();
    let (plo, phi) = bounds_of(prims);
    let parent = area(plo, phi).max(1e-9);
    let cents: Vec<V3> = prims.iter().map(centroid).collect();
    let mut best: Option<(f32, usize, usize)> = None;
    for axis in 0..3 {
        let (lo, hi) = cents.iter().fold((f32::MAX, f32::MIN), |(a, b), c| (a.min(c.get(axis)), b.max(c.get(axis))));
        if hi - lo < 1e-6 {
            continue;
        }
        let bin_of = |c: V3| (((c.get(axis) - lo) / (hi - lo) * SAH_BINS as f32) as usize).min(SAH_BINS - 1);
        let empty = (V3::new(f32::MAX, f32::MAX, f32::MAX), V3::new(f32::MIN, f32::MIN, f32::MIN));
        let mut bins = [(empty, 0usize); SAH_BINS];
        for (p, c) in prims.iter().zip(&cents) {
            let b = bin_of(*c);
            let (a, z) = p.shape.bounds();
            bins[b].0 = (bins[b].0 .0.min(a), bins[b].0 .1.max(z));
            bins[b].1 += 1;
        }
        // Sweep: left areas/counts, then right.
        let mut left = [(0.0f32, 0usize); SAH_BINS];
        let mut acc = empty;
        let mut count = 0;
        for k in 0..SAH_BINS {
            acc = (acc.0.min(bins[k].0 .0), acc.1.max(bins[k].0 .1));
            count += bins[k].1;
            left[k] = (if count > 0 { area(acc.0, acc.1) } else { 0.0 }, count);
        }
        let mut acc = empty;
        let mut count = 0;
        for k in (1..SAH_BINS).rev() {
            acc = (acc.0.min(bins[k].0 .0), acc.1.max(bins[k].0 .1));
            count += bins[k].1;
            let (la, lc) = left[k - 1];
            if lc == 0 || count == 0 {
                continue;
            }
            let cost = SAH_TRAVERSAL + (la * lc as f32 + area(acc.0, acc.1) * count as f32) / parent;
            if best.is_none_or(|b| cost < b.0) {
                best = Some((cost, axis, lc));
            }
        }
    }
    match best {
        Some((cost, axis, mid)) if cost < n as f32 || n > 4 * LEAF_SIZE => Some((axis, mid)),
        None if n > LEAF_SIZE => {
            // All centroids coincide: split in the middle.
            Some((0, n / 2))
        }
        _ => None,
    }
}

impl Bvh {
    /// Builds the hierarchy (deterministic: ties keep input order).
    pub fn build(mut prims: Vec<Prim>) -> Self {
        let mut nodes = Vec::with_capacity(2 * prims.len() / LEAF_SIZE + 2);
        let (lo, hi) = bounds_of(&prims);
        nodes.push(Node { lo, hi, start: 0, count: prims.len() as u32 });
        if prims.is_empty() {
            return Self { nodes, prims };
        }
        let mut work = vec![0usize];
        while let Some(ni) = work.pop() {
            let Node { start, count, .. } = nodes[ni];
            let (s, n) = (start as usize, count as usize);
            if n <= LEAF_SIZE {
                continue;
            }
            let slice = &mut prims[s..s + n];
            let Some((axis, mid)) = sah_split(slice) else {
                continue;
            };
            slice.sort_by(|a, b| centroid(a).get(axis).total_cmp(&centroid(b).get(axis)));
            let (l_lo, l_hi) = bounds_of(&slice[..mid]);
            let (r_lo, r_hi) = bounds_of(&slice[mid..]);
            let left = nodes.len();
            nodes.push(Node { lo: l_lo, hi: l_hi, start, count: mid as u32 });
            nodes.push(Node { lo: r_lo, hi: r_hi, start: start + mid as u32, count: (n - mid) as u32 });
            nodes[ni].start = left as u32;
            nodes[ni].count = 0;
            work.push(left);
            work.push(left + 1);
        }
        Self { nodes, prims }
    }

    /// The nearest hit among primitives accepted by `filter`, as (primitive index, hit).
    pub fn intersect<F: Fn(&Prim) -> bool>(&self, o: V3, d: V3, tmax: f32, filter: F) -> Option<(usize, PrimHit)> {
        self.traverse(o, d, tmax, filter, false)
    }

    /// Whether anything accepted by `filter` blocks the segment (o, o + d * tmax).
    pub fn occluded<F: Fn(&Prim) -> bool>(&self, o: V3, d: V3, tmax: f32, filter: F) -> bool {
        self.traverse(o, d, tmax, filter, true).is_some()
    }

    fn traverse<F: Fn(&Prim) -> bool>(
        &self,
        o: V3,
        d: V3,
        tmax: f32,
        filter: F,
        any: bool,
    ) -> Option<(usize, PrimHit)> {
        if self.prims.is_empty() {
            return None;
        }
        let inv = V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        let mut best: Option<(usize, PrimHit)> = None;
        let mut limit = tmax;
        let mut stack = [0u32; STACK];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let node = &self.nodes[stack[sp] as usize];
            if slab(node.lo, node.hi, o, inv, limit).is_none() {
                continue;
            }
            if node.count > 0 {
                let s = node.start as usize;
                for (k, p) in self.prims[s..s + node.count as usize].iter().enumerate() {
                    if !filter(p) {
                        continue;
                    }
                    if let Some(h) = p.shape.intersect(o, d, limit) {
                        limit = h.t;
                        best = Some((s + k, h));
                        if any {
                            return best;
                        }
                    }
                }
            } else if sp + 2 <= STACK {
                let l = node.start as usize;
                let tl = slab(self.nodes[l].lo, self.nodes[l].hi, o, inv, limit);
                let tr = slab(self.nodes[l + 1].lo, self.nodes[l + 1].hi, o, inv, limit);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        // Visit the nearer child first.
                        let (near, far) = if a <= b { (l, l + 1) } else { (l + 1, l) };
                        stack[sp] = far as u32;
                        stack[sp + 1] = near as u32;
                        sp += 2;
                    }
                    (Some(_), None) => {
                        stack[sp] = l as u32;
                        sp += 1;
                    }
                    (None, Some(_)) => {
                        stack[sp] = (l + 1) as u32;
                        sp += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        best
    }
}

/// Entry distance of a ray into a box, if it enters before `tmax`.
fn slab(lo: V3, hi: V3, o: V3, inv: V3, tmax: f32) -> Option<f32> {
    let tx0 = (lo.x - o.x) * inv.x;
    let tx1 = (hi.x - o.x) * inv.x;
    let ty0 = (lo.y - o.y) * inv.y;
    let ty1 = (hi.y - o.y) * inv.y;
    let tz0 = (lo.z - o.z) * inv.z;
    let tz1 = (hi.z - o.z) * inv.z;
    let tmin = tx0.min(tx1).max(ty0.min(ty1)).max(tz0.min(tz1)).max(0.0);
    let tmaxb = tx0.max(tx1).min(ty0.max(ty1)).min(tz0.max(tz1)).min(tmax);
    // NaN (a zero direction component on a slab face) fails both comparisons: treat as hit.
    if tmin <= tmaxb || tmin.is_nan() || tmaxb.is_nan() {
        Some(tmin)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::Rgb;
    use crate::raycast::{PrimKind, Shape};

    #[test]
    fn bvh_matches_brute_force() {
        let mut rng = crate::rng::Rng::derive(&[5]);
        let prims: Vec<Prim> = (0..300)
            .map(|i| {
                let yaw = rng.range_f32(0.0, 3.0);
                Prim {
                    shape: Shape::Box {
                        c: [rng.range_f32(-100.0, 100.0), rng.range_f32(-100.0, 100.0)],
                        half: [rng.range_f32(1.0, 8.0), rng.range_f32(1.0, 8.0)],
                        cos: yaw.cos(),
                        sin: yaw.sin(),
                        z0: 0.0,
                        z1: rng.range_f32(3.0, 30.0),
                    },
                    kind: PrimKind::Building,
                    albedo: Rgb::default(),
                    roof: Rgb::default(),
                    id: i,
                    windows: 0,
                }
            })
            .collect();
        let bvh = Bvh::build(prims.clone());
        for k in 0..500 {
            let a = k as f32 * 0.37;
            let o = V3::new(rng.range_f32(-50.0, 50.0), rng.range_f32(-50.0, 50.0), rng.range_f32(1.0, 10.0));
            let d = V3::new(a.cos(), a.sin(), rng.range_f32(-0.3, 0.3)).normalized();
            let fast = bvh.intersect(o, d, 200.0, |_| true).map(|(i, h)| (bvh.prims[i].id, h.t));
            let mut slow: Option<(u32, f32)> = None;
            for p in &prims {
                if let Some(h) = p.shape.intersect(o, d, slow.map_or(200.0, |s| s.1)) {
                    slow = Some((p.id, h.t));
                }
            }
            match (fast, slow) {
                (Some(f), Some(s)) => assert!((f.1 - s.1).abs() < 1e-3, "{f:?} {s:?}"),
                (None, None) => {}
                other => panic!("mismatch {other:?}"),
            }
        }
    }
}
