//! KITTI360-AG reader on fixture trees built from code: every reader path and error.

use std::path::Path;

use magvlaq_data::fixtures::{kitti_frame_utm, write_kitti, KittiFixture};
use magvlaq_data::inspect::{deep_check, inspect};
use magvlaq_data::kitti360::{sequence_name, KittiCamera, KittiOptions};
use magvlaq_data::{
    DataError, DatasetConfig, DatasetKind, MapSelection, MapType, Modalities, PointFormat, Split, SplitConfig,
    SplitView,
};

const KITTI: DatasetKind = DatasetKind::Kitti360Ag;

fn fixture(spec: &KittiFixture) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_kitti(dir.path(), spec).unwrap();
    dir
}

fn open(root: &Path, split: Split) -> Result<SplitView, DataError> {
    SplitView::open(KITTI, root, split, &DatasetConfig::default())
}

#[test]
fn split_counts_match_hand_computation() {
    let dir = fixture(&KittiFixture::default());
    // 40 frames: train part int(40 * .85) = 34, val = last int(3.4) = 3 -> train 0..31 every
    // 4th (8), val 31..34 (3), test 34..40 (6). 20 tiles: 17 | 1 -> train 0..16 every 4th (4),
    // val 16 (1), test 17..20 (3). Two sequences.
    for (split, q, t) in [(Split::Train, 8, 4), (Split::Val, 3, 1), (Split::Test, 6, 3)] {
        let v = open(dir.path(), split).unwrap();
        assert_eq!((v.queries.len(), v.tiles.len()), (2 * q, 2 * t), "{split}");
    }
    let train = open(dir.path(), Split::Train).unwrap();
    let frames: Vec<&str> = train.queries.iter().take(8).map(|q| q.frame.as_str()).collect();
    assert_eq!(
        frames,
        [
            "0000000000",
            "0000000004",
            "0000000008",
            "0000000012",
            "0000000016",
            "0000000020",
            "0000000024",
            "0000000028"
        ]
    );
    assert_eq!(train.queries[0].sequence, sequence_name("0000"));
    assert_eq!(train.tiles[1].name.split('@').next(), Some("0000004"));
}

#[test]
fn positions_come_from_oxts_and_tile_names() {
    let spec = KittiFixture::default();
    let dir = fixture(&spec);
    let test = open(dir.path(), Split::Test).unwrap();
    let q = &test.queries[0];
    let want = kitti_frame_utm(&spec, 0, 34).unwrap();
    assert!((q.utm[0] - want.easting).abs() < 1e-3 && (q.utm[1] - want.northing).abs() < 1e-3);
    assert_eq!(q.zone.number, 32);
    // Tile 17 of sequence 0 sits 68 m east of the first frame, exactly like frame 34.
    assert!((test.tiles[0].utm[0] - want.easting).abs() < 1e-2);
    assert_eq!(test.calib.as_ref().map(|c| c.perspective.is_some()), Some(true));
}

#[test]
fn loads_images_points_and_both_map_types() {
    let dir = fixture(&KittiFixture::default());
    let cfg = DatasetConfig { maps: MapSelection::Both, ..Default::default() };
    let v = SplitView::open(KITTI, dir.path(), Split::Test, &cfg).unwrap();
    let obs = v.load_query(0, Modalities::ALL).unwrap();
    assert_eq!(obs.images.len(), 1);
    assert_eq!((obs.images[0].width(), obs.images[0].height()), (16, 8));
    assert_eq!(obs.points.as_ref().map(|p| p.len()), Some(16));
    let no_lidar = v.load_query(0, Modalities { camera: true, lidar: false }).unwrap();
    assert!(no_lidar.points.is_none(), "a dropped sensor is None, not zeros");
    let tile = v.load_tile(0).unwrap();
    assert_eq!(tile.images.iter().map(|(m, _)| *m).collect::<Vec<_>>(), vec![MapType::Satellite, MapType::Roadmap]);
    assert!(v.tiles[0].images[1].1.to_string_lossy().contains("roadmap"));
    assert_eq!(deep_check(&v).unwrap(), 2 * 6 * 2 + 2 * 3 * 2);
}

#[test]
fn fisheye_camera_and_explicit_sequences() {
    let dir = fixture(&KittiFixture::default());
    let cfg = DatasetConfig {
        kitti: KittiOptions {
            sequences: vec!["0003".into()],
            camera: KittiCamera::Fisheye0203,
            point_format: PointFormat::Xyz,
            ..Default::default()
        },
        ..Default::default()
    };
    let v = SplitView::open(KITTI, dir.path(), Split::Test, &cfg).unwrap();
    assert_eq!(v.queries.len(), 6);
    assert!(v.queries[0].images[0].to_string_lossy().contains("image_0203/data_rgb"));
    assert_eq!(v.queries[0].sequence, sequence_name("0003"));
    let cfg = DatasetConfig {
        kitti: KittiOptions { sequences: vec!["0099".into()], ..Default::default() },
        ..Default::default()
    };
    let e = SplitView::open(KITTI, dir.path(), Split::Test, &cfg).unwrap_err().to_string();
    assert!(e.contains("missing folder") && e.contains("2013_05_28_drive_0099_sync"), "{e}");
}

#[test]
fn xyzi_points_are_read_when_configured() {
    let spec = KittiFixture { points_per_frame: 16, ..Default::default() };
    let dir = fixture(&spec);
    let cfg = DatasetConfig {
        kitti: KittiOptions { point_format: PointFormat::Xyzi, ..Default::default() },
        ..Default::default()
    };
    // 16 xyz points = 192 bytes = 12 xyzi records: a valid length, read as 12 points.
    let v = SplitView::open(KITTI, dir.path(), Split::Test, &cfg).unwrap();
    let p = v.load_query(0, Modalities { camera: false, lidar: true }).unwrap().points.unwrap();
    assert_eq!((p.len(), p.intensity.map(|i| i.len())), (12, Some(12)));
    // 15 xyz points = 180 bytes: not a whole number of 16-byte records.
    let dir = fixture(&KittiFixture { points_per_frame: 15, ..Default::default() });
    let e = SplitView::open(KITTI, dir.path(), Split::Test, &cfg).unwrap_err().to_string();
    assert!(e.contains("truncated point file") && e.contains("16-byte"), "{e}");
}

#[test]
fn coverage_counts_queries_without_a_tile() {
    // Tiles every 2 m cover only the first 38 m of an 78 m track.
    let dir = fixture(&KittiFixture { tile_step_m: 2.0, ..Default::default() });
    let (report, _) = inspect(KITTI, dir.path(), &DatasetConfig::default()).unwrap();
    let by = |s: Split| report.splits.iter().find(|x| x.split == s).unwrap().clone();
    // test: frames at 68..78 m, tiles at 34..38 m -> all 6 per sequence uncovered.
    assert_eq!(by(Split::Test).queries_without_tile, 12);
    // train: frames 0..56 every 8 m, tiles at 0, 8, 16, 24 -> only the frame at 56 m.
    assert_eq!(by(Split::Train).queries_without_tile, 2);
    // val: frames 62, 64, 66 vs the tile at 32 m.
    assert_eq!(by(Split::Val).queries_without_tile, 6);
    let seq = &by(Split::Test).sequences[&sequence_name("0000")];
    assert_eq!((seq.queries, seq.tiles, seq.queries_without_tile), (6, 3, 6));
    let ext = seq.query_extent.unwrap();
    assert!((ext.max_e - ext.min_e - 10.0).abs() < 1e-3);
    assert!(report.calibration);
}

fn seq_dir(root: &Path, top: &str, sub: &str) -> std::path::PathBuf {
    root.join(top).join(sequence_name("0000")).join(sub)
}

#[test]
fn missing_folder_is_named() {
    let dir = fixture(&KittiFixture::default());
    std::fs::remove_dir_all(seq_dir(dir.path(), "data_poses", "oxts/data")).unwrap();
    let e = open(dir.path(), Split::Train).unwrap_err().to_string();
    assert!(e.contains("missing folder") && e.contains("oxts/data"), "{e}");
    let e = open(&dir.path().join("nowhere"), Split::Train).unwrap_err().to_string();
    assert!(e.contains("missing folder") && e.contains("nowhere"), "{e}");
}

#[test]
fn count_mismatch_and_missing_frames_are_named() {
    let dir = fixture(&KittiFixture::default());
    let lidar = seq_dir(dir.path(), "data_3d_voxel0.5", "velodyne_points/data");
    std::fs::remove_file(lidar.join("0000000005.bin")).unwrap();
    let e = open(dir.path(), Split::Train).unwrap_err();
    assert!(matches!(e, DataError::CountMismatch { .. }), "{e}");
    assert!(e.to_string().contains("holds 40 files") && e.to_string().contains("holds 39"), "{e}");
    // Same count, different names: the missing frame's file is named.
    std::fs::write(lidar.join("0000000099.bin"), [0u8; 12]).unwrap();
    let e = open(dir.path(), Split::Train).unwrap_err().to_string();
    assert!(e.contains("0000000005.bin") && e.contains("frame 0000000005"), "{e}");
}

#[test]
fn malformed_tile_name_is_named() {
    let dir = fixture(&KittiFixture::default());
    for m in ["satellite", "roadmap"] {
        let d = dir.path().join(format!("data_aerial_1_20_320_{m}")).join(sequence_name("0000"));
        std::fs::write(d.join("0000000@notanumber@5.0@48.9@8.3.png"), b"x").unwrap();
    }
    // The bad name sorts first: it is tile 0, part of the training split.
    let e = open(dir.path(), Split::Train).unwrap_err().to_string();
    assert!(e.contains("malformed tile name") && e.contains("notanumber"), "{e}");
}

#[test]
fn roadmap_missing_a_tile_is_named() {
    let dir = fixture(&KittiFixture::default());
    let sat = dir.path().join("data_aerial_1_20_320_satellite").join(sequence_name("0000"));
    let road = dir.path().join("data_aerial_1_20_320_roadmap").join(sequence_name("0000"));
    let victim = std::fs::read_dir(&sat).unwrap().next().unwrap().unwrap().file_name();
    std::fs::remove_file(road.join(&victim)).unwrap();
    let cfg = DatasetConfig { maps: MapSelection::Both, ..Default::default() };
    let e = SplitView::open(KITTI, dir.path(), Split::Test, &cfg).unwrap_err().to_string();
    assert!(e.contains("missing file") && e.contains(&*victim.to_string_lossy()), "{e}");
    // Satellite alone is still fine.
    assert!(open(dir.path(), Split::Test).is_ok());
}

#[test]
fn truncated_point_file_is_named() {
    let dir = fixture(&KittiFixture::default());
    let f = seq_dir(dir.path(), "data_3d_voxel0.5", "velodyne_points/data").join("0000000000.bin");
    let mut bytes = std::fs::read(&f).unwrap();
    bytes.extend_from_slice(&[1, 2]);
    std::fs::write(&f, bytes).unwrap();
    let e = open(dir.path(), Split::Train).unwrap_err().to_string();
    assert!(e.contains("truncated point file") && e.contains("0000000000.bin") && e.contains("194 bytes"), "{e}");
}

#[test]
fn unreadable_image_is_named() {
    let dir = fixture(&KittiFixture::default());
    let f = seq_dir(dir.path(), "data_2d_raw_resize320", "image_00/data_rect").join("0000000034.png");
    std::fs::write(&f, b"definitely not a png").unwrap();
    let v = open(dir.path(), Split::Test).unwrap();
    let e = v.load_query(0, Modalities::ALL).unwrap_err().to_string();
    assert!(e.contains("unreadable image") && e.contains("0000000034.png"), "{e}");
    assert!(deep_check(&v).unwrap_err().to_string().contains("0000000034.png"));
}

#[test]
fn empty_split_is_an_error() {
    let dir = fixture(&KittiFixture::default());
    let cfg = DatasetConfig { split: SplitConfig { val_fraction: 0.0, ..Default::default() }, ..Default::default() };
    let e = SplitView::open(KITTI, dir.path(), Split::Val, &cfg).unwrap_err().to_string();
    assert!(e.contains("empty val split") && e.contains("0 queries"), "{e}");
    // Allowed where the caller asks for it (inspection).
    assert!(SplitView::open_allow_empty(KITTI, dir.path(), Split::Val, &cfg).unwrap().queries.is_empty());
}

#[test]
fn bad_pose_file_is_named() {
    let dir = fixture(&KittiFixture::default());
    let f = seq_dir(dir.path(), "data_poses", "oxts/data").join("0000000036.txt");
    std::fs::write(&f, "not a pose\n").unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("malformed pose file") && e.contains("0000000036.txt"), "{e}");
}

/// An oxts pose far from its drive (issue 18): it used to pick the UTM zone and every
/// tile name was blamed instead; now the pose file is named.
#[test]
fn a_pose_far_from_its_drive_is_named_not_the_tiles() {
    let dir = fixture(&KittiFixture::default());
    // The first test frame of the first sequence: valid syntax, about 850 km east (UTM zone
    // 34 instead of 32, which it used to impose on the tiles).
    let f = seq_dir(dir.path(), "data_poses", "oxts/data").join("0000000034.txt");
    let text = std::fs::read_to_string(&f).unwrap();
    let mut fields: Vec<String> = text.split_whitespace().map(String::from).collect();
    fields[1] = "20.0".into();
    std::fs::write(&f, fields.join(" ") + "\n").unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(
        e.contains("malformed pose file") && e.contains("0000000034.txt") && e.contains("km from the drive"),
        "{e}"
    );
    assert!(!e.contains("tile"), "{e}");
}

/// An empty LiDAR file (issue 18) is named at open and by the deep check.
#[test]
fn an_empty_point_file_is_named() {
    let dir = fixture(&KittiFixture::default());
    let f = seq_dir(dir.path(), "data_3d_voxel0.5", "velodyne_points/data").join("0000000034.bin");
    std::fs::write(&f, b"").unwrap();
    let e = open(dir.path(), Split::Test).unwrap_err().to_string();
    assert!(e.contains("holds no points") && e.contains("0000000034.bin"), "{e}");
}

#[test]
fn the_papers_seven_sequences_are_read_by_default_and_others_when_asked() {
    let dir = fixture(&KittiFixture { drives: vec!["0000".into(), "0002".into()], ..KittiFixture::default() });
    // 0002 is not among the paper's sequences: left out, and said so.
    let v = open(dir.path(), Split::Train).unwrap();
    assert!(v.queries.iter().all(|q| q.sequence == sequence_name("0000")));
    assert_eq!(v.skipped_sequences, vec![sequence_name("0002")]);
    let cfg = |kitti: KittiOptions| DatasetConfig { kitti, ..DatasetConfig::default() };
    let all = SplitView::open(
        KITTI,
        dir.path(),
        Split::Train,
        &cfg(KittiOptions { all_sequences: true, ..Default::default() }),
    )
    .unwrap();
    assert_eq!(all.queries.len(), 2 * v.queries.len(), "both sequences with all_sequences");
    assert!(all.skipped_sequences.is_empty());
    let named = SplitView::open(
        KITTI,
        dir.path(),
        Split::Train,
        &cfg(KittiOptions { sequences: vec!["0002".into()], ..Default::default() }),
    )
    .unwrap();
    assert!(named.queries.iter().all(|q| q.sequence == sequence_name("0002")), "a named sequence is read");
    let (report, _) = inspect(KITTI, dir.path(), &DatasetConfig::default()).unwrap();
    assert_eq!(report.skipped_sequences, vec![sequence_name("0002")]);

    // A root with none of the paper's sequences is an error that says what to set.
    let other = fixture(&KittiFixture { drives: vec!["0002".into()], ..KittiFixture::default() });
    let err = open(other.path(), Split::Train).unwrap_err().to_string();
    assert!(err.contains("2013_05_28_drive_0002_sync") && err.contains("all_sequences"), "{err}");
}
