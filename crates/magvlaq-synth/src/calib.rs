//! KITTI-360 calibration files: camera -> velodyne, cameras -> pose, rectified
//! perspective intrinsics (at the written image size) and the MEI fisheye YAMLs.

use std::path::Path;

use magvlaq_data::calib::{CAM_TO_POSE_FILE, CAM_TO_VELO_FILE, FISHEYE_FILES, PERSPECTIVE_FILE};

use crate::camera::{Mei, Pinhole};
use crate::error::SynthError;
use crate::io::{sci, write_atomic};
use crate::rig::{relative, Rig, Rt};

fn rt_values(m: &Rt) -> String {
    m.iter().flat_map(|row| row.iter()).map(|v| sci(*v)).collect::<Vec<_>>().join(" ")
}

/// `calib_cam_to_velo.txt`: one line of 12 values (camera 00 -> velodyne, 3x4).
pub fn cam_to_velo(rig: &Rig) -> String {
    format!("{}\n", rt_values(&relative(&rig.cam00, &rig.velodyne)))
}

/// `calib_cam_to_pose.txt`: `image_0k: <12 values>` per camera (camera -> IMU/pose).
pub fn cam_to_pose(rig: &Rig) -> String {
    let mut s = String::new();
    for (name, m) in
        [("image_00", &rig.cam00), ("image_01", &rig.cam01), ("image_02", &rig.cam02), ("image_03", &rig.cam03)]
    {
        s.push_str(&format!("{name}: {}\n", rt_values(&relative(m, &rig.imu))));
    }
    s
}

/// `perspective.txt`: S_rect_00, R_rect_00 and P_rect_00 of the written image_00 size.
pub fn perspective(cam: &Pinhole) -> String {
    let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let p = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    let join = |v: &[f64]| v.iter().map(|x| sci(*x)).collect::<Vec<_>>().join(" ");
    format!(
        "S_rect_00: {} {}\nR_rect_00: {}\nP_rect_00: {}\n",
        sci(f64::from(cam.width)),
        sci(f64::from(cam.height)),
        join(&r),
        join(&p)
    )
}

/// A fisheye YAML in KITTI-360's OpenCV style.
pub fn fisheye_yaml(name: &str, m: &Mei) -> String {
    format!(
        "%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: {name}\nimage_width: {}\nimage_height: {}\nmirror_parameters:\n   xi: {}\ndistortion_parameters:\n   k1: {}\n   k2: {}\n   p1: {}\n   p2: {}\nprojection_parameters:\n   gamma1: {}\n   gamma2: {}\n   u0: {}\n   v0: {}\n",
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

/// Writes the whole `calibration/` folder.
pub fn write_all(dir: &Path, rig: &Rig, cam: &Pinhole, fisheye: &Mei) -> Result<(), SynthError> {
    crate::io::mkdirs(dir)?;
    write_atomic(&dir.join(CAM_TO_VELO_FILE), cam_to_velo(rig).as_bytes())?;
    write_atomic(&dir.join(CAM_TO_POSE_FILE), cam_to_pose(rig).as_bytes())?;
    write_atomic(&dir.join(PERSPECTIVE_FILE), perspective(cam).as_bytes())?;
    for (camera, file) in FISHEYE_FILES {
        write_atomic(&dir.join(file), fisheye_yaml(camera, fisheye).as_bytes())?;
    }
    Ok(())
}
