//! The ego frame's sensors: the six cameras and LIDAR_TOP, mounted as nuScenes mounts
//! them.

use super::*;

/// Mounting yaw of each camera (degrees, counter-clockwise from forward).
pub const CAMERA_YAWS_DEG: [f64; 6] = [55.0, 0.0, -55.0, 110.0, 180.0, -110.0];
/// Camera positions in the ego frame (x forward, y left; m), roughly nuScenes'.
pub(super) const CAMERA_XY_M: [[f64; 2]; 6] =
    [[1.52, 0.49], [1.70, 0.0], [1.55, -0.49], [1.04, 0.48], [0.03, 0.0], [1.04, -0.48]];
/// LIDAR_TOP position in the ego frame (x forward; m); its height is configured.
pub(super) const LIDAR_X_M: f64 = 0.94;

/// The six cameras and LIDAR_TOP in the ego frame.
#[derive(Debug, Clone)]
pub struct NuscenesRig {
    pub lidar: Mount,
    pub cameras: [Mount; 6],
    pub pinhole: Pinhole,
    pub lidar_cfg: LidarConfig,
}

impl NuscenesRig {
    pub fn new(cfg: &SynthConfig) -> Self {
        let n = &cfg.nuscenes;
        // Columns: sensor x right, y forward, z up, in ego coordinates.
        let lidar_rot: Mat3 = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        let cameras = std::array::from_fn(|i| {
            let (s, c) = CAMERA_YAWS_DEG[i].to_radians().sin_cos();
            // Columns: x right, y down, z along the optical axis.
            let rot: Mat3 = [[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]];
            Mount { rot, pos: [CAMERA_XY_M[i][0], CAMERA_XY_M[i][1], n.camera_height_m] }
        });
        let cam_cfg = CameraConfig {
            width: n.camera_width,
            height: n.camera_height,
            hfov_deg: n.camera_hfov_deg,
            height_m: n.camera_height_m,
            ..cfg.camera.clone()
        };
        let lidar_cfg = LidarConfig {
            beams: n.lidar_beams,
            elevation_max_deg: n.lidar_elevation_max_deg,
            elevation_min_deg: n.lidar_elevation_min_deg,
            max_range_m: n.lidar_max_range_m,
            height_m: n.lidar_height_m,
            ..cfg.lidar.clone()
        };
        Self {
            lidar: Mount { rot: lidar_rot, pos: [LIDAR_X_M, 0.0, n.lidar_height_m] },
            cameras,
            pinhole: Pinhole::new(&cam_cfg),
            lidar_cfg,
        }
    }

    /// The 3x3 intrinsic matrix of the resized cameras.
    pub fn intrinsic(&self) -> Vec<[f64; 3]> {
        let p = &self.pinhole;
        vec![[p.fx, 0.0, p.cx], [0.0, p.fy, p.cy], [0.0, 0.0, 1.0]]
    }
}
