//! nuScenes-AG reader on fixture trees built from code.

use std::path::Path;

use magvlaq_data::fixtures::{write_nuscenes, NuscenesFixture};
use magvlaq_data::nuscenes::{local_to_utm, CAMERAS, LOCATION_ORIGINS};
use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Modalities, Split, SplitView};
use magvlaq_geo::latlon_to_utm;

const NUS: DatasetKind = DatasetKind::NuscenesAg;

fn fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_nuscenes(dir.path(), &NuscenesFixture::default()).unwrap();
    dir
}

fn open(root: &Path, split: Split) -> Result<SplitView, magvlaq_data::DataError> {
    SplitView::open(NUS, root, split, &DatasetConfig::default())
}

#[test]
fn split_counts_match_hand_computation() {
    let dir = fixture();
    // 2 locations x 12 samples in sample.json order (global index 0..24). Val = the last
    // int(12 * 0.1) = 1 sample of each location. Train = global index % 4 == 0 outside val:
    // 0, 4, 8 and 12, 16, 20. Test = all 24 of v1.0-test.
    let train = open(dir.path(), Split::Train).unwrap();
    assert_eq!(train.queries.len(), 6);
    assert_eq!(open(dir.path(), Split::Val).unwrap().queries.len(), 2);
    assert_eq!(open(dir.path(), Split::Test).unwrap().queries.len(), 24);
    // Tiles: 8 per location and version; train keeps every 4th (2 per location).
    assert_eq!(train.tiles.len(), 4);
    assert_eq!(open(dir.path(), Split::Test).unwrap().tiles.len(), 16);
}

#[test]
fn positions_use_origins_and_the_boston_rotation() {
    let dir = fixture();
    let test = open(dir.path(), Split::Test).unwrap();
    let sing = test.queries.iter().find(|q| q.sequence == "singapore-onenorth" && q.frame.ends_with("-s2")).unwrap();
    let o = latlon_to_utm(LOCATION_ORIGINS[1].1, LOCATION_ORIGINS[1].2).unwrap();
    assert!((sing.utm[0] - (o.easting + 6.0)).abs() < 1e-6 && (sing.utm[1] - o.northing).abs() < 1e-6);
    assert_eq!((sing.zone.number, sing.lat > 0.0), (48, true));
    let bos = test.queries.iter().find(|q| q.sequence == "boston-seaport" && q.frame.ends_with("-s2")).unwrap();
    let ob = latlon_to_utm(LOCATION_ORIGINS[0].1, LOCATION_ORIGINS[0].2).unwrap();
    // (6, 0) rotated clockwise by 1.5 degrees: (6 cos, -6 sin).
    let a = 1.5f64.to_radians();
    assert!((bos.utm[0] - (ob.easting + 6.0 * a.cos())).abs() < 1e-6);
    assert!((bos.utm[1] - (ob.northing - 6.0 * a.sin())).abs() < 1e-6);
    assert_eq!(bos.zone.number, 19);
    assert_eq!(local_to_utm("boston-seaport", 0.0, 0.0).unwrap().zone.number, 19);
    // Tiles are in their location's zone.
    assert!(test.tiles.iter().any(|t| t.zone.number == 19) && test.tiles.iter().any(|t| t.zone.number == 48));
}

#[test]
fn six_cameras_in_reference_order_and_points() {
    let dir = fixture();
    let cfg = DatasetConfig { maps: MapSelection::Both, ..Default::default() };
    let v = SplitView::open(NUS, dir.path(), Split::Test, &cfg).unwrap();
    let q = &v.queries[0];
    assert_eq!(q.images.len(), 6);
    for (p, cam) in q.images.iter().zip(CAMERAS) {
        assert!(p.to_string_lossy().contains(&format!("samples/{cam}_size256/")), "{}", p.display());
    }
    let obs = v.load_query(0, Modalities::ALL).unwrap();
    assert_eq!(obs.images.len(), 6);
    let pc = obs.points.unwrap();
    assert_eq!((pc.len(), pc.intensity.map(|i| i.len())), (10, Some(10)));
    assert_eq!(v.load_tile(0).unwrap().images.len(), 2);
}

#[test]
fn location_filter() {
    let dir = fixture();
    let mut cfg = DatasetConfig::default();
    cfg.nuscenes.locations = vec!["boston-seaport".into()];
    let v = SplitView::open(NUS, dir.path(), Split::Test, &cfg).unwrap();
    assert_eq!(v.queries.len(), 12);
    assert!(v.queries.iter().all(|q| q.sequence == "boston-seaport"));
    cfg.nuscenes.locations = vec!["atlantis".into()];
    let e = SplitView::open(NUS, dir.path(), Split::Test, &cfg).unwrap_err().to_string();
    assert!(e.contains("atlantis"), "{e}");
}

#[test]
fn table_errors_name_the_file() {
    let dir = fixture();
    let t = dir.path().join("v1.0-test");
    std::fs::remove_file(t.join("log.json")).unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("missing file") && e.contains("log.json"), "{e}");
    std::fs::write(t.join("log.json"), "[{\"token\": 3}]").unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("malformed table") && e.contains("log.json"), "{e}");
    std::fs::write(t.join("log.json"), "[]").unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("log token") && e.contains("not defined"), "{e}");
    std::fs::remove_dir_all(&t).unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("missing folder") && e.contains("v1.0-test"), "{e}");
}

#[test]
fn missing_sensor_files_and_truncated_points_are_named() {
    let dir = fixture();
    let lidar_dir = dir.path().join("samples/LIDAR_TOP");
    let first = std::fs::read_dir(&lidar_dir).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    let mut bytes = std::fs::read(&first).unwrap();
    bytes.truncate(bytes.len() - 4);
    std::fs::write(&first, bytes).unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("truncated point file") && e.contains("20-byte"), "{e}");
    std::fs::remove_file(&first).unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("missing file") && e.contains("LIDAR_TOP"), "{e}");
    let dir = fixture();
    let cam = dir.path().join("samples/CAM_BACK_size256");
    std::fs::remove_dir_all(&cam).unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("CAM_BACK_size256"), "{e}");
}

#[test]
fn sample_without_a_sensor_record_is_a_count_mismatch() {
    let dir = fixture();
    let p = dir.path().join("v1.0-test/sample_data.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    rows.retain(|r| {
        !(r["token"].as_str().unwrap().ends_with("-s3-CAM_FRONT") && r["token"].as_str().unwrap().contains("scene-0"))
    });
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("count mismatch") && e.contains("no CAM_FRONT record"), "{e}");
}
