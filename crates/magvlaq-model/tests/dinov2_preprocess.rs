//! Preprocessing parity with PIL (`Image.resize(.., BILINEAR)`, what torchvision's
//! `Resize` runs on PIL input) and torchvision's `ToTensor` + `Normalize`; and the
//! preprocessing hash in the frozen-prefix cache.

mod common;

use common::{fixture, max_abs_diff, random_model, values};
use magvlaq_model::adapt::AdaptMode;
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::cache::PrefixCache;
use magvlaq_model::encoders::ImageEncoder;
use magvlaq_model::preprocess::{resize_bilinear_pil, Normalization, Preprocess};
use safetensors::{Dtype, SafeTensors};

/// An HWC u8 fixture tensor as an RgbImage.
fn rgb(st: &SafeTensors, key: &str) -> image::RgbImage {
    let view = st.tensor(key).expect("fixture key");
    assert_eq!(view.dtype(), Dtype::U8, "{key}");
    let [h, w, _]: [usize; 3] = view.shape().try_into().expect("HWC");
    image::RgbImage::from_raw(w as u32, h as u32, view.data().to_vec()).expect("buffer")
}

fn f32s(st: &SafeTensors, key: &str) -> Vec<f32> {
    let view = st.tensor(key).expect("fixture key");
    assert_eq!(view.dtype(), Dtype::F32, "{key}");
    view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

#[test]
fn resize_matches_pil_bit_for_bit() {
    let bytes = std::fs::read(fixture("preprocess.safetensors")).expect("fixture");
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let mut checked = 0;
    for (source, prefix) in [("image", "bilinear_"), ("noise", "noise_bilinear_")] {
        let img = rgb(&st, source);
        for name in st.names().into_iter().filter(|n| n.starts_with(prefix)) {
            let want = rgb(&st, name);
            let got = resize_bilinear_pil(&img, want.width() as usize, want.height() as usize).expect("resize");
            let diff = got.as_raw().iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
            assert_eq!(diff, 0, "{name}: {diff} bytes differ from PIL");
            checked += 1;
        }
    }
    assert_eq!(checked, 6);
}

#[test]
fn normalised_tensor_matches_torchvision() {
    let bytes = std::fs::read(fixture("preprocess.safetensors")).expect("fixture");
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let img = rgb(&st, "image");
    let device = Device::flex();
    for (norm, key) in [(Normalization::ImageNet, "imagenet_42x56"), (Normalization::MagVlaqLoader, "magvlaq_42x56")] {
        let pre = Preprocess { height: 42, width: 56, normalization: norm, center_crop: None, panels: 1 };
        let t = pre.batch(&[img.clone(), img.clone()], &device).expect("batch");
        assert_eq!(t.dims(), [2, 3, 42, 56]);
        let got = values(t);
        let want = f32s(&st, key);
        assert!(max_abs_diff(&got[..want.len()], &want) < 1e-6, "{key}");
        assert!(max_abs_diff(&got[want.len()..], &want) < 1e-6, "{key} second image");
    }
    let default = Preprocess::default().image(&img, &device).expect("default");
    assert_eq!(default.dims(), [1, 3, 224, 224]);
}

#[test]
fn cache_is_keyed_by_the_preprocessing_hash() {
    let device = Device::flex();
    let img = image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([(x * 6) as u8, (y * 8) as u8, 90]));
    let pre = Preprocess::square(28);
    let x = pre.image(&img, &device).expect("pre");
    let enc =
        ImageEncoder::new(random_model(3, &device), AdaptMode::LastK(1), Some(vec![2]), 0, &device).expect("encoder");
    let dir = tempfile::tempdir().expect("tmp");
    let mut cache = PrefixCache::on_disk_for(&pre, dir.path()).expect("cache");
    enc.tokens_cached(x.clone(), &mut cache).expect("fill");
    let mut same = PrefixCache::on_disk_for(&Preprocess::square(28), dir.path()).expect("cache");
    enc.tokens_cached(x.clone(), &mut same).expect("hit");
    assert_eq!(same.stats.hits, 1);
    // Same tensor, other declared preprocessing: a miss, not a stale hit.
    let other = pre.with_normalization(Normalization::MagVlaqLoader);
    let mut miss = PrefixCache::on_disk_for(&other, dir.path()).expect("cache");
    enc.tokens_cached(x, &mut miss).expect("miss");
    assert_eq!((miss.stats.hits, miss.stats.misses), (0, 1));
    assert!(PrefixCache::for_preprocess(&pre).is_empty());
}

/// `panels`: each camera of a joined image is cropped out and resized on its own, then
/// the parts are joined again (the official nuScenes-AG loader); the whole-image resize
/// mixes pixels across the seams.
#[test]
fn panels_resize_each_camera_on_its_own() {
    let a = image::RgbImage::from_fn(30, 20, |x, y| image::Rgb([(x * 8) as u8, (y * 12) as u8, 40]));
    let b = image::RgbImage::from_fn(30, 20, |x, y| image::Rgb([200, (x * 3 + y) as u8, (y * 9) as u8]));
    let joined = magvlaq_data::imageio::hconcat(&[a.clone(), b.clone()]);
    let pre = Preprocess::square(14).with_panels(2);
    assert_eq!((pre.width, pre.height, pre.panels), (28, 14, 2));
    let got = pre.resize(&joined).expect("resize");
    let want = magvlaq_data::imageio::hconcat(&[
        resize_bilinear_pil(&a, 14, 14).expect("a"),
        resize_bilinear_pil(&b, 14, 14).expect("b"),
    ]);
    assert_eq!(got, want);
    assert_ne!(got, resize_bilinear_pil(&joined, 28, 14).expect("whole"), "the seam must not blend");
    // A centre crop applies to each camera.
    let cropped = pre.with_center_crop(16).resize(&joined).expect("crop");
    let want = magvlaq_data::imageio::hconcat(&[
        resize_bilinear_pil(&magvlaq_model::preprocess::center_crop(&a, 16).unwrap(), 14, 14).unwrap(),
        resize_bilinear_pil(&magvlaq_model::preprocess::center_crop(&b, 16).unwrap(), 14, 14).unwrap(),
    ]);
    assert_eq!(cropped, want);
    // An image that does not split into equal panels is refused.
    let odd = image::RgbImage::new(31, 20);
    assert!(pre.resize(&odd).is_err());
    assert!(Preprocess::square(14).with_panels(0).validate().is_err());
    // The cache key knows the panels; one panel keeps the old key.
    let whole = Preprocess { height: 14, width: 28, ..Preprocess::square(14) };
    assert_ne!(pre.hash(), whole.hash());
    assert_eq!(Preprocess::square(14).with_panels(1).hash(), Preprocess::square(14).hash());
    // The batch has the joined width.
    let t = pre.batch(&[joined], &Device::flex()).expect("batch");
    assert_eq!(t.dims(), [1, 3, 14, 28]);
}
