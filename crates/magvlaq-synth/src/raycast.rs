//! Ray-primitive intersection for the shapes the city is made of: oriented extruded
//! boxes (buildings, cars), vertical cylinders (trunks) and vertical ellipsoids (crowns).

use crate::color::Rgb;
use crate::math::V3;

/// Smallest accepted hit distance (avoids self-intersection).
pub const T_EPS: f32 = 1e-3;

/// A primitive's shape.
#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// A box extruded from z0 to z1 over a footprint rotated by yaw (cos, sin).
    Box { c: [f32; 2], half: [f32; 2], cos: f32, sin: f32, z0: f32, z1: f32 },
    /// A vertical cylinder.
    Cylinder { c: [f32; 2], r: f32, z0: f32, z1: f32 },
    /// An ellipsoid of revolution around the vertical.
    Ellipsoid { c: V3, r_xy: f32, r_z: f32 },
}

/// What a primitive is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrimKind {
    Building,
    Trunk,
    Foliage,
    CarBody,
    CarCabin,
}

/// A primitive with its material.
#[derive(Debug, Clone, Copy)]
pub struct Prim {
    pub shape: Shape,
    pub kind: PrimKind,
    /// Facade / paint / bark / leaf colour.
    pub albedo: Rgb,
    /// Roof colour (buildings).
    pub roof: Rgb,
    /// Object id (building index for buildings).
    pub id: u32,
    /// Facade window pattern seed (0 = none).
    pub windows: u32,
}

/// A raw hit on a primitive.
#[derive(Debug, Clone, Copy)]
pub struct PrimHit {
    pub t: f32,
    pub normal: V3,
    /// Which box face was hit (0: local x, 1: local y, 2: top/bottom); 3 for curved shapes.
    pub face: u8,
    /// Hit point in the box's local footprint frame.
    pub local: [f32; 2],
}

impl Shape {
    /// Axis-aligned bounds.
    pub fn bounds(&self) -> (V3, V3) {
        match *self {
            Shape::Box { c, half, cos, sin, z0, z1 } => {
                let ex = half[0] * cos.abs() + half[1] * sin.abs();
                let ey = half[0] * sin.abs() + half[1] * cos.abs();
                (V3::new(c[0] - ex, c[1] - ey, z0), V3::new(c[0] + ex, c[1] + ey, z1))
            }
            Shape::Cylinder { c, r, z0, z1 } => (V3::new(c[0] - r, c[1] - r, z0), V3::new(c[0] + r, c[1] + r, z1)),
            Shape::Ellipsoid { c, r_xy, r_z } => {
                (V3::new(c.x - r_xy, c.y - r_xy, c.z - r_z), V3::new(c.x + r_xy, c.y + r_xy, c.z + r_z))
            }
        }
    }

    /// The nearest hit in (T_EPS, tmax).
    pub fn intersect(&self, o: V3, d: V3, tmax: f32) -> Option<PrimHit> {
        match *self {
            Shape::Box { c, half, cos, sin, z0, z1 } => intersect_box(o, d, tmax, c, half, cos, sin, z0, z1),
            Shape::Cylinder { c, r, z0, z1 } => intersect_cylinder(o, d, tmax, c, r, z0, z1),
            Shape::Ellipsoid { c, r_xy, r_z } => intersect_ellipsoid(o, d, tmax, c, r_xy, r_z),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn intersect_box(
    o: V3,
    d: V3,
    tmax: f32,
    c: [f32; 2],
    half: [f32; 2],
    cos: f32,
    sin: f32,
    z0: f32,
    z1: f32,
) -> Option<PrimHit> {
    let (ox, oy) = (o.x - c[0], o.y - c[1]);
    let lo = [cos * ox + sin * oy, -sin * ox + cos * oy, o.z];
    let ld = [cos * d.x + sin * d.y, -sin * d.x + cos * d.y, d.z];
    let mins = [-half[0], -half[1], z0];
    let maxs = [half[0], half[1], z1];
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = f32::INFINITY;
    let mut near_axis = 0usize;
    let mut near_sign = 1.0f32;
    let mut far_axis = 0usize;
    let mut far_sign = 1.0f32;
    for k in 0..3 {
        if ld[k].abs() < 1e-12 {
            if lo[k] < mins[k] || lo[k] > maxs[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / ld[k];
        let ta = (mins[k] - lo[k]) * inv;
        let tb = (maxs[k] - lo[k]) * inv;
        // Entering through the min face means the outward normal points to -k.
        let (t0, s0, t1, s1) = if ta < tb { (ta, -1.0, tb, 1.0) } else { (tb, 1.0, ta, -1.0) };
        if t0 > t_near {
            t_near = t0;
            near_axis = k;
            near_sign = s0;
        }
        if t1 < t_far {
            t_far = t1;
            far_axis = k;
            far_sign = s1;
        }
        if t_near > t_far {
            return None;
        }
    }
    let (t, axis, sign) = if t_near > T_EPS {
        (t_near, near_axis, near_sign)
    } else if t_far > T_EPS {
        (t_far, far_axis, -far_sign)
    } else {
        return None;
    };
    if t >= tmax {
        return None;
    }
    let normal = match axis {
        0 => V3::new(cos * sign, sin * sign, 0.0),
        1 => V3::new(-sin * sign, cos * sign, 0.0),
        _ => V3::new(0.0, 0.0, sign),
    };
    let local = [lo[0] + ld[0] * t, lo[1] + ld[1] * t];
    Some(PrimHit { t, normal, face: axis as u8, local })
}

fn intersect_cylinder(o: V3, d: V3, tmax: f32, c: [f32; 2], r: f32, z0: f32, z1: f32) -> Option<PrimHit> {
    let (ox, oy) = (o.x - c[0], o.y - c[1]);
    let a = d.x * d.x + d.y * d.y;
    let mut best: Option<PrimHit> = None;
    if a > 1e-12 {
        let b = ox * d.x + oy * d.y;
        let cc = ox * ox + oy * oy - r * r;
        let disc = b * b - a * cc;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            for t in [(-b - sq) / a, (-b + sq) / a] {
                if t > T_EPS && t < tmax {
                    let z = o.z + d.z * t;
                    if (z0..=z1).contains(&z) {
                        let nx = (ox + d.x * t) / r;
                        let ny = (oy + d.y * t) / r;
                        best = Some(PrimHit { t, normal: V3::new(nx, ny, 0.0), face: 3, local: [nx, ny] });
                        break;
                    }
                }
            }
        }
    }
    if d.z.abs() > 1e-12 {
        let t = (z1 - o.z) / d.z;
        let limit = best.map_or(tmax, |h| h.t);
        if t > T_EPS && t < limit {
            let x = ox + d.x * t;
            let y = oy + d.y * t;
            if x * x + y * y <= r * r {
                best = Some(PrimHit { t, normal: V3::new(0.0, 0.0, 1.0), face: 2, local: [x, y] });
            }
        }
    }
    best
}

fn intersect_ellipsoid(o: V3, d: V3, tmax: f32, c: V3, r_xy: f32, r_z: f32) -> Option<PrimHit> {
    let k = r_xy / r_z;
    let oc = V3::new(o.x - c.x, o.y - c.y, (o.z - c.z) * k);
    let ds = V3::new(d.x, d.y, d.z * k);
    let a = ds.dot(ds);
    let b = oc.dot(ds);
    let cc = oc.dot(oc) - r_xy * r_xy;
    let disc = b * b - a * cc;
    if disc < 0.0 || a <= 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let t = [(-b - sq) / a, (-b + sq) / a].into_iter().find(|&t| t > T_EPS && t < tmax)?;
    let p = V3::new(o.x + d.x * t - c.x, o.y + d.y * t - c.y, o.z + d.z * t - c.z);
    let normal = V3::new(p.x / (r_xy * r_xy), p.y / (r_xy * r_xy), p.z / (r_z * r_z)).normalized();
    Some(PrimHit { t, normal, face: 3, local: [p.x, p.y] })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotated_box_hit_and_normal() {
        let s = Shape::Box { c: [10.0, 0.0], half: [1.0, 2.0], cos: 1.0, sin: 0.0, z0: 0.0, z1: 5.0 };
        let h = s.intersect(V3::new(0.0, 0.0, 1.0), V3::new(1.0, 0.0, 0.0), 100.0).expect("hit");
        assert!((h.t - 9.0).abs() < 1e-4);
        assert!((h.normal.x + 1.0).abs() < 1e-5);
        let (c45, s45) = (std::f32::consts::FRAC_1_SQRT_2, std::f32::consts::FRAC_1_SQRT_2);
        let r = Shape::Box { c: [10.0, 0.0], half: [1.0, 1.0], cos: c45, sin: s45, z0: 0.0, z1: 5.0 };
        let h = r.intersect(V3::new(0.0, 0.0, 1.0), V3::new(1.0, 0.0, 0.0), 100.0).expect("hit");
        assert!((h.t - (10.0 - std::f32::consts::SQRT_2)).abs() < 1e-3);
        assert!(s.intersect(V3::new(0.0, 5.0, 1.0), V3::new(1.0, 0.0, 0.0), 100.0).is_none());
        let top = s.intersect(V3::new(10.0, 0.0, 50.0), V3::new(0.0, 0.0, -1.0), 100.0).expect("roof");
        assert!((top.t - 45.0).abs() < 1e-4 && top.normal.z > 0.99);
    }

    #[test]
    fn cylinder_and_ellipsoid() {
        let c = Shape::Cylinder { c: [5.0, 0.0], r: 0.5, z0: 0.0, z1: 3.0 };
        let h = c.intersect(V3::new(0.0, 0.0, 1.0), V3::new(1.0, 0.0, 0.0), 100.0).expect("trunk");
        assert!((h.t - 4.5).abs() < 1e-4);
        let e = Shape::Ellipsoid { c: V3::new(5.0, 0.0, 5.0), r_xy: 2.0, r_z: 3.0 };
        let h = e.intersect(V3::new(5.0, 0.0, 20.0), V3::new(0.0, 0.0, -1.0), 100.0).expect("crown");
        assert!((h.t - 12.0).abs() < 1e-3);
    }
}
