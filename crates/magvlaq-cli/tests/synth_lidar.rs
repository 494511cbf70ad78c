//! The synthetic world through the LiDAR preprocessing: points coloured from the camera
//! through the calibration written to disk, normals, grid sampling, Utonia input.

use magvlaq_data::lidar::colour::{colour_points, split_fisheye_pair, ColourSource};
use magvlaq_data::lidar::{utonia_input, UtoniaInputConfig};
use magvlaq_data::{DatasetConfig, DatasetKind, Modalities, Split, SplitView};
use magvlaq_synth::{generate, Preset, SynthConfig};

#[test]
fn synthetic_scan_becomes_utonia_input() {
    let dir = tempfile::tempdir().unwrap();
    generate(&SynthConfig::preset(Preset::Tiny, 5), dir.path(), &|_| {}).unwrap();
    let view = SplitView::open(DatasetKind::Kitti360Ag, dir.path(), Split::Test, &DatasetConfig::default()).unwrap();
    let calib = view.calib.clone().expect("synth writes calibration");
    let obs = view.load_query(0, Modalities::ALL).unwrap();
    let pts = obs.points.unwrap().xyz;
    let cols = colour_points(&pts, ColourSource::Perspective(&obs.images[0]), &calib).unwrap();
    // The forward camera sees about a quarter of a 360-degree scan (90 degree field of view).
    let seen = cols.iter().filter(|c| c.iter().any(|v| *v > 0.0)).count() as f64 / pts.len() as f64;
    assert!((0.08..0.6).contains(&seen), "fraction coloured {seen}");
    // Points behind the car (x < 0 in the velodyne frame) are never coloured by camera 00.
    assert!(pts.iter().zip(&cols).filter(|(p, _)| p[0] < -1.0).all(|(_, c)| *c == [0.0; 3]));

    // The fisheye pair sees the sides.
    let mut fisheye_cfg = DatasetConfig::default();
    fisheye_cfg.kitti.camera = magvlaq_data::kitti360::KittiCamera::Fisheye0203;
    let fisheye_view = SplitView::open(DatasetKind::Kitti360Ag, dir.path(), Split::Test, &fisheye_cfg).unwrap();
    let pair = fisheye_view.load_query(0, Modalities { camera: true, lidar: false }).unwrap().images.remove(0);
    let (left, right) = split_fisheye_pair(&pair);
    let side = colour_points(&pts, ColourSource::FisheyePair { left: &left, right: &right }, &calib).unwrap();
    let left_side = pts.iter().zip(&side).filter(|(p, _)| p[1] > 3.0 && p[0].abs() < 2.0).collect::<Vec<_>>();
    assert!(!left_side.is_empty());
    let lit = left_side.iter().filter(|(_, c)| c.iter().any(|v| *v > 0.0)).count();
    assert!(lit * 2 > left_side.len(), "points to the left are seen by image_02: {lit}/{}", left_side.len());

    let x = utonia_input(&pts, Some(&cols), &UtoniaInputConfig::default()).unwrap();
    assert!(!x.is_empty() && x.len() <= pts.len());
    for f in &x.feat {
        let n = (f[6] * f[6] + f[7] * f[7] + f[8] * f[8]).sqrt();
        assert!((n - 1.0).abs() < 1e-4, "unit normals");
    }
    assert!(x.grid.iter().all(|g| g.iter().all(|v| *v >= 0)));
}

#[test]
fn points_take_their_colours_from_the_fisheye_pair_when_asked() {
    use magvlaq_data::lidar::colour::PointColours;
    use magvlaq_model::embed::load_ground_raw;
    let dir = tempfile::tempdir().unwrap();
    generate(&SynthConfig::preset(Preset::Tiny, 5), dir.path(), &|_| {}).unwrap();
    let view = SplitView::open(DatasetKind::Kitti360Ag, dir.path(), Split::Test, &DatasetConfig::default()).unwrap();
    let calib = view.calib.clone().expect("calibration");
    let q = &view.queries[0];
    let pair_path = q.fisheye_pair.clone().expect("the synthetic root has the fisheye pair");
    let lit = |c: &[[f32; 3]]| c.iter().filter(|c| c.iter().any(|v| *v > 0.0)).count();

    // The ground camera stays image_00; the colours come from the pair, exactly as
    // colouring through the fisheye model does.
    let raw = load_ground_raw(&view, 0, None, Some(PointColours::FisheyePair)).unwrap();
    let pair = image::open(&pair_path).unwrap().to_rgb8();
    let (left, right) = split_fisheye_pair(&pair);
    let xyz = raw.xyz.clone().unwrap();
    let want = colour_points(&xyz, ColourSource::FisheyePair { left: &left, right: &right }, &calib).unwrap();
    assert_eq!(raw.colours.as_deref(), Some(&want[..]));
    assert_eq!(
        raw.image.as_ref().map(|i| i.dimensions()),
        Some(image::open(&q.images[0]).unwrap().to_rgb8().dimensions())
    );
    let ground = load_ground_raw(&view, 0, None, Some(PointColours::GroundCamera)).unwrap();
    let ground_cols = ground.colours.unwrap();
    assert!(lit(&want) > lit(&ground_cols), "the pair sees more of the scan: {} vs {}", lit(&want), lit(&ground_cols));
    assert!(load_ground_raw(&view, 0, None, None).unwrap().colours.is_none(), "no colours when not asked");

    // Without the fisheye folder the choice is refused, naming it.
    std::fs::remove_dir_all(dir.path().join("data_2d_cat0203")).unwrap();
    let view = SplitView::open(DatasetKind::Kitti360Ag, dir.path(), Split::Test, &DatasetConfig::default()).unwrap();
    let e = load_ground_raw(&view, 0, None, Some(PointColours::FisheyePair)).unwrap_err().to_string();
    assert!(e.contains("fisheye_pair") && e.contains("data_2d_cat0203"), "{e}");
    assert!(load_ground_raw(&view, 0, None, Some(PointColours::GroundCamera)).unwrap().colours.is_some());
}

#[test]
fn nuscenes_points_take_their_colours_from_the_six_cameras() {
    use magvlaq_data::lidar::colour::{colour_points_pinhole, PointColours};
    use magvlaq_model::embed::load_ground_raw;
    use magvlaq_synth::Layout;
    let dir = tempfile::tempdir().unwrap();
    generate(&SynthConfig::preset_for(Preset::Tiny, Layout::NuscenesAg, 5), dir.path(), &|_| {}).unwrap();
    let view = SplitView::open(DatasetKind::NuscenesAg, dir.path(), Split::Test, &DatasetConfig::default()).unwrap();
    let q = &view.queries[0];
    // The default colours from all six cameras, exactly as the views say.
    let raw = load_ground_raw(&view, 0, None, Some(PointColours::GroundCamera)).unwrap();
    let obs = view.load_query(0, Modalities::ALL).unwrap();
    let views: Vec<_> = obs.images.iter().zip(&q.camera_views).map(|(i, v)| (i, v.as_ref().unwrap())).collect();
    let want = colour_points_pinhole(&obs.points.unwrap().xyz, &views);
    assert_eq!(raw.colours.as_deref(), Some(&want[..]));
    let lit = want.iter().filter(|c| c.iter().any(|v| *v > 0.0)).count();
    assert!(lit * 4 > want.len(), "the six cameras see much of the scan: {lit} of {}", want.len());
    // `none`, a dropped camera, or no colouring asked: no colours.
    assert!(load_ground_raw(&view, 0, None, Some(PointColours::Uncoloured)).unwrap().colours.is_none());
    let no_cam =
        load_ground_raw(&view, 0, Some(magvlaq_model::embed::SensorDrop::Camera), Some(PointColours::GroundCamera));
    assert!(no_cam.unwrap().colours.is_none());
    // The fisheye pair is KITTI's: refused on nuScenes, not silently ignored.
    let e = load_ground_raw(&view, 0, None, Some(PointColours::FisheyePair)).unwrap_err().to_string();
    assert!(e.contains("fisheye_pair") && e.contains("nuScenes"), "{e}");

    // A camera without its intrinsic: colouring is refused naming the camera and the way
    // out; `none` still reads the scan.
    let table = dir.path().join("v1.0-test").join("calibrated_sensor.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&table).unwrap()).unwrap();
    let sensors: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(dir.path().join("v1.0-test").join("sensor.json")).unwrap()).unwrap();
    let back = sensors.iter().find(|s| s["channel"] == "CAM_BACK").unwrap()["token"].clone();
    for r in rows.iter_mut().filter(|r| r["sensor_token"] == back) {
        r["camera_intrinsic"] = serde_json::json!([]);
    }
    std::fs::write(&table, serde_json::to_vec(&rows).unwrap()).unwrap();
    let view = SplitView::open(DatasetKind::NuscenesAg, dir.path(), Split::Test, &DatasetConfig::default()).unwrap();
    let e = load_ground_raw(&view, 0, None, Some(PointColours::GroundCamera)).unwrap_err().to_string();
    assert!(e.contains("CAM_BACK") && e.contains("camera_intrinsic") && e.contains("\"none\""), "{e}");
    assert!(load_ground_raw(&view, 0, None, Some(PointColours::Uncoloured)).unwrap().xyz.is_some());
}
