//! The sensor rig in KITTI-360 geometry: where the cameras, the velodyne and the IMU sit
//! on the vehicle, and the extrinsics written to the calibration files.
//!
//! Vehicle ground frame: origin on the ground below the velodyne, x forward, y left,
//! z up. Velodyne and IMU (pose) frames have the same axes. Camera frames: x right,
//! y down, z forward (optical axis).

use crate::config::SynthConfig;
use crate::math::{mat3_mul, mat3_mul_vec, mat3_transpose, rot_z, Mat3};

/// Height of the IMU / pose frame above ground (m).
pub const IMU_HEIGHT_M: f64 = 0.93;
/// Lateral offset of the side fisheye cameras (m).
pub const FISHEYE_SIDE_M: f64 = 0.85;
/// Height of the side fisheye cameras (m).
pub const FISHEYE_HEIGHT_M: f64 = 1.6;
/// Stereo baseline of the (unwritten) image_01 (m).
pub const STEREO_BASELINE_M: f64 = 0.6;

/// A sensor mounted on the vehicle: axes and position in the vehicle ground frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Columns are the sensor axes in vehicle coordinates (sensor -> vehicle).
    pub rot: Mat3,
    pub pos: [f64; 3],
}

/// A 3x4 rigid transform, row-major `[R | t]`.
pub type Rt = [[f64; 4]; 3];

/// Forward camera axes: x right (-y_v), y down (-z_v), z forward (x_v).
const CAM_FORWARD: Mat3 = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
/// Left-facing camera: z left (y_v), y down, x forward.
const CAM_LEFT: Mat3 = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]];
/// Right-facing camera: z right (-y_v), y down, x backward.
const CAM_RIGHT: Mat3 = [[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]];
const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// All sensors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rig {
    pub cam00: Mount,
    pub cam01: Mount,
    pub cam02: Mount,
    pub cam03: Mount,
    pub velodyne: Mount,
    pub imu: Mount,
}

impl Rig {
    pub fn new(cfg: &SynthConfig) -> Self {
        let cam = &cfg.camera;
        let velo_h = cfg.lidar.height_m;
        Self {
            cam00: Mount { rot: CAM_FORWARD, pos: [cam.forward_m, 0.0, cam.height_m] },
            cam01: Mount { rot: CAM_FORWARD, pos: [cam.forward_m, -STEREO_BASELINE_M, cam.height_m] },
            cam02: Mount { rot: CAM_LEFT, pos: [cam.forward_m, FISHEYE_SIDE_M, FISHEYE_HEIGHT_M] },
            cam03: Mount { rot: CAM_RIGHT, pos: [cam.forward_m, -FISHEYE_SIDE_M, FISHEYE_HEIGHT_M] },
            velodyne: Mount { rot: IDENTITY, pos: [0.0, 0.0, velo_h] },
            imu: Mount { rot: IDENTITY, pos: [0.0, 0.0, IMU_HEIGHT_M] },
        }
    }
}

/// The transform taking coordinates in `from` to coordinates in `to`.
pub fn relative(from: &Mount, to: &Mount) -> Rt {
    let to_t = mat3_transpose(&to.rot);
    let r = mat3_mul(&to_t, &from.rot);
    let d = [from.pos[0] - to.pos[0], from.pos[1] - to.pos[1], from.pos[2] - to.pos[2]];
    let t = mat3_mul_vec(&to_t, d);
    [[r[0][0], r[0][1], r[0][2], t[0]], [r[1][0], r[1][1], r[1][2], t[1]], [r[2][0], r[2][1], r[2][2], t[2]]]
}

/// A point in sensor coordinates to the world (local metric frame) for a vehicle pose.
pub fn sensor_to_world(m: &Mount, pose_xy: [f64; 2], yaw: f64, p: [f64; 3]) -> [f64; 3] {
    let v = mat3_mul_vec(&m.rot, p);
    let v = [v[0] + m.pos[0], v[1] + m.pos[1], v[2] + m.pos[2]];
    let w = mat3_mul_vec(&rot_z(yaw), v);
    [w[0] + pose_xy[0], w[1] + pose_xy[1], w[2]]
}

/// A direction in sensor coordinates to the world.
pub fn sensor_dir_to_world(m: &Mount, yaw: f64, d: [f64; 3]) -> [f64; 3] {
    mat3_mul_vec(&rot_z(yaw), mat3_mul_vec(&m.rot, d))
}
