//! A hand-made retrieval baseline for the synthetic world, with no learning: the LiDAR
//! returns above the ground, rotated north-up with the GNSS heading and binned into a
//! bird's-eye-view occupancy grid over the tile footprint, correlated with the building
//! outlines of the road-map tile (the synthetic road map's building colours).
//!
//! It shows that the world carries a position signal a model can find (it retrieves far
//! above chance), and it is a row of the demo's table that any trained model should beat.
//! It uses two things the learned model does not get: the heading (the model sees the
//! scan in the sensor frame) and the road map's exact palette.

use image::RgbImage;

use crate::color::roadmap;

/// Descriptor grid side (cells); the grid spans the tile footprint.
pub const BEV_GRID: usize = 32;
/// LiDAR returns between these heights above the ground (m) count as structure.
const MIN_HEIGHT_M: f64 = 1.0;
const MAX_HEIGHT_M: f64 = 30.0;

/// A 3 x 3 blur with a doubled centre weight (tolerates small offsets).
fn blur(v: &[f32]) -> Vec<f32> {
    let g = BEV_GRID as i32;
    let mut out = vec![0.0; v.len()];
    for j in 0..g {
        for i in 0..g {
            let mut s = 0.0;
            for dj in -1..=1 {
                for di in -1..=1 {
                    let (x, y) = (i + di, j + dj);
                    if (0..g).contains(&x) && (0..g).contains(&y) {
                        let w = if di == 0 && dj == 0 { 2.0 } else { 1.0 };
                        s += v[(y * g + x) as usize] * w;
                    }
                }
            }
            out[(j * g + i) as usize] = s;
        }
    }
    out
}

/// Zero mean, unit norm (a constant grid becomes zeros).
fn normalise(mut v: Vec<f32>) -> Vec<f32> {
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 1e-6 {
        v.iter_mut().for_each(|x| *x /= n);
    }
    v
}

/// The query descriptor: north-up occupancy of above-ground returns.
/// points: [N][3] sensor frame (x forward, y left, z up), metres; `sensor_height_m` above
/// the ground; `yaw` the heading (rad, east = 0, counter-clockwise); `extent_m` the tile
/// footprint -> [BEV_GRID * BEV_GRID], zero mean, unit norm
pub fn bev_query_descriptor(points: &[[f32; 3]], sensor_height_m: f64, yaw: f64, extent_m: f64) -> Vec<f32> {
    let mut grid = vec![0f32; BEV_GRID * BEV_GRID];
    let (s, c) = yaw.sin_cos();
    let cell = extent_m / BEV_GRID as f64;
    for p in points {
        let h = f64::from(p[2]) + sensor_height_m;
        if !(MIN_HEIGHT_M..MAX_HEIGHT_M).contains(&h) {
            continue;
        }
        let (x, y) = (f64::from(p[0]), f64::from(p[1]));
        let (e, n) = (c * x - s * y, s * x + c * y);
        let i = ((e + extent_m / 2.0) / cell).floor();
        let j = ((extent_m / 2.0 - n) / cell).floor();
        if i >= 0.0 && j >= 0.0 && (i as usize) < BEV_GRID && (j as usize) < BEV_GRID {
            grid[j as usize * BEV_GRID + i as usize] = 1.0;
        }
    }
    normalise(blur(&grid))
}

/// The tile descriptor: density of building-outline pixels of a synthetic road-map tile.
/// img: the road-map tile (north up) -> [BEV_GRID * BEV_GRID], zero mean, unit norm
pub fn roadmap_tile_descriptor(img: &RgbImage) -> Vec<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut grid = vec![0f32; BEV_GRID * BEV_GRID];
    if w < 3 || h < 3 {
        return grid;
    }
    let building = |i: usize, j: usize| {
        let p = img.get_pixel(i as u32, j as u32).0;
        p == roadmap::BUILDING || p == roadmap::BUILDING_OUTLINE
    };
    for j in 1..h - 1 {
        for i in 1..w - 1 {
            let b = building(i, j);
            let edge = b && (!building(i - 1, j) || !building(i + 1, j) || !building(i, j - 1) || !building(i, j + 1));
            if edge {
                grid[(j * BEV_GRID / h) * BEV_GRID + i * BEV_GRID / w] += 1.0;
            }
        }
    }
    normalise(blur(&grid))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wall_lands_where_the_heading_puts_it() {
        // A wall 10 m ahead of a sensor facing north (yaw pi/2): north of the centre.
        let wall: Vec<[f32; 3]> = (0..20).map(|k| [10.0, -5.0 + k as f32 * 0.5, 1.0]).collect();
        let d = bev_query_descriptor(&wall, 1.73, std::f64::consts::FRAC_PI_2, 32.0);
        let (best, _) = d.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        let (i, j) = (best % BEV_GRID, best / BEV_GRID);
        // North of the centre = smaller row index; x within the wall's +-5 m span.
        assert!(j < BEV_GRID / 2 - 3, "row {j}");
        assert!((BEV_GRID / 2 - 6..BEV_GRID / 2 + 6).contains(&i), "column {i}");
        // Ground returns (below 1 m above the ground) are ignored.
        let ground: Vec<[f32; 3]> = (0..20).map(|k| [k as f32, 0.0, -1.7]).collect();
        assert!(bev_query_descriptor(&ground, 1.73, 0.0, 32.0).iter().all(|v| *v == 0.0));
    }

    #[test]
    fn tile_outlines_are_found() {
        let mut img = RgbImage::from_pixel(64, 64, image::Rgb([255, 255, 255]));
        for y in 8..24 {
            for x in 40..56 {
                img.put_pixel(x, y, image::Rgb(roadmap::BUILDING));
            }
        }
        let d = roadmap_tile_descriptor(&img);
        let norm: f32 = d.iter().map(|v| v * v).sum();
        assert!((norm - 1.0).abs() < 1e-4);
        let (best, _) = d.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        // The building is in the upper-right quarter.
        assert!(best % BEV_GRID >= BEV_GRID / 2 && best / BEV_GRID < BEV_GRID / 2, "cell {best}");
    }
}
