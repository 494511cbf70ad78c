//! `magvlaq preprocess` on both synthetic layouts: the written tensors are what the
//! official KITTI360-AG transforms make of the files (torchvision CenterCrop, PIL
//! bilinear Resize, ToTensor, Normalize with mean 0.5 / std 0.22, recomputed here from the
//! PNGs with the PIL-exact resize that `dinov2_preprocess.rs` checks against PIL), and the
//! positives and negatives follow the radii.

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

#[test]
fn a_kitti_sample_is_what_the_official_transforms_make_of_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("world");
    generate(&SynthConfig::preset(Preset::Tiny, 2), &world, &|_| {}).unwrap();
    let out = dir.path().join("s.safetensors");
    let crop = "40";
    let sets = [
        "--set",
        "image.normalization=\"MagVlaqLoader\"",
        "--set",
        "aerial.normalization=\"MagVlaqLoader\"",
        "--set",
        &format!("aerial.center_crop={crop}"),
        "--index",
        "3",
    ];
    let bytes = preprocess("kitti360-ag", &world, &out, &sets).unwrap();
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
