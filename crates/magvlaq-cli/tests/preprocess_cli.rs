//! `magvlaq preprocess` on both synthetic layouts: the written tensors are what the
//! official KITTI360-AG transforms make of the files (torchvision CenterCrop, PIL
//! bilinear Resize, ToTensor, Normalize with mean 0.5 / std 0.22, recomputed here from the
//! PNGs with the PIL-exact resize that `dinov2_preprocess.rs` checks against PIL), and the
//! positives and negatives follow the radii; and a KITTI sample equals, tensor for tensor,
//! what the official MAG-VLAQ loader itself gives the model for the same files
//! (tools/make_kitti_preprocess_fixture.py runs the checkout's loader functions).

use std::path::{Path, PathBuf};
use std::process::Command;

use magvlaq_model::preprocess::resize_bilinear_pil;
use magvlaq_synth::{generate, Layout, Preset, SynthConfig};
use safetensors::{Dtype, SafeTensors};

/// The tiny preset's input side (configs/tiny.toml).
const INPUT: usize = 28;
/// The official KITTI360-AG loader's statistics.
const MEAN: f32 = 0.5;
const STD: f32 = 0.22;

fn tiny_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml")
}

fn magvlaq() -> Command {
    Command::new(env!("CARGO_BIN_EXE_magvlaq"))
}

/// Runs preprocess; the file's bytes, or stderr on failure.
fn preprocess(dataset: &str, root: &Path, out: &Path, extra: &[&str]) -> Result<Vec<u8>, String> {
    let o = magvlaq()
        .args(["preprocess", "--dataset", dataset, "--split", "test", "--config"])
        .arg(tiny_config())
        .arg("--root")
        .arg(root)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    if o.status.success() {
        Ok(std::fs::read(out).unwrap())
    } else {
        Err(String::from_utf8_lossy(&o.stderr).into_owned())
    }
}

fn f32s(st: &SafeTensors, key: &str) -> (Vec<usize>, Vec<f32>) {
    let v = st.tensor(key).unwrap_or_else(|_| panic!("{key} missing"));
    assert_eq!(v.dtype(), Dtype::F32, "{key}");
    (v.shape().to_vec(), v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

fn f64s(st: &SafeTensors, key: &str) -> Vec<f64> {
    let v = st.tensor(key).unwrap_or_else(|_| panic!("{key} missing"));
    assert_eq!(v.dtype(), Dtype::F64, "{key}");
    v.data().chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect()
}

fn i64s(st: &SafeTensors, key: &str) -> Vec<usize> {
    let v = st.tensor(key).unwrap_or_else(|_| panic!("{key} missing"));
    assert_eq!(v.dtype(), Dtype::I64, "{key}");
    v.data().chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap()) as usize).collect()
}

fn meta(st_bytes: &[u8]) -> serde_json::Value {
    let (_, m) = SafeTensors::read_metadata(st_bytes).unwrap();
    let text = m.metadata().as_ref().and_then(|m| m.get("magvlaq")).expect("metadata").clone();
    serde_json::from_str(&text).unwrap()
}

/// ToTensor + Normalize of an RGB image, CHW.
fn normalise(img: &image::RgbImage) -> Vec<f32> {
    normalise_with(img, [MEAN; 3], [STD; 3])
}

/// ToTensor + Normalize(mean, std), CHW.
fn normalise_with(img: &image::RgbImage, mean: [f32; 3], std: [f32; 3]) -> Vec<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut out = vec![0.0; 3 * h * w];
    for (x, y, p) in img.enumerate_pixels() {
        for c in 0..3 {
            out[c * h * w + y as usize * w + x as usize] = (p[c] as f32 / 255.0 - mean[c]) / std[c];
        }
    }
    out
}

/// torchvision's CenterCrop box: `int(round((size - crop) / 2))`, Python's round (ties to even).
fn centre_crop(img: &image::RgbImage, side: u32) -> image::RgbImage {
    let off = |n: u32| ((n - side) as f64 / 2.0).round_ties_even() as u32;
    image::imageops::crop_imm(img, off(img.width()), off(img.height()), side, side).to_image()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Test query 3 of the tiny KITTI360-AG world with the official loader's statistics, a 40 px
/// centre crop of the tiles (the tiny preset's 28 px input) and, last, the fisheye pair's
/// colours.
const KITTI_OFFICIAL: [&str; 10] = [
    "--index",
    "3",
    "--set",
    "image.normalization=\"MagVlaqLoader\"",
    "--set",
    "aerial.normalization=\"MagVlaqLoader\"",
    "--set",
    "aerial.center_crop=40",
    "--set",
    "lidar.colours=\"fisheye_pair\"",
];

#[test]
fn a_kitti_sample_is_what_the_official_transforms_make_of_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("world");
    generate(&SynthConfig::preset(Preset::Tiny, 2), &world, &|_| {}).unwrap();
    let out = dir.path().join("s.safetensors");
    let bytes = preprocess("kitti360-ag", &world, &out, &KITTI_OFFICIAL[..8]).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let m = meta(&bytes);
    assert_eq!(m["format"], "magvlaq-preprocess-v1");
    assert_eq!(m["query"]["index"], 3);

    // Ground: PIL bilinear resize to 28 x 28, ToTensor, Normalize(0.5, 0.22).
    let png = image::open(m["query"]["images"][0].as_str().unwrap()).unwrap().to_rgb8();
    let want = normalise(&resize_bilinear_pil(&png, INPUT, INPUT).unwrap());
    let (shape, got) = f32s(&st, "ground.image");
    assert_eq!(shape, [1, 3, INPUT, INPUT]);
    assert!(max_diff(&got, &want) < 1e-6, "ground image: {}", max_diff(&got, &want));

    // Aerial: CenterCrop, then the same resize and normalisation.
    let tile_png = image::open(m["nearest_tile"]["images"][0].as_str().unwrap()).unwrap().to_rgb8();
    assert!(tile_png.width() > 40, "the crop must cut something");
    let want = normalise(&resize_bilinear_pil(&centre_crop(&tile_png, 40), INPUT, INPUT).unwrap());
    let (shape, got) = f32s(&st, "aerial.satellite");
    assert_eq!(shape, [1, 3, INPUT, INPUT]);
    assert!(max_diff(&got, &want) < 1e-6, "aerial tile: {}", max_diff(&got, &want));
    let uncropped = normalise(&resize_bilinear_pil(&tile_png, INPUT, INPUT).unwrap());
    assert!(max_diff(&got, &uncropped) > 0.1, "the crop changed the tensor");

    // Utonia's input: M points, features = scaled xyz, rgb, normal; grid non-negative.
    let (cs, coord) = f32s(&st, "lidar.coord");
    let (fs, feat) = f32s(&st, "lidar.feat");
    let g = st.tensor("lidar.grid_coord").unwrap();
    assert_eq!((g.dtype(), g.shape()), (Dtype::I32, &[cs[0], 3][..]));
    assert!(g.data().chunks_exact(4).all(|b| i32::from_le_bytes(b.try_into().unwrap()) >= 0));
    assert_eq!((cs[1], fs), (3, vec![cs[0], 9]));
    assert!(cs[0] > 10, "{} points", cs[0]);
    for (c, f) in coord.chunks(3).zip(feat.chunks(9)) {
        assert_eq!(c, &f[..3], "the first three features are the scaled coordinates");
    }

    // Test split: positives within 25 m, every other tile a negative.
    let q = f64s(&st, "query.utm");
    let pos = i64s(&st, "tiles.positive");
    let neg = i64s(&st, "tiles.negative");
    let nearest = i64s(&st, "tiles.nearest");
    assert!(!pos.is_empty() && pos.contains(&nearest[0]));
    for p in f64s(&st, "tiles.positive_utm").chunks(2) {
        assert!((p[0] - q[0]).hypot(p[1] - q[1]) <= 25.0);
    }
    let tiles = pos.len() + neg.len();
    assert!(pos.iter().all(|p| !neg.contains(p)), "no tile is both");
    assert_eq!(m["positive_tiles"].as_array().unwrap().len(), pos.len());
    assert_eq!((m["positive_radius_m"].as_f64(), m["negative_radius_m"].as_f64()), (Some(25.0), Some(25.0)));
    assert!(tiles > pos.len(), "{tiles} tiles");

    // A dropped camera leaves the image out (and the points uncoloured); a bad row is named.
    let bytes = preprocess("kitti360-ag", &world, &out, &["--index", "3", "--drop", "camera"]).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert!(st.tensor("ground.image").is_err() && st.tensor("lidar.feat").is_ok());
    let e = preprocess("kitti360-ag", &world, &dir.path().join("bad.safetensors"), &["--index", "999"]).unwrap_err();
    assert!(e.contains("--index 999") && e.contains("queries"), "{e}");
    assert!(!dir.path().join("bad.safetensors").exists(), "nothing written on error");
}

fn i32s(st: &SafeTensors, key: &str) -> (Vec<usize>, Vec<i32>) {
    let v = st.tensor(key).unwrap_or_else(|_| panic!("{key} missing"));
    assert_eq!(v.dtype(), Dtype::I32, "{key}");
    (v.shape().to_vec(), v.data().chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().unwrap())).collect())
}

/// The preprocess file of a world made fresh from `world` (in a temporary folder).
fn preprocess_fresh_world(world: &SynthConfig, dataset: &str, extra: &[&str]) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("world");
    generate(world, &root, &|_| {}).unwrap();
    preprocess(dataset, &root, &dir.path().join("sample.safetensors"), extra).unwrap()
}

/// How far magvlaq's tensors may be from the official loader's.
struct Tolerance {
    /// Max |difference| of the normalised images.
    image: f32,
    /// Max |difference| of a point's RGB, and the share of points that must agree exactly.
    rgb: f32,
    rgb_exact_share: f64,
}

/// PNG worlds (KITTI360-AG): the same pixels, so the same tensors to f32 rounding.
const EXACT: Tolerance = Tolerance { image: 1e-6, rgb: 1e-6, rgb_exact_share: 1.0 };
/// JPEG worlds (nuScenes-AG): PIL's libjpeg and the `image` crate's decoder differ by a level
/// or two of 255 here and there (chroma upsampling); measured on this fixture: images 0.018
/// (1/255 over ImageNet's std), colours 2/255 on 1 % of the points.
const JPEG: Tolerance = Tolerance { image: 3.0 / 255.0 / 0.224, rgb: 3.0 / 255.0, rgb_exact_share: 0.97 };

/// magvlaq's preprocess file against a fixture of tools/make_preprocess_fixtures.py: the same
/// query and tile, images within `tol`, the same points in the same order (grid exact,
/// coordinates to f32 rounding), colours within `tol`, normals equal to Open3D's rounding.
fn assert_matches_official(ours_bytes: &[u8], fixture: &str, tol: &Tolerance) {
    let ours = SafeTensors::deserialize(ours_bytes).unwrap();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(fixture);
    let theirs_bytes = std::fs::read(&path).unwrap();
    let theirs = SafeTensors::deserialize(&theirs_bytes).unwrap();
    let (_, m) = SafeTensors::read_metadata(&theirs_bytes).unwrap();
    let info: serde_json::Value =
        serde_json::from_str(m.metadata().as_ref().and_then(|m| m.get("official")).expect("fixture metadata")).unwrap();
    let m = meta(ours_bytes);
    let named = |ours: &serde_json::Value, key: &str| ours.as_str().unwrap().ends_with(info[key].as_str().unwrap());
    if info["dataset"] == "kitti360-ag" {
        assert!(named(&m["query"]["images"][0], "query"), "same query: {m}");
    } else {
        assert!(named(&m["query"]["lidar"], "lidar"), "same sample: {m}");
    }
    assert!(named(&m["nearest_tile"]["images"][0], "tile"), "same tile: {m}");

    for (key, limit) in [("ground.image", tol.image), ("aerial.satellite", tol.image), ("lidar.coord", 1e-6)] {
        let (shape, got) = f32s(&ours, key);
        let (want_shape, want) = f32s(&theirs, key);
        assert_eq!(shape, want_shape, "{key}");
        assert!(max_diff(&got, &want) <= limit, "{key}: {} > {limit}", max_diff(&got, &want));
    }
    assert_eq!(
        i32s(&ours, "lidar.grid_coord"),
        i32s(&theirs, "lidar.grid_coord"),
        "the same points, in the same order"
    );
    let (shape, got) = f32s(&ours, "lidar.feat");
    let (_, want) = f32s(&theirs, "lidar.feat");
    assert_eq!(shape[1], 9);
    let (mut coloured, mut exact) = (0, 0);
    for (g, w) in got.chunks(9).zip(want.chunks(9)) {
        assert!(max_diff(&g[..3], &w[..3]) < 1e-6, "xyz: {g:?} vs {w:?}");
        assert!(max_diff(&g[3..6], &w[3..6]) <= tol.rgb, "rgb: {g:?} vs {w:?}");
        exact += usize::from(max_diff(&g[3..6], &w[3..6]) < 1e-6);
        coloured += usize::from(w[3..6].iter().any(|&c| c > 0.0));
        let cos: f32 = g[6..].iter().zip(&w[6..]).map(|(a, b)| a * b).sum();
        assert!(cos > 0.9999, "normal {:?} vs Open3D's {:?}", &g[6..], &w[6..]);
    }
    let n = shape[0];
    assert!(exact as f64 >= tol.rgb_exact_share * n as f64, "{exact} of {n} colours agree exactly");
    assert!(coloured * 10 > n * 9, "the cameras colour most points ({coloured} of {n})");
}

/// The official KITTI360-AG loader on test query 3 of the tiny world of seed 2
/// (`load_qimage`, `load_dbimage` with CenterCrop(40) and Resize(28), `colorize_points` from
/// the fisheye pair, Open3D's normals oriented to the sensor, `kitti360_collate_fn_cache_q`'s
/// scale 0.2 / grid 0.01 / first-occurrence dedup, UtoniaFE's grid shift and 9 channels):
/// magvlaq writes the same tensors, images and points bit for bit.
#[test]
fn a_kitti_sample_equals_the_official_loaders_tensors() {
    let ours = preprocess_fresh_world(&SynthConfig::preset(Preset::Tiny, 2), "kitti360-ag", &KITTI_OFFICIAL);
    assert_matches_official(&ours, "official_kitti360_sample.safetensors", &EXACT);
}

/// The official nuScenes-AG loader on test sample 0 of the tiny world of seed 0
/// (`load_sensordata_from_sampletoken` with the six cameras `fl_f_fr_bl_b_br`, each resized
/// to 28 x 28 and joined, ImageNet statistics; `colorize_lidar_points_nuscenes`; the tile
/// resized uncropped; `nuscenes_collate_fn_cache_q`): magvlaq with `image.panels = 6` writes
/// the same tensors, up to the JPEG decoders.
#[test]
fn a_nuscenes_sample_equals_the_official_loaders_tensors() {
    let sets = ["--index", "0", "--set", "image.panels=6"];
    let ours =
        preprocess_fresh_world(&SynthConfig::preset_for(Preset::Tiny, Layout::NuscenesAg, 0), "nuscenes-ag", &sets);
    assert_matches_official(&ours, "official_nuscenes_sample.safetensors", &JPEG);
}

#[test]
fn a_nuscenes_sample_is_written_too() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("world");
    generate(&SynthConfig::preset_for(Preset::Tiny, Layout::NuscenesAg, 0), &world, &|_| {}).unwrap();
    let out = dir.path().join("n.safetensors");
    let bytes = preprocess("nuscenes-ag", &world, &out, &["--index", "0"]).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let m = meta(&bytes);
    assert_eq!(m["query"]["images"].as_array().unwrap().len(), 6, "six cameras");
    assert_eq!(f32s(&st, "ground.image").0, [1, 3, INPUT, INPUT]);
    assert_eq!(f32s(&st, "aerial.satellite").0, [1, 3, INPUT, INPUT]);
    assert_eq!(f32s(&st, "lidar.feat").0[1], 9);
    assert!(!i64s(&st, "tiles.negative").is_empty());

    // `image.panels = 6`, the official nuScenes-AG loader: each camera resized to
    // 28 x 28 on its own (PIL bilinear), joined to 28 x 168, ImageNet statistics.
    let out6 = dir.path().join("n6.safetensors");
    let bytes = preprocess("nuscenes-ag", &world, &out6, &["--index", "0", "--set", "image.panels=6"]).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let m = meta(&bytes);
    let cams: Vec<image::RgbImage> = m["query"]["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| image::open(p.as_str().unwrap()).unwrap().to_rgb8())
        .collect();
    let mut joined = image::RgbImage::new(6 * INPUT as u32, INPUT as u32);
    for (k, cam) in cams.iter().enumerate() {
        let small = resize_bilinear_pil(cam, INPUT, INPUT).unwrap();
        image::imageops::replace(&mut joined, &small, (k * INPUT) as i64, 0);
    }
    let want =
        normalise_with(&joined, magvlaq_model::preprocess::IMAGENET_MEAN, magvlaq_model::preprocess::IMAGENET_STD);
    let (shape, got) = f32s(&st, "ground.image");
    assert_eq!(shape, [1, 3, INPUT, 6 * INPUT], "six 28 x 28 cameras side by side");
    assert!(max_diff(&got, &want) < 1e-6, "per-camera resize: {}", max_diff(&got, &want));
    // The panorama squash (the default) is another image.
    let squashed = f32s(&SafeTensors::deserialize(&std::fs::read(&out).unwrap()).unwrap(), "ground.image").1;
    assert_ne!(squashed.len(), got.len());
    // A KITTI query has one camera: six panels are refused, nothing is written.
    let kitti = dir.path().join("kitti");
    generate(&SynthConfig::preset(Preset::Tiny, 2), &kitti, &|_| {}).unwrap();
    let bad = dir.path().join("bad6.safetensors");
    let e = preprocess("kitti360-ag", &kitti, &bad, &["--index", "0", "--set", "image.panels=6"]).unwrap_err();
    assert!(e.contains("image.panels = 6") && e.contains("kitti360-ag"), "{e}");
    assert!(!bad.exists());
}
