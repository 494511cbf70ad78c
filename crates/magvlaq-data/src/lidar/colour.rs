//! Per-point RGB from the ground camera(s): points are projected through the calibration
//! (KITTI-360's, or each nuScenes camera's [`PinholeView`]) and take the colour of the
//! pixel they land on (nearest pixel, as the reference truncates the projected
//! coordinate); a point several cameras see takes their mean; points no camera sees stay
//! black.
//!
//! One deliberate difference from the reference code: it clips out-of-image projections
//! to the border pixel, which paints points outside the view with edge colours; REFERENCE
//! section 4 (and the Utonia paper) say "black outside its view", which is what this does.

use image::RgbImage;

use crate::calib::Kitti360Calib;
use crate::error::{DataError, Result};
use crate::nuscenes_camera::PinholeView;

/// Which camera a model's points take their colours from (`lidar.colours`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointColours {
    /// The query's ground camera (KITTI360-AG image_00, or the fisheye pair when that is
    /// the ground camera; nuScenes-AG: its cameras, all six); the default.
    #[default]
    GroundCamera,
    /// KITTI360-AG's fisheye pair 02 + 03 whatever the ground camera (the official
    /// loader's, `datasets_ws_kitti360.py`): a wider view colours more points.
    FisheyePair,
    /// No colours: the RGB channels are zeros (`none`).
    #[serde(rename = "none")]
    Uncoloured,
}

/// Which camera images colour the points.
#[derive(Debug, Clone, Copy)]
pub enum ColourSource<'a> {
    /// The rectified perspective camera 00.
    Perspective(&'a RgbImage),
    /// The fisheye pair 02 (left) and 03 (right); a point seen by both takes the mean.
    FisheyePair { left: &'a RgbImage, right: &'a RgbImage },
}

/// Splits a `data_2d_cat0203` image (02 and 03 side by side) into its two halves.
pub fn split_fisheye_pair(pair: &RgbImage) -> (RgbImage, RgbImage) {
    let half = pair.width() / 2;
    let left = image::imageops::crop_imm(pair, 0, 0, half, pair.height()).to_image();
    let right = image::imageops::crop_imm(pair, half, 0, half, pair.height()).to_image();
    (left, right)
}

fn sample(img: &RgbImage, uvd: [f32; 3]) -> [f32; 3] {
    let x = (uvd[0] as u32).min(img.width() - 1);
    let y = (uvd[1] as u32).min(img.height() - 1);
    img.get_pixel(x, y).0.map(|c| f32::from(c) / 255.0)
}

/// RGB in [0, 1] for each point `[N][3]` (velodyne frame) -> `[N][3]`.
pub fn colour_points(points: &[[f32; 3]], source: ColourSource<'_>, calib: &Kitti360Calib) -> Result<Vec<[f32; 3]>> {
    let missing = |what: &str| DataError::BadConfig(format!("calibration lacks {what}, points cannot be coloured"));
    let views: Vec<(&RgbImage, Vec<Option<[f32; 3]>>)> = match source {
        ColourSource::Perspective(img) => {
            let p = calib
                .project_to_image00(points, [img.width(), img.height()])
                .ok_or_else(|| missing("perspective.txt"))?;
            vec![(img, p)]
        }
        ColourSource::FisheyePair { left, right } => {
            let l = calib
                .project_to_fisheye("image_02", points, [left.width(), left.height()])
                .ok_or_else(|| missing("image_02.yaml or calib_cam_to_pose.txt"))?;
            let r = calib
                .project_to_fisheye("image_03", points, [right.width(), right.height()])
                .ok_or_else(|| missing("image_03.yaml or calib_cam_to_pose.txt"))?;
            vec![(left, l), (right, r)]
        }
    };
    Ok(mean_of_views(points.len(), &views))
}

/// RGB in [0, 1] for each point `[N][3]` (nuScenes LIDAR_TOP frame) from the cameras
/// `views` (image, its view) -> `[N][3]`: the official `colorize_lidar_points_nuscenes`.
pub fn colour_points_pinhole(points: &[[f32; 3]], views: &[(&RgbImage, &PinholeView)]) -> Vec<[f32; 3]> {
    let projected: Vec<(&RgbImage, Vec<Option<[f32; 3]>>)> =
        views.iter().map(|(img, view)| (*img, view.project(points, [img.width(), img.height()]))).collect();
    mean_of_views(points.len(), &projected)
}

/// Each point's mean colour over the views that see it (black when none does).
fn mean_of_views(n: usize, views: &[(&RgbImage, Vec<Option<[f32; 3]>>)]) -> Vec<[f32; 3]> {
    let mut out = vec![[0f32; 3]; n];
    for (i, o) in out.iter_mut().enumerate() {
        let mut sum = [0f32; 3];
        let mut seen = 0f32;
        for (img, proj) in views {
            if let Some(uvd) = proj[i] {
                let c = sample(img, uvd);
                for a in 0..3 {
                    sum[a] += c[a];
                }
                seen += 1.0;
            }
        }
        if seen > 0.0 {
            *o = sum.map(|v| v / seen);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixtures::fixture_calibration;

    #[test]
    fn perspective_colouring_hits_the_right_pixel() {
        // Fixture calibration: fx = 552.5, cx = 682, cy = 238.8 at 1408 x 376; the image is
        // 1408 x 376 too. Velodyne (10, 0, 0) -> camera (0, 0, 10) -> pixel (682, 238.8).
        let calib = fixture_calibration();
        let mut img = RgbImage::new(1408, 376);
        img.put_pixel(682, 238, image::Rgb([255, 51, 0]));
        let pts = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [10.0, 30.0, 0.0]];
        let c = colour_points(&pts, ColourSource::Perspective(&img), &calib).unwrap();
        assert_eq!(c[0], [1.0, 0.2, 0.0]);
        assert_eq!(c[1], [0.0; 3], "behind the camera stays black");
        assert_eq!(c[2], [0.0; 3], "outside the view stays black");
    }

    #[test]
    fn fisheye_projection_matches_the_mei_formula() {
        // Cameras 00 and 02 share a pose, so velodyne (10, 0, 0) is straight ahead of 02:
        // x = y = 0 -> (u0, v0) scaled to the image. A point up and right follows the formula.
        let mut calib = fixture_calibration();
        calib.cam_to_pose.insert("image_02".into(), calib.cam_to_pose["image_00"]);
        let m = crate::calib::MeiCamera {
            xi: 2.0,
            k1: 0.1,
            k2: 0.01,
            p1: 0.0,
            p2: 0.0,
            gamma1: 1300.0,
            gamma2: 1300.0,
            u0: 700.0,
            v0: 690.0,
            width: 1400,
            height: 1400,
        };
        calib.fisheye.insert("image_02".into(), m);
        let pts = [[10.0f32, 0.0, 0.0], [10.0, -2.0, 1.0]];
        let got = calib.project_to_fisheye("image_02", &pts, [700, 700]).unwrap();
        let a = got[0].unwrap();
        assert!((a[0] - 350.0).abs() < 1e-3 && (a[1] - 345.0).abs() < 1e-3);
        // camera (2, -1, 10): unit vector / (z + xi), radial distortion, then gamma, u0.
        let n = (4.0f64 + 1.0 + 100.0).sqrt();
        let (x, y) = (2.0 / n / (10.0 / n + 2.0), -1.0 / n / (10.0 / n + 2.0));
        let r2 = x * x + y * y;
        let d = 1.0 + 0.1 * r2 + 0.01 * r2 * r2;
        let b = got[1].unwrap();
        assert!((f64::from(b[0]) - (1300.0 * x * d + 700.0) * 0.5).abs() < 1e-3);
        assert!((f64::from(b[1]) - (1300.0 * y * d + 690.0) * 0.5).abs() < 1e-3);
    }

    #[test]
    fn fisheye_needs_its_calibration() {
        let calib = fixture_calibration();
        let img = RgbImage::new(8, 8);
        let e = colour_points(&[[1.0, 0.0, 0.0]], ColourSource::FisheyePair { left: &img, right: &img }, &calib);
        assert!(e.unwrap_err().to_string().contains("image_02"));
        let (l, r) = split_fisheye_pair(&RgbImage::new(10, 4));
        assert_eq!((l.width(), r.width(), r.height()), (5, 5, 4));
    }

    #[test]
    fn pinhole_cameras_average_where_they_overlap() {
        use crate::nuscenes_camera::DevkitPose;
        // Two cameras at the LiDAR looking along x (see nuscenes_camera's test), 10 x 10
        // images, f = 10, principal point (5, 5): (10, 0, 0) lands on pixel (5, 5) of both.
        let id = DevkitPose { rotation: [1.0, 0.0, 0.0, 0.0], translation: [0.0; 3] };
        let cam = DevkitPose { rotation: [0.5, -0.5, 0.5, -0.5], translation: [0.0; 3] };
        let k = [[10.0, 0.0, 5.0], [0.0, 10.0, 5.0], [0.0, 0.0, 1.0]];
        let view = PinholeView::new(&id, &id, &cam, &id, k, None);
        let mut a = RgbImage::new(10, 10);
        let mut b = RgbImage::new(10, 10);
        a.put_pixel(5, 5, image::Rgb([255, 0, 0]));
        b.put_pixel(5, 5, image::Rgb([0, 0, 255]));
        let pts = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]];
        let c = colour_points_pinhole(&pts, &[(&a, &view), (&b, &view)]);
        assert_eq!(c[0], [0.5, 0.0, 0.5]);
        assert_eq!(c[1], [0.0; 3], "behind both cameras stays black");
        assert_eq!(colour_points_pinhole(&pts, &[(&a, &view)])[0], [1.0, 0.0, 0.0]);
    }
}
