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
