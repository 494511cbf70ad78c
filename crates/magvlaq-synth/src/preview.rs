//! A contact sheet of a written KITTI360-AG tree: per row the forward camera above the
//! fisheye pair, a north-up LiDAR bird's-eye view (with the nearest tile's footprint),
//! the nearest satellite tile and its road-map tile. Reads only the files on disk.

use std::path::{Path, PathBuf};

use image::RgbImage;
use magvlaq_data::tiles::parse_tile_name;

use crate::error::SynthError;
use crate::io::write_png;
use crate::layout_kitti::{frame_paths, FISHEYE_DIR, IMAGE00_DIR, ROADMAP_DIR, SATELLITE_DIR};
use crate::lidar::from_bin;

/// Cell side of the sheet (px).
const CELL: u32 = 320;
/// Gap between cells (px).
const GAP: u32 = 4;
/// Bird's-eye view scale (m/px).
const BEV_M_PER_PX: f64 = 0.25;
/// Columns per row.
const COLUMNS: u32 = 4;
const BACKGROUND: [u8; 3] = [24, 24, 28];

fn layout_err(path: &Path, reason: impl Into<String>) -> SynthError {
    SynthError::Layout { path: path.to_path_buf(), reason: reason.into() }
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, SynthError> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).map_err(|e| SynthError::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    v.sort();
    Ok(v)
}

fn load_rgb(path: &Path) -> Result<RgbImage, SynthError> {
    Ok(image::open(path).map_err(|e| SynthError::Image { path: path.to_path_buf(), source: e })?.to_rgb8())
}

/// Nearest-neighbour blit of `src` scaled into the rectangle (x, y, w, h) of `dst`.
fn blit(dst: &mut RgbImage, src: &RgbImage, x: u32, y: u32, w: u32, h: u32) {
    for j in 0..h {
        for i in 0..w {
            let si = (u64::from(i) * u64::from(src.width()) / u64::from(w.max(1))) as u32;
            let sj = (u64::from(j) * u64::from(src.height()) / u64::from(h.max(1))) as u32;
            if x + i < dst.width() && y + j < dst.height() && si < src.width() && sj < src.height() {
                dst.put_pixel(x + i, y + j, *src.get_pixel(si, sj));
            }
        }
    }
}

/// Parses lat, lon and yaw from an oxts line.
pub fn parse_oxts(text: &str) -> Option<(f64, f64, f64)> {
    let v: Vec<f64> = text.split_whitespace().take(6).map(|s| s.parse().ok()).collect::<Option<_>>()?;
    if v.len() < 6 {
        return None;
    }
    Some((v[0], v[1], v[5]))
}

fn height_colour(z: f32) -> [u8; 3] {
    // z in the velodyne frame; ground is at about -1.73 m.
    let h = (z + 1.73).clamp(0.0, 20.0);
    if h < 0.3 {
        [70, 70, 78]
    } else {
        let t = (h / 12.0).min(1.0);
        [(255.0 * t) as u8, (220.0 - 120.0 * t) as u8, (255.0 * (1.0 - t)) as u8]
    }
}

fn bev(points: &[[f32; 3]], yaw: f64, tile_offset: Option<[f64; 2]>, tile_side_m: f64) -> RgbImage {
    let mut img = RgbImage::from_pixel(CELL, CELL, image::Rgb([12, 12, 16]));
    let c = f64::from(CELL) / 2.0;
    let (s, co) = yaw.sin_cos();
    let mut put = |e: f64, n: f64, col: [u8; 3]| {
        let i = (c + e / BEV_M_PER_PX).floor();
        let j = (c - n / BEV_M_PER_PX).floor();
        if i >= 0.0 && j >= 0.0 && i < f64::from(CELL) && j < f64::from(CELL) {
            img.put_pixel(i as u32, j as u32, image::Rgb(col));
        }
    };
    // Ground first, then higher points on top.
    let mut order: Vec<&[f32; 3]> = points.iter().collect();
    order.sort_by(|a, b| a[2].total_cmp(&b[2]));
    for p in order {
        let (x, y) = (f64::from(p[0]), f64::from(p[1]));
        let (e, n) = (co * x - s * y, s * x + co * y);
        put(e, n, height_colour(p[2]));
        if p[2] + 1.73 > 0.3 {
            // Structures as 2x2 dots so walls read as lines.
            put(e + BEV_M_PER_PX, n, height_colour(p[2]));
            put(e, n - BEV_M_PER_PX, height_colour(p[2]));
            put(e + BEV_M_PER_PX, n - BEV_M_PER_PX, height_colour(p[2]));
        }
    }
    if let Some([dx, dy]) = tile_offset {
        let h = tile_side_m / 2.0;
        let steps = (tile_side_m / BEV_M_PER_PX * 4.0) as usize;
        for k in 0..=steps {
            let t = -h + tile_side_m * k as f64 / steps as f64;
            for (e, n) in [(t, -h), (t, h), (-h, t), (h, t)] {
                put(dx + e, dy + n, [255, 255, 0]);
            }
        }
    }
    for k in 0..12 {
        let r = f64::from(k) * BEV_M_PER_PX;
        put(co * r, s * r, [255, 40, 40]);
    }
    img
}

/// Writes a contact sheet of `frames` frames spread over all sequences of the tree at
/// `out_root` to `png`.
pub fn write_preview(out_root: &Path, png: &Path, frames: usize) -> Result<(), SynthError> {
    let seq_root = out_root.join(IMAGE00_DIR);
    let seqs: Vec<String> = sorted_entries(&seq_root)?
        .into_iter()
        .filter(|p| p.is_dir())
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect();
    if seqs.is_empty() {
        return Err(layout_err(&seq_root, "no sequences"));
    }
    let mut all: Vec<(String, usize)> = Vec::new();
    for s in &seqs {
        let dir = seq_root.join(s).join("image_00/data_rect");
        let n = sorted_entries(&dir)?.len();
        all.extend((0..n).map(|k| (s.clone(), k)));
    }
    if all.is_empty() {
        return Err(layout_err(&seq_root, "no frames"));
    }
    let rows = frames.clamp(1, all.len()) as u32;
    let picks: Vec<&(String, usize)> = (0..rows as usize)
        .map(|r| &all[((r as f64 + 0.5) * all.len() as f64 / f64::from(rows)) as usize % all.len()])
        .collect();
    let width = COLUMNS * CELL + (COLUMNS - 1) * GAP;
    let height = rows * CELL + (rows - 1) * GAP;
    let mut sheet = RgbImage::from_pixel(width, height, image::Rgb(BACKGROUND));
    for (r, (seq, k)) in picks.into_iter().enumerate() {
        let y = r as u32 * (CELL + GAP);
        let paths = frame_paths(out_root, seq, *k);
        let cam = load_rgb(&paths.image00)?;
        let cam_h = (u64::from(cam.height()) * u64::from(CELL) / u64::from(cam.width().max(1))) as u32;
        blit(&mut sheet, &cam, 0, y, CELL, cam_h.min(CELL));
        let fish = load_rgb(&paths.fisheye)?;
        let fish_h = (u64::from(fish.height()) * u64::from(CELL) / u64::from(fish.width().max(1))) as u32;
        let fish_h = fish_h.min(CELL.saturating_sub(cam_h + GAP));
        blit(&mut sheet, &fish, 0, y + cam_h + GAP, CELL, fish_h);
        let text = std::fs::read_to_string(&paths.oxts).map_err(|e| SynthError::io(&paths.oxts, e))?;
        let (lat, lon, yaw) = parse_oxts(&text).ok_or_else(|| layout_err(&paths.oxts, "bad oxts line"))?;
        let utm = magvlaq_geo::latlon_to_utm(lat, lon)?;
        let bytes = std::fs::read(&paths.velodyne).map_err(|e| SynthError::io(&paths.velodyne, e))?;
        let points = from_bin(&bytes).ok_or_else(|| layout_err(&paths.velodyne, "length not a multiple of 12"))?;
        let sat_dir = out_root.join(SATELLITE_DIR).join(seq);
        let nearest = sorted_entries(&sat_dir)?
            .into_iter()
            .filter_map(|p| {
                let name = p.file_name()?.to_string_lossy().into_owned();
                let t = parse_tile_name(Path::new(&name), None).ok()?;
                Some(((t.east - utm.easting).hypot(t.north - utm.northing), t, name))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let offset = nearest.as_ref().map(|(_, t, _)| [t.east - utm.easting, t.north - utm.northing]);
        let sat_img = match &nearest {
            Some((_, _, name)) => Some(load_rgb(&sat_dir.join(name))?),
            None => None,
        };
        let side_m = sat_img.as_ref().map_or(32.0, |i| f64::from(i.width()) * 0.1);
        blit(&mut sheet, &bev(&points, yaw, offset, side_m), CELL + GAP, y, CELL, CELL);
        if let (Some(img), Some((_, _, name))) = (sat_img, &nearest) {
            blit(&mut sheet, &img, 2 * (CELL + GAP), y, CELL, CELL);
            let map = load_rgb(&out_root.join(ROADMAP_DIR).join(seq).join(name))?;
            blit(&mut sheet, &map, 3 * (CELL + GAP), y, CELL, CELL);
        }
    }
    // The fisheye folder is checked to exist so a partial tree fails loudly.
    if !out_root.join(FISHEYE_DIR).is_dir() {
        return Err(layout_err(&out_root.join(FISHEYE_DIR), "missing"));
    }
    if let Some(dir) = png.parent().filter(|d| !d.as_os_str().is_empty()) {
        crate::io::mkdirs(dir)?;
    }
    write_png(png, sheet.as_raw(), width, height)
}
