//! Point normals by PCA over the k nearest neighbours (the point itself included), the
//! eigenvector of the smallest covariance eigenvalue, oriented toward the sensor (as
//! Open3D's `estimate_normals(KNN(30))` + `orient_normals_towards_camera_location(0)`,
//! which the MAG-VLAQ loaders use).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::error::{DataError, Result};
use crate::lidar::eigen::symmetric_eigen3;

/// Neighbourhood size of the reference.
pub const DEFAULT_NORMAL_K: usize = 30;
/// Clouds with fewer points get zero normals (the reference does the same below 3).
pub const MIN_POINTS_FOR_NORMALS: usize = 3;

/// Unit normals `[N][3]` of `points` (sensor frame), each oriented so that it points to
/// `sensor` (dot(n, sensor - p) >= 0). Degenerate neighbourhoods keep the PCA answer.
pub fn estimate_normals(points: &[[f32; 3]], k: usize, sensor: [f32; 3]) -> Result<Vec<[f32; 3]>> {
    let n = points.len();
    if n < MIN_POINTS_FOR_NORMALS {
        return Ok(vec![[0.0; 3]; n]);
    }
    let k = NonZeroUsize::new(k.min(n))
        .ok_or_else(|| DataError::BadConfig("normal neighbourhood k must be >= 1".into()))?;
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(points)
        .map_err(|e| DataError::BadConfig(format!("kd-tree over points: {e:?}")))?;
    let normals = points
        .par_iter()
        .map(|p| {
            let nn = tree.query(p).nearest_n::<SquaredEuclidean<f32>>(k).execute();
            let mut mean = [0f64; 3];
            for hit in &nn {
                let q = points[hit.item as usize];
                for a in 0..3 {
                    mean[a] += f64::from(q[a]);
                }
            }
            let cnt = nn.len() as f64;
            mean.iter_mut().for_each(|m| *m /= cnt);
            let mut cov = [[0f64; 3]; 3];
            for hit in &nn {
                let q = points[hit.item as usize];
                let d = [f64::from(q[0]) - mean[0], f64::from(q[1]) - mean[1], f64::from(q[2]) - mean[2]];
                for r in 0..3 {
                    for c in 0..3 {
                        cov[r][c] += d[r] * d[c] / cnt;
                    }
                }
            }
            let (_, vecs) = symmetric_eigen3(cov);
            let mut nrm = vecs[0];
            let to_sensor = [f64::from(sensor[0] - p[0]), f64::from(sensor[1] - p[1]), f64::from(sensor[2] - p[2])];
            if nrm[0] * to_sensor[0] + nrm[1] * to_sensor[1] + nrm[2] * to_sensor[2] < 0.0 {
                nrm = nrm.map(|x| -x);
            }
            [nrm[0] as f32, nrm[1] as f32, nrm[2] as f32]
        })
        .collect();
    Ok(normals)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals_point_up_to_a_sensor_above() {
        // A ground grid 1.7 m below the sensor: normals must be +z.
        let pts: Vec<[f32; 3]> =
            (0..400).map(|i| [(i % 20) as f32 * 0.2 - 2.0, (i / 20) as f32 * 0.2 - 2.0, -1.7]).collect();
        let n = estimate_normals(&pts, DEFAULT_NORMAL_K, [0.0; 3]).unwrap();
        for v in &n {
            assert!((v[2] - 1.0).abs() < 1e-5 && v[0].abs() < 1e-5, "{v:?}");
        }
        // A wall at x = 5 facing the sensor at the origin: normals are -x.
        let wall: Vec<[f32; 3]> = (0..400).map(|i| [5.0, (i % 20) as f32 * 0.1, (i / 20) as f32 * 0.1]).collect();
        for v in estimate_normals(&wall, 30, [0.0; 3]).unwrap() {
            assert!((v[0] + 1.0).abs() < 1e-5, "{v:?}");
        }
    }

    #[test]
    fn sphere_normals_are_radial() {
        // Points on a sphere of radius 10 around (20, 0, 0), seen from the origin.
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..30 {
                let (t, p) = (i as f32 / 60.0 * std::f32::consts::TAU, (j as f32 + 0.5) / 30.0 * std::f32::consts::PI);
                pts.push([20.0 + 10.0 * p.sin() * t.cos(), 10.0 * p.sin() * t.sin(), 10.0 * p.cos()]);
            }
        }
        let n = estimate_normals(&pts, 12, [0.0; 3]).unwrap();
        let mut worst: f32 = 1.0;
        for (p, v) in pts.iter().zip(&n) {
            let r = [(p[0] - 20.0) / 10.0, p[1] / 10.0, p[2] / 10.0];
            let c = (r[0] * v[0] + r[1] * v[1] + r[2] * v[2]).abs();
            worst = worst.min(c);
            // Oriented toward the origin.
            assert!(v[0] * -p[0] + v[1] * -p[1] + v[2] * -p[2] >= 0.0);
        }
        assert!(worst > 0.98, "worst |cos| {worst}");
    }

    #[test]
    fn tiny_clouds_get_zero_normals() {
        assert_eq!(estimate_normals(&[[1.0, 2.0, 3.0]], 30, [0.0; 3]).unwrap(), vec![[0.0; 3]]);
    }
}
