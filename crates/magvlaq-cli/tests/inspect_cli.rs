//! Runs the `magvlaq inspect` binary on fixture trees and checks what it prints.

use std::process::Command;

use magvlaq_data::fixtures::{write_kitti, write_nuscenes, KittiFixture, NuscenesFixture};

fn magvlaq() -> Command {
    Command::new(env!("CARGO_BIN_EXE_magvlaq"))
}

#[test]
fn inspect_prints_correct_counts_as_json_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    write_kitti(dir.path(), &KittiFixture::default()).unwrap();
    let plot = dir.path().join("tracks.png");
    let out = magvlaq()
        .args(["inspect", "--dataset", "kitti360-ag", "--json", "--deep", "--root"])
        .arg(dir.path())
        .arg("--plot")
        .arg(&plot)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let splits = v["splits"].as_array().unwrap();
    // Hand-computed in magvlaq-data's tests: per sequence 8/3/6 queries and 4/1/3 tiles.
    let want = [("train", 16, 8), ("val", 6, 2), ("test", 12, 6)];
    for (s, (name, q, t)) in splits.iter().zip(want) {
        assert_eq!(s["split"], name);
        assert_eq!(s["queries"], q, "{name}");
        assert_eq!(s["tiles"], t, "{name}");
        assert_eq!(s["queries_without_tile"], 0, "{name}");
        assert_eq!(s["sequences"]["2013_05_28_drive_0003_sync"]["queries"], q / 2);
    }
    assert_eq!(v["calibration"], true);
    let png = image::open(&plot).unwrap();
    assert_eq!((png.width(), png.height()), (2 * 560, 460));
}

#[test]
fn inspect_table_for_nuscenes() {
    let dir = tempfile::tempdir().unwrap();
    write_nuscenes(dir.path(), &NuscenesFixture::default()).unwrap();
    let out = magvlaq().args(["inspect", "--dataset", "nuscenes-ag", "--root"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let line = text.lines().find(|l| l.starts_with("test") && l.contains("(all)")).unwrap();
    let cols: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(cols[2..], ["24", "16", "0"], "{line}");
    assert!(text.contains("boston-seaport") && text.contains("singapore-onenorth"));
}

#[test]
fn inspect_errors_name_the_file_and_fail() {
    let dir = tempfile::tempdir().unwrap();
    write_kitti(dir.path(), &KittiFixture::default()).unwrap();
    let bin = dir.path().join("data_3d_voxel0.5/2013_05_28_drive_0000_sync/velodyne_points/data/0000000004.bin");
    std::fs::write(&bin, [0u8; 13]).unwrap();
    let out = magvlaq().args(["inspect", "--dataset", "kitti360-ag", "--root"]).arg(dir.path()).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("truncated point file") && err.contains("0000000004.bin"), "{err}");
    let out = magvlaq().args(["inspect", "--dataset", "kitti-typo", "--root", "."]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown dataset"));
}
