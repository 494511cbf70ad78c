//! KITTI-360 calibration: camera 00 <-> velodyne, cameras -> pose, the rectified
//! perspective intrinsics of camera 00 and the MEI fisheye models of cameras 02/03.
//! Used to colour LiDAR points from the ground camera.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// File names inside `<root>/calibration/`.
pub const CAM_TO_VELO_FILE: &str = "calib_cam_to_velo.txt";
pub const CAM_TO_POSE_FILE: &str = "calib_cam_to_pose.txt";
pub const PERSPECTIVE_FILE: &str = "perspective.txt";
pub const FISHEYE_FILES: [(&str, &str); 2] = [("image_02", "image_02.yaml"), ("image_03", "image_03.yaml")];

/// A rigid transform as a row-major 4x4 matrix.
pub type Mat4 = [[f64; 4]; 4];

/// The MEI (unified omnidirectional) model of a KITTI-360 fisheye camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeiCamera {
    pub xi: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub gamma1: f64,
    pub gamma2: f64,
    pub u0: f64,
    pub v0: f64,
    pub width: u32,
    pub height: u32,
}

/// Rectified perspective intrinsics of camera 00.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Perspective {
    /// 3x4 projection of the rectified camera, row-major.
    pub p_rect: [[f64; 4]; 3],
    /// 3x3 rectifying rotation.
    pub r_rect: [[f64; 3]; 3],
    /// Image size `[w, h]` the intrinsics refer to.
    pub size: [u32; 2],
}

/// The calibration of one KITTI360-AG root.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Kitti360Calib {
    /// Camera 00 -> velodyne.
    pub cam0_to_velo: Mat4,
    /// Camera name (`image_00` ..) -> pose (IMU) frame.
    pub cam_to_pose: BTreeMap<String, Mat4>,
    pub perspective: Option<Perspective>,
    pub fisheye: BTreeMap<String, MeiCamera>,
}

fn bad(path: &Path, reason: impl Into<String>) -> DataError {
    DataError::BadCalibration { path: path.to_path_buf(), reason: reason.into() }
}

fn parse_numbers(path: &Path, text: &str, n: usize, what: &str) -> Result<Vec<f64>> {
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| bad(path, format!("{what}: {t:?} is not a number"))))
        .collect::<Result<_>>()?;
    if v.len() != n {
        return Err(bad(path, format!("{what}: {} numbers, expected {n}", v.len())));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(bad(path, format!("{what}: non-finite value")));
    }
    Ok(v)
}

fn mat34_to_4(v: &[f64]) -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for r in 0..3 {
        m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
    }
    m[3][3] = 1.0;
    m
}

/// `name: numbers` lines of a KITTI calibration text.
fn named_lines(text: &str) -> BTreeMap<String, String> {
    text.lines().filter_map(|l| l.split_once(':')).map(|(k, v)| (k.trim().to_string(), v.trim().to_string())).collect()
}

fn read(path: &Path) -> Result<String> {
    if !path.is_file() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), hint: "KITTI-360 calibration file".into() });
    }
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}

/// Parses the flat scalar leaves of an OpenCV YAML file (`key: value` at any depth).
fn yaml_scalars(text: &str) -> BTreeMap<String, String> {
    text.lines()
        .filter(|l| !l.trim_start().starts_with('%') && !l.trim_start().starts_with('#'))
        .filter_map(|l| l.split_once(':'))
        .filter(|(_, v)| !v.trim().is_empty())
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

fn parse_mei(path: &Path, text: &str) -> Result<MeiCamera> {
    let s = yaml_scalars(text);
    if let Some(model) = s.get("model_type") {
        if model != "MEI" {
            return Err(bad(path, format!("model_type {model:?}, expected MEI")));
        }
    }
    let f = |k: &str| -> Result<f64> {
        let v = s.get(k).ok_or_else(|| bad(path, format!("missing key {k}")))?;
        v.parse::<f64>().map_err(|_| bad(path, format!("{k}: {v:?} is not a number")))
    };
    let u = |k: &str| -> Result<u32> {
        let v = s.get(k).ok_or_else(|| bad(path, format!("missing key {k}")))?;
        v.parse::<u32>().map_err(|_| bad(path, format!("{k}: {v:?} is not an integer")))
    };
    Ok(MeiCamera {
        xi: f("xi")?,
        k1: f("k1")?,
        k2: f("k2")?,
        p1: f("p1")?,
        p2: f("p2")?,
        gamma1: f("gamma1")?,
        gamma2: f("gamma2")?,
        u0: f("u0")?,
        v0: f("v0")?,
        width: u("image_width")?,
        height: u("image_height")?,
    })
}

impl Kitti360Calib {
    /// Reads `<dir>/calib_cam_to_velo.txt` (required), `calib_cam_to_pose.txt`,
    /// `perspective.txt` and `image_0{2,3}.yaml` (each optional).
    pub fn read(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(DataError::MissingDir { path: dir.to_path_buf(), hint: "KITTI-360 calibration folder".into() });
        }
        let p = dir.join(CAM_TO_VELO_FILE);
        let v = parse_numbers(&p, &read(&p)?, 12, "camera 00 -> velodyne")?;
        let cam0_to_velo = mat34_to_4(&v);
        let mut cam_to_pose = BTreeMap::new();
        let p = dir.join(CAM_TO_POSE_FILE);
        if p.is_file() {
            for (k, v) in named_lines(&read(&p)?) {
                cam_to_pose.insert(k.clone(), mat34_to_4(&parse_numbers(&p, &v, 12, &k)?));
            }
        }
        let p = dir.join(PERSPECTIVE_FILE);
        let perspective = if p.is_file() { Some(parse_perspective(&p, &read(&p)?)?) } else { None };
        let mut fisheye = BTreeMap::new();
        for (cam, file) in FISHEYE_FILES {
            let p = dir.join(file);
            if p.is_file() {
                fisheye.insert(cam.to_string(), parse_mei(&p, &read(&p)?)?);
            }
        }
        Ok(Self { cam0_to_velo, cam_to_pose, perspective, fisheye })
    }

    /// Velodyne -> camera 00 (the inverse of the rigid `cam0_to_velo`).
    pub fn velo_to_cam0(&self) -> Mat4 {
        invert_rigid(&self.cam0_to_velo)
    }

    /// Projects velodyne points into the rectified camera-00 image at `image_size`
    /// (the intrinsics are rescaled from the size they were given for). Returns pixel
    /// `(u, v)` and depth for each point in front of the camera and inside the image.
    /// points: [N][x, y, z] -> [N] Option<(u, v, depth)>
    pub fn project_to_image00(&self, points: &[[f32; 3]], image_size: [u32; 2]) -> Option<Vec<Option<[f32; 3]>>> {
        let persp = self.perspective?;
        let t = self.velo_to_cam0();
        let sx = f64::from(image_size[0]) / f64::from(persp.size[0].max(1));
        let sy = f64::from(image_size[1]) / f64::from(persp.size[1].max(1));
        let out = points
            .iter()
            .map(|p| {
                let p = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
                let c: Vec<f64> = (0..3).map(|r| t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3]).collect();
                let rc: Vec<f64> = (0..3).map(|r| (0..3).map(|k| persp.r_rect[r][k] * c[k]).sum()).collect();
                let h: Vec<f64> = (0..3)
                    .map(|r| (0..3).map(|k| persp.p_rect[r][k] * rc[k]).sum::<f64>() + persp.p_rect[r][3])
                    .collect();
                if h[2] <= MIN_DEPTH_M {
                    return None;
                }
                let u = h[0] / h[2] * sx;
                let v = h[1] / h[2] * sy;
                let inside = u >= 0.0 && v >= 0.0 && u < f64::from(image_size[0]) && v < f64::from(image_size[1]);
                inside.then_some([u as f32, v as f32, h[2] as f32])
            })
            .collect();
        Some(out)
    }
}

impl Kitti360Calib {
    /// Velodyne -> fisheye camera `cam` ("image_02" / "image_03"):
    /// inv(cam_to_pose[cam]) * cam_to_pose["image_00"] * velo_to_cam0, as the reference.
    pub fn velo_to_camera(&self, cam: &str) -> Option<Mat4> {
        let cam_pose = self.cam_to_pose.get(cam)?;
        let cam0_pose = self.cam_to_pose.get("image_00")?;
        Some(matmul4(&matmul4(&invert_rigid(cam_pose), cam0_pose), &self.velo_to_cam0()))
    }

    /// Projects velodyne points into fisheye camera `cam` (MEI model, tangential terms
    /// ignored as in the reference) at `image_size`. Returns `(u, v, depth)` for points in
    /// front of the camera (depth > 0.1 m) that land inside the image.
    /// points: [N][x, y, z] -> [N] Option<(u, v, depth)>
    pub fn project_to_fisheye(
        &self,
        cam: &str,
        points: &[[f32; 3]],
        image_size: [u32; 2],
    ) -> Option<Vec<Option<[f32; 3]>>> {
        let m = self.fisheye.get(cam)?;
        let t = self.velo_to_camera(cam)?;
        let sx = f64::from(image_size[0]) / f64::from(m.width.max(1));
        let sy = f64::from(image_size[1]) / f64::from(m.height.max(1));
        let out = points
            .iter()
            .map(|p| {
                let p = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
                let c: Vec<f64> = (0..3).map(|r| t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3]).collect();
                if c[2] <= MIN_DEPTH_M {
                    return None;
                }
                let norm = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt().max(1e-8);
                let (x, y, z) = (c[0] / norm, c[1] / norm, c[2] / norm);
                let denom = z + m.xi;
                let (x, y) = (x / denom, y / denom);
                let ro2 = x * x + y * y;
                let distort = 1.0 + m.k1 * ro2 + m.k2 * ro2 * ro2;
                let u = (m.gamma1 * x * distort + m.u0) * sx;
                let v = (m.gamma2 * y * distort + m.v0) * sy;
                let inside = u >= 0.0 && v >= 0.0 && u < f64::from(image_size[0]) && v < f64::from(image_size[1]);
                inside.then_some([u as f32, v as f32, c[2] as f32])
            })
            .collect();
        Some(out)
    }
}

/// Product of two 4x4 matrices.
pub fn matmul4(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            out[r][c] = (0..4).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    out
}

/// Points closer than this to the image plane are not projected.
pub const MIN_DEPTH_M: f64 = 0.1;

fn parse_perspective(path: &Path, text: &str) -> Result<Perspective> {
    let lines = named_lines(text);
    let get = |k: &str| lines.get(k).ok_or_else(|| bad(path, format!("missing {k}")));
    let p = parse_numbers(path, get("P_rect_00")?, 12, "P_rect_00")?;
    let r = match lines.get("R_rect_00") {
        Some(v) => parse_numbers(path, v, 9, "R_rect_00")?,
        None => vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    };
    let s = parse_numbers(path, get("S_rect_00")?, 2, "S_rect_00")?;
    if s[0] < 1.0 || s[1] < 1.0 {
        return Err(bad(path, "S_rect_00: image size must be positive"));
    }
    let mut p_rect = [[0.0; 4]; 3];
    let mut r_rect = [[0.0; 3]; 3];
    for i in 0..3 {
        p_rect[i].copy_from_slice(&p[4 * i..4 * i + 4]);
        r_rect[i].copy_from_slice(&r[3 * i..3 * i + 3]);
    }
    Ok(Perspective { p_rect, r_rect, size: [s[0] as u32, s[1] as u32] })
}

/// Inverse of a rigid transform [R t; 0 1] -> [R^T -R^T t; 0 1].
pub fn invert_rigid(m: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            out[r][c] = m[c][r];
        }
        out[r][3] = -(0..3).map(|k| m[k][r] * m[k][3]).sum::<f64>();
    }
    out[3][3] = 1.0;
    out
}

/// C-style scientific notation with 16 fraction digits (`2.2134047507854890e+00`), as
/// KITTI-360's own calibration files write numbers; 17 significant digits, so a written
/// value reads back exactly.
pub fn sci(x: f64) -> String {
    let s = format!("{x:.16e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let e: i32 = exp.parse().unwrap_or(0);
            let sign = if e < 0 { '-' } else { '+' };
            format!("{mantissa}e{sign}{:02}", e.abs())
        }
        None => s,
    }
}

fn sci_join(values: impl IntoIterator<Item = f64>) -> String {
    values.into_iter().map(sci).collect::<Vec<_>>().join(" ")
}

/// A fisheye YAML in KITTI-360's OpenCV style.
pub fn fisheye_yaml(camera: &str, m: &MeiCamera) -> String {
    format!(
        "%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: {camera}\nimage_width: {}\nimage_height: {}\nmirror_parameters:\n   xi: {}\ndistortion_parameters:\n   k1: {}\n   k2: {}\n   p1: {}\n   p2: {}\nprojection_parameters:\n   gamma1: {}\n   gamma2: {}\n   u0: {}\n   v0: {}\n",
        m.width,
        m.height,
        sci(m.xi),
        sci(m.k1),
        sci(m.k2),
        sci(m.p1),
        sci(m.p2),
        sci(m.gamma1),
        sci(m.gamma2),
        sci(m.u0),
        sci(m.v0)
    )
}

/// Writes a calibration folder in KITTI-360's format (fixtures and the synthetic world):
/// `calib_cam_to_velo.txt`, and where `calib` has them `calib_cam_to_pose.txt`,
/// `perspective.txt` and the fisheye YAMLs; numbers in [`sci`] notation. Returns the files
/// written.
pub fn write_calibration(dir: &Path, calib: &Kitti360Calib) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let row34 = |m: &Mat4| sci_join(m.iter().take(3).flatten().copied());
    let mut files = vec![(dir.join(CAM_TO_VELO_FILE), format!("{}\n", row34(&calib.cam0_to_velo)))];
    if !calib.cam_to_pose.is_empty() {
        let text: String = calib.cam_to_pose.iter().map(|(k, m)| format!("{k}: {}\n", row34(m))).collect();
        files.push((dir.join(CAM_TO_POSE_FILE), text));
    }
    if let Some(p) = &calib.perspective {
        let text = format!(
            "S_rect_00: {} {}\nR_rect_00: {}\nP_rect_00: {}\n",
            sci(f64::from(p.size[0])),
            sci(f64::from(p.size[1])),
            sci_join(p.r_rect.iter().flatten().copied()),
            sci_join(p.p_rect.iter().flatten().copied())
        );
        files.push((dir.join(PERSPECTIVE_FILE), text));
    }
    for (cam, file) in FISHEYE_FILES {
        if let Some(m) = calib.fisheye.get(cam) {
            files.push((dir.join(file), fisheye_yaml(cam, m)));
        }
    }
    let mut written = Vec::new();
    for (path, text) in files {
        crate::atomic::write_atomic(&path, text.as_bytes())?;
        written.push(path);
    }
    Ok(written)
}

mod mei;

#[cfg(test)]
mod tests;
