//! The views agree: LiDAR points projected with the written calibration
//! (P_rect_00 * R_rect_00 * inv(cam_to_velo)) land in image_00 on the surface they hit,
//! at the right depth and with the right colour; a wrong calibration does not.

mod common;

use magvlaq_synth::camera::CAMERA_RANGE_M;
use magvlaq_synth::layout_kitti::frame_paths;
use magvlaq_synth::math::V3;
use magvlaq_synth::rig::{sensor_to_world, Rig};
use magvlaq_synth::{generate, shading, HitKind, World};

struct Agreement {
    projected: usize,
    depth_ok: usize,
    colour_ok: usize,
    facade: usize,
    facade_ok: usize,
}

/// Projects a frame's points with a (possibly perturbed) camera -> velodyne transform.
fn agreement(root: &std::path::Path, world: &World, rig: &Rig, seq: &str, frame: usize, yaw_error: f64) -> Agreement {
    let calib = root.join("calibration");
    let c2v = std::fs::read_to_string(calib.join("calib_cam_to_velo.txt")).expect("c2v");
    let m: Vec<f64> = c2v.split_whitespace().map(|s| s.parse().expect("number")).collect();
    let persp = std::fs::read_to_string(calib.join("perspective.txt")).expect("perspective");
    let p = common::calib_values(&persp, "P_rect_00");
    let r = common::calib_values(&persp, "R_rect_00");
    let paths = frame_paths(root, seq, frame);
    let img = common::rgb(&paths.image00);
    let pts = magvlaq_synth::lidar::from_bin(&std::fs::read(&paths.velodyne).expect("bin")).expect("points");
    let pose = world.poses[frame];
    let cam_origin = sensor_to_world(&rig.cam00, [pose.x, pose.y], pose.yaw, [0.0; 3]);
    let cam_o = V3::new(cam_origin[0] as f32, cam_origin[1] as f32, cam_origin[2] as f32);
    let (se, ce) = yaw_error.sin_cos();
    let mut a = Agreement { projected: 0, depth_ok: 0, colour_ok: 0, facade: 0, facade_ok: 0 };
    for q in &pts {
        // Optionally rotate the cloud about the velodyne's z (a wrong extrinsic).
        let v =
            [ce * f64::from(q[0]) - se * f64::from(q[1]), se * f64::from(q[0]) + ce * f64::from(q[1]), f64::from(q[2])];
        // velodyne -> camera: p_c = R^T (p_v - t) with cam_to_velo = [R | t].
        let d = [v[0] - m[3], v[1] - m[7], v[2] - m[11]];
        let pc = [
            m[0] * d[0] + m[4] * d[1] + m[8] * d[2],
            m[1] * d[0] + m[5] * d[1] + m[9] * d[2],
            m[2] * d[0] + m[6] * d[1] + m[10] * d[2],
        ];
        let pr = [
            r[0] * pc[0] + r[1] * pc[1] + r[2] * pc[2],
            r[3] * pc[0] + r[4] * pc[1] + r[5] * pc[2],
            r[6] * pc[0] + r[7] * pc[1] + r[8] * pc[2],
        ];
        if pr[2] < 2.0 {
            continue;
        }
        let h = [
            p[0] * pr[0] + p[1] * pr[1] + p[2] * pr[2] + p[3],
            p[4] * pr[0] + p[5] * pr[1] + p[6] * pr[2] + p[7],
            p[8] * pr[0] + p[9] * pr[1] + p[10] * pr[2] + p[11],
        ];
        let (u, vv) = ((h[0] / h[2]).round(), (h[1] / h[2]).round());
        if u < 0.0 || vv < 0.0 || u >= f64::from(img.width()) || vv >= f64::from(img.height()) {
            continue;
        }
        a.projected += 1;
        // The ray through the pixel centre must hit the scene at the point's depth.
        let pix_cam = [(u - p[2]) / p[0], (vv - p[6]) / p[5], 1.0];
        let dw = magvlaq_synth::rig::sensor_dir_to_world(&rig.cam00, pose.yaw, pix_cam);
        let dir = V3::new(dw[0] as f32, dw[1] as f32, dw[2] as f32).normalized();
        let Some(hit) = world.trace(cam_o, dir, CAMERA_RANGE_M) else { continue };
        // Range along the unit ray -> depth along the optical axis.
        let depth = f64::from(hit.t) / (1.0 + pix_cam[0] * pix_cam[0] + pix_cam[1] * pix_cam[1]).sqrt();
        if (depth - pr[2]).abs() < 0.3 + 0.06 * pr[2] {
            a.depth_ok += 1;
        }
        // The pixel's colour is the lit colour of the surface at the LiDAR point.
        let pw = sensor_to_world(
            &rig.velodyne,
            [pose.x, pose.y],
            pose.yaw,
            [f64::from(q[0]), f64::from(q[1]), f64::from(q[2])],
        );
        let to_point = V3::new(pw[0] as f32, pw[1] as f32, pw[2] as f32) - cam_o;
        let expected = shading::camera_ray(world, cam_o, to_point.normalized(), CAMERA_RANGE_M).to_u8();
        let got = img.get_pixel(u as u32, vv as u32).0;
        let diff = (0..3).map(|c| (i32::from(expected[c]) - i32::from(got[c])).abs()).max().unwrap_or(0);
        let ok = diff <= 40;
        if ok {
            a.colour_ok += 1;
        }
        let kind = world.trace(cam_o, to_point.normalized(), CAMERA_RANGE_M).map(|s| s.kind);
        if kind == Some(HitKind::Facade) && hit.kind == HitKind::Facade {
            a.facade += 1;
            if ok {
                a.facade_ok += 1;
            }
        }
    }
    a
}

#[test]
fn lidar_projects_onto_matching_pixels() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = common::micro(11);
    cfg.frames_per_sequence = 6;
    cfg.sequences = 1;
    cfg.lidar.azimuth_steps = 720;
    generate(&cfg, dir.path(), &|_| {}).expect("generate");
    let world = World::build(&cfg, 0).expect("world");
    let rig = Rig::new(&cfg);
    let seq = "2013_05_28_drive_0000_sync";
    let (mut projected, mut depth_ok, mut colour_ok, mut facade, mut facade_ok) = (0, 0, 0, 0, 0);
    for frame in 0..cfg.frames_per_sequence {
        let a = agreement(dir.path(), &world, &rig, seq, frame, 0.0);
        projected += a.projected;
        depth_ok += a.depth_ok;
        colour_ok += a.colour_ok;
        facade += a.facade;
        facade_ok += a.facade_ok;
    }
    eprintln!(
        "projected {projected}, depth agreement {:.3}, colour agreement {:.3}, facade {facade_ok}/{facade}",
        depth_ok as f64 / projected.max(1) as f64,
        colour_ok as f64 / projected.max(1) as f64
    );
    assert!(projected > 1000, "{projected} points projected");
    let depth = depth_ok as f64 / projected as f64;
    let colour = colour_ok as f64 / projected as f64;
    assert!(depth > 0.88, "depth agreement {depth:.3}");
    assert!(colour > 0.85, "colour agreement {colour:.3}");
    assert!(facade > 100, "{facade} facade points");
    assert!(facade_ok as f64 / facade as f64 > 0.8, "facade colour agreement {facade_ok}/{facade}");
    // A 3 degree yaw error in the extrinsics breaks the depth agreement.
    let wrong = agreement(dir.path(), &world, &rig, seq, 2, 3f64.to_radians());
    let right = agreement(dir.path(), &world, &rig, seq, 2, 0.0);
    let wrong_depth = wrong.depth_ok as f64 / wrong.projected.max(1) as f64;
    let right_depth = right.depth_ok as f64 / right.projected.max(1) as f64;
    eprintln!("3 degree yaw error: depth agreement {wrong_depth:.3} vs {right_depth:.3}");
    assert!(wrong_depth < right_depth - 0.1, "wrong {wrong_depth:.3} vs right {right_depth:.3}");
}
