//! KITTI-360 calibration of the synthetic rig: camera -> velodyne, cameras -> pose,
//! rectified perspective intrinsics (at the written image size) and the MEI fisheye
//! models, written by the reader's own writer ([`magvlaq_data::calib::write_calibration`]).

use std::collections::BTreeMap;
use std::path::Path;

use magvlaq_data::calib::{write_calibration, Kitti360Calib, Mat4, Perspective, FISHEYE_FILES};

use crate::camera::{Mei, Pinhole};
use crate::error::SynthError;
use crate::rig::{relative, Rig, Rt};

/// A 3x4 rigid transform as the reader's 4x4.
fn mat4(m: &Rt) -> Mat4 {
    [m[0], m[1], m[2], [0.0, 0.0, 0.0, 1.0]]
}

/// The rig's calibration: camera 00 -> velodyne, each camera -> IMU/pose, image_00's
/// rectified intrinsics (identity rectification), the fisheye model for both side cameras.
pub fn kitti360_calib(rig: &Rig, cam: &Pinhole, fisheye: &Mei) -> Kitti360Calib {
    let cameras =
        [("image_00", &rig.cam00), ("image_01", &rig.cam01), ("image_02", &rig.cam02), ("image_03", &rig.cam03)];
    let cam_to_pose: BTreeMap<String, Mat4> =
        cameras.iter().map(|(name, m)| (name.to_string(), mat4(&relative(m, &rig.imu)))).collect();
    let perspective = Perspective {
        size: [cam.width, cam.height],
        r_rect: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        p_rect: [[cam.fx, 0.0, cam.cx, 0.0], [0.0, cam.fy, cam.cy, 0.0], [0.0, 0.0, 1.0, 0.0]],
    };
    Kitti360Calib {
        cam0_to_velo: mat4(&relative(&rig.cam00, &rig.velodyne)),
        cam_to_pose,
        perspective: Some(perspective),
        fisheye: FISHEYE_FILES.iter().map(|(camera, _)| (camera.to_string(), *fisheye)).collect(),
    }
}

/// Writes the whole `calibration/` folder.
pub fn write_all(dir: &Path, rig: &Rig, cam: &Pinhole, fisheye: &Mei) -> Result<(), SynthError> {
    write_calibration(dir, &kitti360_calib(rig, cam, fisheye))?;
    Ok(())
}
