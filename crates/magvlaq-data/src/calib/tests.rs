use super::*;

/// camera (x right, y down, z forward) -> velodyne (x forward, y left, z up), 0.3 m ahead.
fn cam0_to_velo() -> Mat4 {
    [[0.0, 0.0, 1.0, 0.3], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, -0.1], [0.0, 0.0, 0.0, 1.0]]
}

fn calib() -> Kitti360Calib {
    let mut cam_to_pose = BTreeMap::new();
    cam_to_pose.insert("image_00".to_string(), cam0_to_velo());
    let mut fisheye = BTreeMap::new();
    fisheye.insert(
        "image_02".to_string(),
        MeiCamera {
            xi: 2.2,
            k1: 0.016,
            k2: 1.65,
            p1: 4e-4,
            p2: 4e-4,
            gamma1: 1336.0,
            gamma2: 1335.0,
            u0: 716.9,
            v0: 705.7,
            width: 1400,
            height: 1400,
        },
    );
    Kitti360Calib {
        cam0_to_velo: cam0_to_velo(),
        cam_to_pose,
        perspective: Some(Perspective {
            p_rect: [[100.0, 0.0, 160.0, 0.0], [0.0, 100.0, 43.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
            r_rect: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            size: [320, 86],
        }),
        fisheye,
    }
}

#[test]
fn write_read_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let c = calib();
    write_calibration(dir.path(), &c).unwrap();
    let back = Kitti360Calib::read(dir.path()).unwrap();
    assert_eq!(back.cam_to_pose.keys().collect::<Vec<_>>(), vec!["image_00"]);
    assert_eq!(back.fisheye["image_02"].width, 1400);
    assert!((back.fisheye["image_02"].xi - 2.2).abs() < 1e-12);
    for r in 0..4 {
        for k in 0..4 {
            assert!((back.cam0_to_velo[r][k] - c.cam0_to_velo[r][k]).abs() < 1e-9);
        }
    }
    assert_eq!(back.perspective.unwrap().size, [320, 86]);
}

#[test]
fn inverse_is_exact_for_a_rigid_transform() {
    let m = cam0_to_velo();
    let inv = invert_rigid(&m);
    for r in 0..4 {
        for c in 0..4 {
            let v: f64 = (0..4).map(|k| m[r][k] * inv[k][c]).sum();
            assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12);
        }
    }
}

#[test]
fn projection_matches_hand_computation() {
    let c = calib();
    // Velodyne (10.3, 2, 0.9) is camera (-2, -1, 10): u = 100*-2/10 + 160 = 140, v = 100*-1/10 + 43 = 33.
    let pts = [[10.3f32, 2.0, 0.9], [-5.0, 0.0, 0.0], [10.3, 40.0, 0.9]];
    let got = c.project_to_image00(&pts, [320, 86]).unwrap();
    let p = got[0].unwrap();
    assert!((p[0] - 140.0).abs() < 1e-4 && (p[1] - 33.0).abs() < 1e-4 && (p[2] - 10.0).abs() < 1e-4);
    assert!(got[1].is_none(), "behind the camera");
    assert!(got[2].is_none(), "outside the image");
    // Twice the image size scales pixel coordinates.
    let p2 = c.project_to_image00(&pts[..1], [640, 172]).unwrap()[0].unwrap();
    assert!((p2[0] - 280.0).abs() < 1e-3 && (p2[1] - 66.0).abs() < 1e-3);
}

#[test]
fn malformed_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let e = Kitti360Calib::read(&dir.path().join("nope")).unwrap_err().to_string();
    assert!(e.contains("missing folder"), "{e}");
    let e = Kitti360Calib::read(dir.path()).unwrap_err().to_string();
    assert!(e.contains(CAM_TO_VELO_FILE), "{e}");
    std::fs::write(dir.path().join(CAM_TO_VELO_FILE), "1 2 3\n").unwrap();
    let e = Kitti360Calib::read(dir.path()).unwrap_err().to_string();
    assert!(e.contains("3 numbers, expected 12") && e.contains(CAM_TO_VELO_FILE), "{e}");
    write_calibration(dir.path(), &calib()).unwrap();
    std::fs::write(dir.path().join("image_02.yaml"), "model_type: MEI\nxi: 1.0\n").unwrap();
    let e = Kitti360Calib::read(dir.path()).unwrap_err().to_string();
    assert!(e.contains("missing key") && e.contains("image_02.yaml"), "{e}");
}

#[test]
fn sci_is_c_style() {
    assert_eq!(sci(2.213_404_750_785_489), "2.2134047507854890e+00");
    assert_eq!(sci(-4.5e-4), "-4.4999999999999999e-04");
    assert_eq!(sci(0.0), "0.0000000000000000e+00");
}
