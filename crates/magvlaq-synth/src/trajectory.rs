//! The vehicle's path: a route over the street graph (preferring streets not yet
//! driven and going straight), offset into the right-hand lane, with smoothed turns,
//! sampled by arc length into frames and tile positions.

use crate::config::TrajectoryConfig;
use crate::error::SynthError;
use crate::math::v2;
use crate::rng::Rng;
use crate::roads::RoadNet;

/// Step of the dense path polyline (m).
const DENSE_STEP_M: f32 = 0.25;
/// Weight multiplier for streets not driven yet.
const UNVISITED_WEIGHT: f64 = 6.0;
/// Weight multiplier for going (nearly) straight through an intersection.
const STRAIGHT_WEIGHT: f64 = 1.5;
/// Cosine above which a continuation counts as straight.
const STRAIGHT_COS: f32 = 0.85;
/// Persistence and innovation of the speed variation per frame.
const SPEED_AR: f64 = 0.97;
const SPEED_STEP: f64 = 0.12;
/// Route steps before giving up (guards against degenerate graphs).
const MAX_ROUTE_STEPS: usize = 100_000;

/// A sampled vehicle pose on flat ground (local metric frame, yaw 0 = east, CCW).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Arc length along the path (m).
    pub s: f64,
}

/// A dense polyline with cumulative arc length.
#[derive(Debug, Clone)]
pub struct Path {
    pub points: Vec<[f32; 2]>,
    pub cum: Vec<f64>,
}

impl Path {
    /// Total length (m).
    pub fn length(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    /// Position and heading at arc length `s` (clamped).
    pub fn at(&self, s: f64) -> Pose {
        let n = self.points.len();
        if n < 2 {
            let p = self.points.first().copied().unwrap_or([0.0, 0.0]);
            return Pose { x: f64::from(p[0]), y: f64::from(p[1]), yaw: 0.0, s: 0.0 };
        }
        let s = s.clamp(0.0, self.length());
        let k = match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(k) => k.min(n - 2),
            Err(k) => k.saturating_sub(1).min(n - 2),
        };
        let (a, b) = (self.points[k], self.points[k + 1]);
        let seg = (self.cum[k + 1] - self.cum[k]).max(1e-9);
        let t = ((s - self.cum[k]) / seg).clamp(0.0, 1.0);
        let x = f64::from(a[0]) + (f64::from(b[0]) - f64::from(a[0])) * t;
        let y = f64::from(a[1]) + (f64::from(b[1]) - f64::from(a[1])) * t;
        // Heading from a window of about 1 m for smoothness.
        let lo = k.saturating_sub(2);
        let hi = (k + 3).min(n - 1);
        let d = v2::sub(self.points[hi], self.points[lo]);
        let yaw = f64::from(d[1]).atan2(f64::from(d[0]));
        Pose { x, y, yaw, s }
    }
}

/// A route: node sequence over the graph.
pub fn plan_route(net: &RoadNet, needed_m: f64, rng: &mut Rng) -> Result<Vec<usize>, SynthError> {
    // Start at an inner intersection so the first streets have buildings on both sides.
    let n = net.n;
    let inner: Vec<usize> = (0..net.nodes.len())
        .filter(|&id| {
            let (i, j) = (id % n, id / n);
            n <= 2 || (i > 0 && j > 0 && i + 1 < n && j + 1 < n)
        })
        .collect();
    let start = *rng.pick(&inner).ok_or(SynthError::Route { needed_m, got_m: 0.0 })?;
    let mut visited = vec![false; net.roads.len()];
    let mut route = vec![start];
    let mut length = 0.0f64;
    let mut prev_dir: Option<[f32; 2]> = None;
    let mut current = start;
    let mut prev_road: Option<usize> = None;
    for _ in 0..MAX_ROUTE_STEPS {
        if length >= needed_m {
            break;
        }
        let here = net.nodes[current];
        let options: Vec<usize> = net.adjacency[current].iter().copied().filter(|&r| Some(r) != prev_road).collect();
        let options = if options.is_empty() { net.adjacency[current].clone() } else { options };
        if options.is_empty() {
            break;
        }
        let weights: Vec<f64> = options
            .iter()
            .map(|&r| {
                let next = net.other_end(r, current);
                let dir = v2::normalized(v2::sub(net.nodes[next], here));
                let mut w = 1.0;
                if !visited[r] {
                    w *= UNVISITED_WEIGHT;
                }
                if let Some(pd) = prev_dir {
                    let c = v2::dot(pd, dir);
                    if c > STRAIGHT_COS {
                        w *= STRAIGHT_WEIGHT;
                    }
                    if c < -0.5 {
                        // Avoid acute turns onto avenues.
                        w *= 0.2;
                    }
                }
                w
            })
            .collect();
        let total: f64 = weights.iter().sum();
        let mut pick = rng.unit() * total;
        let mut chosen = options[options.len() - 1];
        for (&r, &w) in options.iter().zip(&weights) {
            if pick < w {
                chosen = r;
                break;
            }
            pick -= w;
        }
        let next = net.other_end(chosen, current);
        visited[chosen] = true;
        length += f64::from(v2::dist(here, net.nodes[next]));
        prev_dir = Some(v2::normalized(v2::sub(net.nodes[next], here)));
        prev_road = Some(chosen);
        route.push(next);
        current = next;
    }
    if length < needed_m {
        return Err(SynthError::Route { needed_m, got_m: length });
    }
    Ok(route)
}

fn line_intersection(p: [f32; 2], u: [f32; 2], q: [f32; 2], w: [f32; 2]) -> Option<[f32; 2]> {
    let den = v2::cross(u, w);
    if den.abs() < 1e-4 {
        return None;
    }
    let t = v2::cross(v2::sub(q, p), w) / den;
    Some(v2::add(p, v2::scale(u, t)))
}

fn push_segment(points: &mut Vec<[f32; 2]>, a: [f32; 2], b: [f32; 2]) {
    let len = v2::dist(a, b);
    let steps = (len / DENSE_STEP_M).ceil().max(1.0) as usize;
    for s in 1..=steps {
        let t = s as f32 / steps as f32;
        points.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]);
    }
}

/// The lane-offset, turn-smoothed dense path of a route.
pub fn build_path(net: &RoadNet, route: &[usize], cfg: &TrajectoryConfig) -> Path {
    let centre: Vec<[f32; 2]> = route.iter().map(|&n| net.nodes[n]).collect();
    let segs = centre.len().saturating_sub(1);
    let mut lines = Vec::with_capacity(segs);
    for k in 0..segs {
        let u = v2::normalized(v2::sub(centre[k + 1], centre[k]));
        let right = [u[1], -u[0]];
        let off = v2::scale(right, cfg.lane_offset_m);
        lines.push((v2::add(centre[k], off), v2::add(centre[k + 1], off), u));
    }
    let mut points: Vec<[f32; 2]> = Vec::new();
    if let Some(first) = lines.first() {
        points.push(first.0);
    }
    for k in 0..segs {
        let (a, b, u) = lines[k];
        let len_k = v2::dist(a, b);
        // End of this straight: cut back before the next corner.
        if k + 1 < segs {
            let (a2, b2, w) = lines[k + 1];
            let corner = line_intersection(a, u, a2, w).unwrap_or(b);
            let len_next = v2::dist(a2, b2);
            let cut = cfg.turn_cut_m.min(0.45 * len_k).min(0.45 * len_next);
            let p0 = v2::sub(corner, v2::scale(u, cut));
            let p2 = v2::add(corner, v2::scale(w, cut));
            let last = *points.last().unwrap_or(&a);
            push_segment(&mut points, last, p0);
            // Quadratic Bezier through the corner.
            let arc = 2.0 * cut;
            let steps = (arc / DENSE_STEP_M).ceil().max(2.0) as usize;
            for s in 1..=steps {
                let t = s as f32 / steps as f32;
                let mt = 1.0 - t;
                points.push([
                    mt * mt * p0[0] + 2.0 * mt * t * corner[0] + t * t * p2[0],
                    mt * mt * p0[1] + 2.0 * mt * t * corner[1] + t * t * p2[1],
                ]);
            }
        } else {
            let last = *points.last().unwrap_or(&a);
            push_segment(&mut points, last, b);
        }
    }
    let mut cum = Vec::with_capacity(points.len());
    let mut acc = 0.0f64;
    for (k, p) in points.iter().enumerate() {
        if k > 0 {
            acc += f64::from(v2::dist(points[k - 1], *p));
        }
        cum.push(acc);
    }
    Path { points, cum }
}

/// Frame poses: a start margin, then steps of `spacing +- jitter`.
pub fn sample_frames(path: &Path, cfg: &TrajectoryConfig, frames: usize, start_m: f64, rng: &mut Rng) -> Vec<Pose> {
    let mut s = start_m;
    let mut poses = Vec::with_capacity(frames);
    // The speed varies smoothly (a clamped AR(1) process), as a driven car's does.
    let mut state = rng.range(-1.0, 1.0);
    for _ in 0..frames {
        poses.push(path.at(s));
        state = (SPEED_AR * state + SPEED_STEP * rng.normal()).clamp(-1.0, 1.0);
        s += cfg.frame_spacing_m + cfg.frame_spacing_jitter_m * state;
    }
    poses
}

/// Length of path a run of frames needs in the worst case (m).
pub fn needed_length(cfg: &TrajectoryConfig, frames: usize, margin_m: f64) -> f64 {
    frames as f64 * (cfg.frame_spacing_m + cfg.frame_spacing_jitter_m) + 2.0 * margin_m
}
