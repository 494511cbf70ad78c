//! The tiny preset writes a complete KITTI360-AG tree: matching counts, parseable tile
//! names in trajectory order, a tile near every query, calibration files, a preview.

mod common;

use std::path::Path;
use std::sync::OnceLock;

use magvlaq_synth::layout_kitti::{FISHEYE_DIR, IMAGE00_DIR, POSES_DIR, ROADMAP_DIR, SATELLITE_DIR, VELODYNE_DIR};
use magvlaq_synth::{generate, Preset, SynthConfig, SynthSummary};

struct Tiny {
    dir: tempfile::TempDir,
    summary: SynthSummary,
    cfg: SynthConfig,
}

fn tiny() -> &'static Tiny {
    static T: OnceLock<Tiny> = OnceLock::new();
    T.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = SynthConfig::preset(Preset::Tiny, 0);
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let summary = generate(&cfg, dir.path(), &|_| {
            calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .expect("tiny generates");
        assert!(calls.into_inner() >= summary.frames() + summary.tiles());
        Tiny { dir, summary, cfg }
    })
}

fn root() -> &'static Path {
    tiny().dir.path()
}

#[test]
fn folders_and_counts_match() {
    let t = tiny();
    assert_eq!(t.summary.sequences.len(), 2);
    let seqs = common::names(&root().join(IMAGE00_DIR));
    assert_eq!(seqs, vec!["2013_05_28_drive_0000_sync", "2013_05_28_drive_0003_sync"]);
    for (s, seq) in t.summary.sequences.iter().zip(&seqs) {
        let bins = common::names(&root().join(VELODYNE_DIR).join(seq).join("velodyne_points/data"));
        let oxts = common::names(&root().join(POSES_DIR).join(seq).join("oxts/data"));
        let cams = common::names(&root().join(IMAGE00_DIR).join(seq).join("image_00/data_rect"));
        let fish = common::names(&root().join(FISHEYE_DIR).join(seq).join("image_0203/data_rgb"));
        assert_eq!(bins.len(), t.cfg.frames_per_sequence);
        for list in [&oxts, &cams, &fish] {
            assert_eq!(list.len(), bins.len());
        }
        assert_eq!(bins[0], "0000000000.bin");
        assert_eq!(oxts[1], "0000000001.txt");
        let stems = |v: &[String]| v.iter().map(|n| n.split('.').next().unwrap_or("").to_string()).collect::<Vec<_>>();
        assert_eq!(stems(&bins), stems(&cams));
        assert_eq!(stems(&bins), stems(&fish));
        let sat = common::names(&root().join(SATELLITE_DIR).join(seq));
        let map = common::names(&root().join(ROADMAP_DIR).join(seq));
        assert_eq!(sat, map, "satellite and road-map tiles must have the same names");
        assert_eq!(sat.len(), s.tiles);
        assert!(s.tiles >= 8, "{} tiles", s.tiles);
    }
    for f in ["calib_cam_to_velo.txt", "calib_cam_to_pose.txt", "perspective.txt", "image_02.yaml", "image_03.yaml"] {
        assert!(root().join("calibration").join(f).is_file(), "{f}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root().join("synth.json")).expect("synth.json")).expect("json");
    assert_eq!(json["seed"], 0);
    assert_eq!(json["sequences"][1]["frames"], 40);
}

#[test]
fn images_points_and_calibration_have_the_right_shapes() {
    let t = tiny();
    let seq = "2013_05_28_drive_0000_sync";
    let p = magvlaq_synth::layout_kitti::frame_paths(root(), seq, 3);
    let cam = common::rgb(&p.image00);
    assert_eq!((cam.width(), cam.height()), (320, 85));
    let fish = common::rgb(&p.fisheye);
    let side = t.cfg.camera.fisheye_size;
    assert_eq!((fish.width(), fish.height()), (2 * side, side));
    // Corners of a fisheye view are outside the image circle (black), its centre is not.
    assert_eq!(fish.get_pixel(0, 0).0, [0, 0, 0]);
    assert_ne!(fish.get_pixel(side / 2, side / 2).0, [0, 0, 0]);
    let bytes = std::fs::read(&p.velodyne).expect("bin");
    assert_eq!(bytes.len() % 12, 0);
    let pts = magvlaq_synth::lidar::from_bin(&bytes).expect("points");
    assert!(pts.len() > 1000, "{}", pts.len());
    // Ground returns sit 1.73 m below the sensor.
    let ground = pts.iter().filter(|q| (q[2] + 1.73).abs() < 0.1).count();
    assert!(ground * 4 > pts.len(), "{ground} of {}", pts.len());
    assert!(pts.iter().all(|q| (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() <= 80.5));
    let tiles = common::tiles(root(), seq);
    let sat = common::rgb(&root().join(SATELLITE_DIR).join(seq).join(&tiles[0].0));
    assert_eq!((sat.width(), sat.height()), (320, 320));
    let calib = root().join("calibration");
    let c2v = std::fs::read_to_string(calib.join("calib_cam_to_velo.txt")).expect("c2v");
    assert_eq!(c2v.split_whitespace().count(), 12);
    let pose = std::fs::read_to_string(calib.join("calib_cam_to_pose.txt")).expect("c2p");
    for k in ["image_00", "image_01", "image_02", "image_03"] {
        assert_eq!(common::calib_values(&pose, k).len(), 12, "{k}");
    }
    let persp = std::fs::read_to_string(calib.join("perspective.txt")).expect("perspective");
    assert_eq!(common::calib_values(&persp, "S_rect_00"), vec![320.0, 85.0]);
    assert_eq!(common::calib_values(&persp, "R_rect_00").len(), 9);
    let pr = common::calib_values(&persp, "P_rect_00");
    assert_eq!(pr.len(), 12);
    // About 90 degrees of horizontal field of view at the written width.
    let hfov = 2.0 * (160.0 / pr[0]).atan().to_degrees();
    assert!((hfov - 90.0).abs() < 1.0, "{hfov}");
    let yaml = std::fs::read_to_string(calib.join("image_02.yaml")).expect("yaml");
    assert!(yaml.starts_with("%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: image_02\n"));
    assert!(yaml.contains(&format!("image_width: {side}\n")));
}

#[test]
fn tiles_follow_the_trajectory_and_cover_every_query() {
    let t = tiny();
    for s in &t.summary.sequences {
        let tiles = common::tiles(root(), &s.name);
        let frames: Vec<[f64; 2]> = (0..s.frames).map(|k| common::frame_utm(root(), &s.name, k)).collect();
        for (k, (_, tile)) in tiles.iter().enumerate() {
            assert_eq!(tile.index, k);
            // lat/lon in the name agree with east/north.
            let en = magvlaq_geo::latlon_to_utm(tile.lat, tile.lon).expect("utm").en();
            assert!((en[0] - tile.east).abs() < 0.01 && (en[1] - tile.north).abs() < 0.01);
        }
        // Consecutive tiles are a few metres apart; the nearest frame index never goes back
        // by more than a frame or two (sorted names follow the trajectory).
        let nearest_frame = |p: [f64; 2]| {
            (0..frames.len())
                .min_by(|&a, &b| {
                    let da = (frames[a][0] - p[0]).hypot(frames[a][1] - p[1]);
                    let db = (frames[b][0] - p[0]).hypot(frames[b][1] - p[1]);
                    da.total_cmp(&db)
                })
                .unwrap_or(0)
        };
        let mut last = 0usize;
        for w in tiles.windows(2) {
            let d = (w[1].1.east - w[0].1.east).hypot(w[1].1.north - w[0].1.north);
            assert!(d < 12.0, "tiles {} m apart", d);
            let f = nearest_frame([w[1].1.east, w[1].1.north]);
            assert!(f + 3 >= last, "tile order goes back along the trajectory");
            last = last.max(f);
        }
        for (k, q) in frames.iter().enumerate() {
            let dists: Vec<f64> = tiles.iter().map(|(_, t)| (t.east - q[0]).hypot(t.north - q[1])).collect();
            let min = dists.iter().copied().fold(f64::MAX, f64::min);
            assert!(min < 10.0, "frame {k}: nearest tile {min:.1} m");
            assert!(dists.iter().filter(|d| **d < 25.0).count() >= 4, "frame {k}: few tiles within 25 m");
        }
    }
    // Frames are 1-2 m apart (true poses; the oxts positions carry GNSS noise).
    for k in 0..t.cfg.sequences {
        let world = magvlaq_synth::World::build(&t.cfg, k).expect("world");
        for w in world.poses.windows(2) {
            let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            assert!((1.0..=2.0).contains(&d), "frame step {d:.2} m");
        }
    }
}

#[test]
fn preview_is_written() {
    let out = root().join("preview_test.png");
    magvlaq_synth::write_preview(root(), &out, 3).expect("preview");
    let img = common::rgb(&out);
    assert_eq!(img.width(), 4 * 320 + 3 * 4);
    assert_eq!(img.height(), 3 * 320 + 2 * 4);
}
