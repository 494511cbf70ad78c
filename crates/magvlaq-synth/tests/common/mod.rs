//! Shared helpers of the integration tests: small configs and readers of the tree.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use magvlaq_data::tiles::{parse_tile_name, tile_index};
use magvlaq_synth::layout_kitti::{self, SATELLITE_DIR};
use magvlaq_synth::{Preset, SynthConfig};

/// A config smaller than `tiny` for tests that generate twice.
pub fn micro(seed: u64) -> SynthConfig {
    let mut cfg = SynthConfig::preset(Preset::Tiny, seed);
    cfg.frames_per_sequence = 8;
    cfg.camera.fisheye_size = 48;
    cfg.lidar.azimuth_steps = 120;
    cfg.aerial.tile_px = 96;
    cfg.aerial.zoom = 18;
    cfg
}

/// Every file under `root`, sorted, as (relative path, bytes).
pub fn tree(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).expect("readable dir") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).expect("under root").to_path_buf();
                out.push((rel, std::fs::read(&p).expect("readable file")));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Sorted file names of a folder.
pub fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// (lat, lon, yaw) of a frame.
pub fn oxts(root: &Path, seq: &str, k: usize) -> (f64, f64, f64) {
    let p = layout_kitti::frame_paths(root, seq, k).oxts;
    let text = std::fs::read_to_string(&p).expect("oxts");
    let v: Vec<f64> = text.split_whitespace().map(|s| s.parse().expect("number")).collect();
    assert_eq!(v.len(), 30, "{}", p.display());
    (v[0], v[1], v[5])
}

/// UTM (east, north) of a frame from its oxts lat/lon.
pub fn frame_utm(root: &Path, seq: &str, k: usize) -> [f64; 2] {
    let (lat, lon, _) = oxts(root, seq, k);
    magvlaq_geo::latlon_to_utm(lat, lon).expect("utm").en()
}

/// A tile name's fields: running index, UTM east/north, lat/lon.
#[derive(Debug, Clone, Copy)]
#[allow(dead_code)] // not every test crate that includes this module reads every field
pub struct Tile {
    pub index: usize,
    pub east: f64,
    pub north: f64,
    pub lat: f64,
    pub lon: f64,
}

/// Parsed tiles of a sequence in sorted-name order (the reader's parser).
pub fn tiles(root: &Path, seq: &str) -> Vec<(String, Tile)> {
    names(&root.join(SATELLITE_DIR).join(seq))
        .into_iter()
        .map(|n| {
            let path = Path::new(&n);
            let t = parse_tile_name(path, None).unwrap_or_else(|e| panic!("bad tile name {n}: {e}"));
            let index = tile_index(path).unwrap_or_else(|| panic!("no running index in {n}"));
            (n, Tile { index, east: t.east, north: t.north, lat: t.lat, lon: t.lon })
        })
        .collect()
}

/// The numbers after `key:` in a KITTI calibration text.
pub fn calib_values(text: &str, key: &str) -> Vec<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix(':')))
        .unwrap_or_else(|| panic!("no {key}"))
        .split_whitespace()
        .map(|s| s.parse().expect("number"))
        .collect()
}

/// Reads a PNG as RGB8.
pub fn rgb(path: &Path) -> image::RgbImage {
    image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8()
}
