//! nuScenes camera geometry: where a LIDAR_TOP point lands in each camera of its sample,
//! as the official MAG-VLAQ loader computes it (`colorize_lidar_points_nuscenes` in
//! `datasets/datasets_ws_nuscenes.py`): the point goes LiDAR -> ego (the LiDAR's
//! calibrated_sensor) -> global (the LiDAR sample_data's ego pose) -> ego at the camera's
//! timestamp (the camera's own ego pose) -> camera (its calibrated_sensor), then through
//! the pinhole intrinsic; pixels are scaled when the image on disk (the `_size256` copy)
//! is smaller than the size the intrinsic is for. Points closer than
//! [`crate::calib::MIN_DEPTH_M`] in front of the camera, or outside the image, are not
//! seen by it.

use serde::{Deserialize, Serialize};

use crate::calib::{invert_rigid, matmul4, Mat4, MIN_DEPTH_M};

/// A devkit pose: rotation `[w, x, y, z]` and translation (m), mapping the child frame
/// into the parent (calibrated_sensor: sensor -> ego; ego_pose: ego -> global).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DevkitPose {
    pub rotation: [f64; 4],
    pub translation: [f64; 3],
}

impl DevkitPose {
    /// `[R t; 0 1]` with R from the normalised quaternion (the official `_quat_to_rotmat`).
    pub fn affine(&self) -> Mat4 {
        let n = self.rotation.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-8);
        let [w, x, y, z] = self.rotation.map(|v| v / n);
        let r = [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ];
        let t = self.translation;
        [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

/// One camera of one sample, seen from its LiDAR scan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeView {
    /// LIDAR_TOP frame -> camera frame (x right, y down, z along the optical axis).
    pub lidar_to_camera: Mat4,
    /// The calibrated_sensor's `camera_intrinsic`.
    pub intrinsic: [[f64; 3]; 3],
    /// The image size the intrinsic is for (sample_data `width`, `height`); None when the
    /// table gives 0 (the image on disk is then taken to be that size, as the official
    /// loader's `cam_data.get('width') or img_w`).
    pub calibrated_size: Option<[u32; 2]>,
}

impl PinholeView {
    /// The view of a camera: both sensors' calibrations and the ego poses at their own
    /// timestamps.
    pub fn new(
        lidar_sensor: &DevkitPose,
        lidar_ego: &DevkitPose,
        camera_sensor: &DevkitPose,
        camera_ego: &DevkitPose,
        intrinsic: [[f64; 3]; 3],
        calibrated_size: Option<[u32; 2]>,
    ) -> Self {
        let lidar_to_global = matmul4(&lidar_ego.affine(), &lidar_sensor.affine());
        let camera_to_global = matmul4(&camera_ego.affine(), &camera_sensor.affine());
        Self {
            lidar_to_camera: matmul4(&invert_rigid(&camera_to_global), &lidar_to_global),
            intrinsic,
            calibrated_size,
        }
    }

    /// Pixels of `points` `[N][3]` (LiDAR frame) in an image of `image_size` `[w, h]`:
    /// `[u, v, depth]` for the points the camera sees, None for the others -> `[N]`.
    pub fn project(&self, points: &[[f32; 3]], image_size: [u32; 2]) -> Vec<Option<[f32; 3]>> {
        let [w, h] = image_size.map(f64::from);
        let [sx, sy] = match self.calibrated_size {
            Some([cw, ch]) => [w / f64::from(cw.max(1)), h / f64::from(ch.max(1))],
            None => [1.0, 1.0],
        };
        let t = &self.lidar_to_camera;
        let k = &self.intrinsic;
        points
            .iter()
            .map(|p| {
                let p = p.map(f64::from);
                let c: [f64; 3] = std::array::from_fn(|r| t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3]);
                if c[2] <= MIN_DEPTH_M {
                    return None;
                }
                let q: [f64; 3] = std::array::from_fn(|r| k[r][0] * c[0] + k[r][1] * c[1] + k[r][2] * c[2]);
                let u = q[0] / q[2] * sx;
                let v = q[1] / q[2] * sy;
                let inside = u >= 0.0 && v >= 0.0 && u < w && v < h;
                inside.then_some([u as f32, v as f32, c[2] as f32])
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ID: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn a_quarter_turn_about_z_maps_x_to_y() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let a = DevkitPose { rotation: [s, 0.0, 0.0, s], translation: [1.0, 2.0, 3.0] }.affine();
        // (1, 0, 0) -> (0, 1, 0) + t.
        let p: Vec<f64> = (0..3).map(|r| a[r][0] + a[r][3]).collect();
        assert!(close(p[0], 1.0) && close(p[1], 3.0) && close(p[2], 3.0), "{p:?}");
        // An unnormalised quaternion gives the same rotation.
        let b = DevkitPose { rotation: [2.0 * s, 0.0, 0.0, 2.0 * s], translation: [1.0, 2.0, 3.0] }.affine();
        assert!(a.iter().flatten().zip(b.iter().flatten()).all(|(x, y)| close(*x, *y)));
    }

    #[test]
    fn inverse_undoes_the_transform() {
        let a = DevkitPose { rotation: [0.9, 0.1, -0.3, 0.2], translation: [4.0, -1.0, 0.5] }.affine();
        let i = matmul4(&invert_rigid(&a), &a);
        for r in 0..4 {
            for c in 0..4 {
                assert!(close(i[r][c], if r == c { 1.0 } else { 0.0 }), "{i:?}");
            }
        }
    }

    #[test]
    fn a_point_ahead_of_the_camera_lands_on_the_principal_point() {
        // LiDAR at ego origin, axes of the ego; camera 1.5 m up looking along ego x
        // (camera z = ego x, camera x = -ego y, camera y = -ego z); both ego poses the same.
        let ego = DevkitPose { rotation: ID, translation: [100.0, 50.0, 0.0] };
        let lidar = DevkitPose { rotation: ID, translation: [0.0, 0.0, 1.5] };
        // Rotation camera -> ego with columns (0,-1,0), (0,0,-1), (1,0,0): quaternion
        // [0.5, -0.5, 0.5, -0.5].
        let cam = DevkitPose { rotation: [0.5, -0.5, 0.5, -0.5], translation: [0.0, 0.0, 1.5] };
        let k = [[200.0, 0.0, 160.0], [0.0, 200.0, 90.0], [0.0, 0.0, 1.0]];
        let view = PinholeView::new(&lidar, &ego, &cam, &ego, k, Some([320, 180]));
        // 10 m ahead -> the principal point; 1 m to the left (ego +y) -> u = 160 - 20;
        // behind -> unseen. The image on disk at half size halves the pixels.
        let got = view.project(&[[10.0, 0.0, 0.0], [10.0, 1.0, 0.0], [-10.0, 0.0, 0.0]], [320, 180]);
        let a = got[0].expect("seen");
        assert!((a[0] - 160.0).abs() < 1e-4 && (a[1] - 90.0).abs() < 1e-4 && (a[2] - 10.0).abs() < 1e-4, "{a:?}");
        let b = got[1].expect("seen");
        assert!((b[0] - 140.0).abs() < 1e-4 && (b[1] - 90.0).abs() < 1e-4, "{b:?}");
        assert_eq!(got[2], None);
        let half = view.project(&[[10.0, 1.0, 0.0]], [160, 90])[0].expect("seen");
        assert!((half[0] - 70.0).abs() < 1e-4 && (half[1] - 45.0).abs() < 1e-4, "{half:?}");
        // A later camera timestamp: the ego moved 2 m forward, so the point is 8 m ahead.
        let moved = DevkitPose { rotation: ID, translation: [102.0, 50.0, 0.0] };
        let view = PinholeView::new(&lidar, &ego, &cam, &moved, k, Some([320, 180]));
        let c = view.project(&[[10.0, 1.0, 0.0]], [320, 180])[0].expect("seen");
        assert!((c[2] - 8.0).abs() < 1e-4 && (c[0] - 135.0).abs() < 1e-4, "{c:?}");
    }
}
