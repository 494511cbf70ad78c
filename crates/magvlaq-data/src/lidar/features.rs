//! Utonia's 9 input channels per sampled point: `[x, y, z] * 0.2`, RGB in [0, 1], normal
//! (the MAG-VLAQ order `cat([coord, rgb, normal])`). A missing or dropped channel group is
//! zeros, as in the reference.

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::lidar::grid::{grid_sample_voxel, GridSampleMode, UTONIA_VOXEL_M};
use crate::lidar::normals::{estimate_normals, DEFAULT_NORMAL_K};

/// Channels of the Utonia input.
pub const UTONIA_IN_CHANNELS: usize = 9;
/// The LiDAR sits at the origin of its own frame; normals point to it.
pub const SENSOR_ORIGIN: [f32; 3] = [0.0; 3];

/// How a scan becomes Utonia input.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UtoniaInputConfig {
    pub sampling: GridSampleMode,
    pub normal_k: usize,
    /// Feed the RGB channels (zeros when false or when no colours are given).
    pub use_rgb: bool,
    /// Feed the normal channels (zeros when false).
    pub use_normals: bool,
    /// Voxel size in metres of the input sampling (the reference: 0.05). A property of the
    /// encoder a model was trained with: take it from the model's LiDAR config.
    pub voxel_m: f32,
    /// Rotate each scan about the vertical axis by the vehicle heading first, so that x
    /// points east and y north, as the aerial tiles do (the sample must carry its heading).
    /// Not the reference, which feeds the sensor frame and augments with a full yaw
    /// rotation; a documented choice of the demo preset (README, training findings).
    pub north_up: bool,
    /// Keep only the points within a square of this side (metres) centred on the sensor,
    /// in the frame fed (north-up: aligned with the tiles); 0 keeps the whole scan (the
    /// reference). Normals are still estimated on the whole scan. Not the reference: an
    /// aerial tile shows ~31 m around the vehicle, a scan reaches 50 m and more, so most
    /// LiDAR tokens describe ground the tile does not show.
    pub crop_m: f32,
}

impl Default for UtoniaInputConfig {
    fn default() -> Self {
        Self {
            sampling: GridSampleMode::FirstInOrder,
            normal_k: DEFAULT_NORMAL_K,
            use_rgb: true,
            use_normals: true,
            voxel_m: UTONIA_VOXEL_M,
            north_up: false,
            crop_m: 0.0,
        }
    }
}

/// One scan ready for Utonia, `M` sampled points.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct UtoniaInput {
    /// Scaled coordinates `[M][3]`.
    pub coord: Vec<[f32; 3]>,
    /// Grid coordinates `[M][3]`, non-negative.
    pub grid: Vec<[i32; 3]>,
    /// Features `[M][9]`: scaled xyz, rgb, normal.
    pub feat: Vec<[f32; UTONIA_IN_CHANNELS]>,
}

impl UtoniaInput {
    pub fn len(&self) -> usize {
        self.coord.len()
    }
    pub fn is_empty(&self) -> bool {
        self.coord.is_empty()
    }
}

/// Builds Utonia input from a scan `[N][3]` (velodyne frame, metres) and optional
/// per-point colours `[N][3]` in [0, 1]. Normals are estimated on the full scan before
/// sampling, as the reference does.
pub fn utonia_input(points: &[[f32; 3]], colours: Option<&[[f32; 3]]>, cfg: &UtoniaInputConfig) -> Result<UtoniaInput> {
    if let Some(c) = colours {
        if c.len() != points.len() {
            return Err(DataError::BadConfig(format!("{} colours for {} points", c.len(), points.len())));
        }
    }
    if let Some((i, far)) = crate::points::first_out_of_range(points) {
        return Err(DataError::BadConfig(format!(
            "LiDAR point {i} lies {far} m from the sensor on one axis, beyond {} m",
            crate::points::MAX_POINT_COORD_M
        )));
    }
    let normals = if cfg.use_normals { Some(estimate_normals(points, cfg.normal_k, SENSOR_ORIGIN)?) } else { None };
    if !(cfg.voxel_m.is_finite() && cfg.voxel_m > 0.0) {
        return Err(DataError::BadConfig(format!("LiDAR voxel size {} m: must be positive", cfg.voxel_m)));
    }
    if !(cfg.crop_m.is_finite() && cfg.crop_m >= 0.0) {
        return Err(DataError::BadConfig(format!("LiDAR crop {} m: must be 0 (off) or positive", cfg.crop_m)));
    }
    // Points kept by the crop, as indices into `points` (all of them without one).
    let kept: Option<Vec<usize>> = (cfg.crop_m > 0.0).then(|| {
        let half = cfg.crop_m / 2.0;
        (0..points.len()).filter(|&i| points[i][0].abs() <= half && points[i][1].abs() <= half).collect()
    });
    let cropped: Option<Vec<[f32; 3]>> = kept.as_ref().map(|k| k.iter().map(|&i| points[i]).collect());
    if cropped.as_ref().is_some_and(Vec::is_empty) && !points.is_empty() {
        return Err(DataError::BadConfig(format!(
            "no LiDAR point of {} lies within the {} m crop around the sensor",
            points.len(),
            cfg.crop_m
        )));
    }
    let s = grid_sample_voxel(cropped.as_deref().unwrap_or(points), cfg.sampling, cfg.voxel_m);
    let feat = s
        .indices
        .iter()
        .map(|&i| kept.as_ref().map_or(i, |k| k[i]))
        .zip(&s.coord)
        .map(|(i, c)| {
            let rgb = if cfg.use_rgb { colours.map_or([0.0; 3], |col| col[i]) } else { [0.0; 3] };
            let n = normals.as_ref().map_or([0.0; 3], |n| n[i]);
            [c[0], c[1], c[2], rgb[0], rgb[1], rgb[2], n[0], n[1], n[2]]
        })
        .collect();
    Ok(UtoniaInput { coord: s.coord, grid: s.grid, feat })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::grid::UTONIA_GLOBAL_SCALE;

    fn ground() -> Vec<[f32; 3]> {
        (0..900).map(|i| [(i % 30) as f32 * 0.1, (i / 30) as f32 * 0.1, -1.7]).collect()
    }

    #[test]
    fn channels_are_coord_rgb_normal() {
        let pts = ground();
        let cols: Vec<[f32; 3]> = pts.iter().map(|p| [p[0] / 3.0, 0.5, 1.0]).collect();
        let x = utonia_input(&pts, Some(&cols), &UtoniaInputConfig::default()).unwrap();
        // 10 cm spacing is coarser than the 5 cm grid: nothing merges.
        assert_eq!(x.len(), 900);
        for (k, f) in x.feat.iter().enumerate() {
            assert_eq!(&f[0..3], &x.coord[k]);
            assert!((f[2] + 0.34).abs() < 1e-6, "z scaled by 0.2");
            assert_eq!(f[4], 0.5);
            assert!((f[8] - 1.0).abs() < 1e-5, "ground normal +z toward the sensor");
        }
    }

    #[test]
    fn dropped_groups_are_zeros() {
        let pts = ground();
        let cols = vec![[1.0; 3]; pts.len()];
        let cfg = UtoniaInputConfig { use_rgb: false, use_normals: false, ..Default::default() };
        let x = utonia_input(&pts, Some(&cols), &cfg).unwrap();
        assert!(x.feat.iter().all(|f| f[3..].iter().all(|v| *v == 0.0)));
        let x = utonia_input(&pts, None, &UtoniaInputConfig::default()).unwrap();
        assert!(x.feat.iter().all(|f| f[3..6].iter().all(|v| *v == 0.0)), "no camera: black");
        assert!(utonia_input(&pts, Some(&cols[..3]), &UtoniaInputConfig::default()).is_err());
    }

    #[test]
    fn the_crop_keeps_the_square_around_the_sensor_with_its_colours_and_normals() {
        // A 3 m x 3 m patch from (0, 0) at 10 cm; a 2 m crop keeps x, y in [0, 1].
        let pts = ground();
        let cols: Vec<[f32; 3]> = pts.iter().map(|p| [p[0] / 3.0, p[1] / 3.0, 1.0]).collect();
        let cfg = UtoniaInputConfig { crop_m: 2.0, ..Default::default() };
        let x = utonia_input(&pts, Some(&cols), &cfg).unwrap();
        assert_eq!(x.len(), 11 * 11, "x, y in 0.0, 0.1, ..., 1.0");
        let scale = UTONIA_GLOBAL_SCALE;
        for f in &x.feat {
            let (px, py) = (f[0] / scale, f[1] / scale);
            assert!(px <= 1.0 + 1e-4 && py <= 1.0 + 1e-4, "({px}, {py}) outside the crop");
            assert!((f[3] - px / 3.0).abs() < 1e-4 && (f[4] - py / 3.0).abs() < 1e-4, "colour of its own point");
            assert!((f[8] - 1.0).abs() < 1e-5, "normals from the whole scan");
        }
        let far: Vec<[f32; 3]> = pts.iter().map(|p| [p[0] + 10.0, p[1], p[2]]).collect();
        let e = utonia_input(&far, None, &cfg).unwrap_err().to_string();
        assert!(e.contains("crop"), "{e}");
        assert!(utonia_input(&pts, None, &UtoniaInputConfig { crop_m: -1.0, ..Default::default() }).is_err());
    }
}
