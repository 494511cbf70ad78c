//! Camera models (pinhole for image_00, MEI omnidirectional for the side fisheyes) and
//! rendering through the ray caster.

use rayon::prelude::*;

use crate::color::Rgb;
use crate::config::CameraConfig;
use crate::math::V3;
use crate::rig::{sensor_dir_to_world, sensor_to_world, Mount};
use crate::shading;
use crate::trajectory::Pose;
use crate::world::World;

/// Maximum camera ray length (m).
pub const CAMERA_RANGE_M: f32 = 800.0;
/// A pinhole camera; pixel (u, v) with integer values at pixel centres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Pinhole {
    pub fn new(cfg: &CameraConfig) -> Self {
        let fx = f64::from(cfg.width) / 2.0 / (cfg.hfov_deg.to_radians() / 2.0).tan();
        Self {
            width: cfg.width,
            height: cfg.height,
            fx,
            fy: fx,
            cx: (f64::from(cfg.width) - 1.0) / 2.0,
            cy: (f64::from(cfg.height) - 1.0) / 2.0,
        }
    }

    /// Ray direction (camera frame, not normalised) through pixel (u, v).
    pub fn ray(&self, u: f64, v: f64) -> [f64; 3] {
        [(u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0]
    }

    /// Pixel of a camera-frame point in front of the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        if p[2] <= 1e-6 {
            return None;
        }
        Some([self.fx * p[0] / p[2] + self.cx, self.fy * p[1] / p[2] + self.cy])
    }
}

/// The unified (MEI) omnidirectional model with radial-tangential distortion (the
/// layout's camera model, owned by the reader: projection and unprojection live there).
pub use magvlaq_data::calib::MeiCamera as Mei;

fn v3(a: [f64; 3]) -> V3 {
    V3::new(a[0] as f32, a[1] as f32, a[2] as f32)
}

/// Renders image_00 (RGB8, row-major).
pub fn render_pinhole(world: &World, cam: &Pinhole, mount: &Mount, pose: &Pose) -> Vec<u8> {
    let origin = v3(sensor_to_world(mount, [pose.x, pose.y], pose.yaw, [0.0; 3]));
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = vec![0u8; w * h * 3];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            let d = v3(sensor_dir_to_world(mount, pose.yaw, cam.ray(u as f64, v as f64))).normalized();
            let c = shading::camera_ray(world, origin, d, CAMERA_RANGE_M);
            row[u * 3..u * 3 + 3].copy_from_slice(&c.to_u8());
        }
    });
    out
}

/// Renders one fisheye view (RGB8, black outside the image circle).
pub fn render_fisheye(world: &World, cam: &Mei, mount: &Mount, pose: &Pose) -> Vec<u8> {
    let origin = v3(sensor_to_world(mount, [pose.x, pose.y], pose.yaw, [0.0; 3]));
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = vec![0u8; w * h * 3];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            let c = match cam.unproject(u as f64, v as f64) {
                Some(r) => {
                    let d = v3(sensor_dir_to_world(mount, pose.yaw, r)).normalized();
                    shading::camera_ray(world, origin, d, CAMERA_RANGE_M)
                }
                None => Rgb::default(),
            };
            row[u * 3..u * 3 + 3].copy_from_slice(&c.to_u8());
        }
    });
    out
}

/// Two equally sized RGB8 images side by side.
pub fn concat_side_by_side(left: &[u8], right: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(left.len() + right.len());
    for row in 0..h {
        out.extend_from_slice(&left[row * w * 3..(row + 1) * w * 3]);
        out.extend_from_slice(&right[row * w * 3..(row + 1) * w * 3]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinhole_fov() {
        let cfg = crate::SynthConfig::preset(crate::Preset::Tiny, 0).camera;
        let p = Pinhole::new(&cfg);
        let edge = p.project([1.0, 0.0, 1.0]).expect("45 degrees right");
        assert!((edge[0] - (f64::from(cfg.width) - 0.5)).abs() < 0.6, "{edge:?}");
    }
}
