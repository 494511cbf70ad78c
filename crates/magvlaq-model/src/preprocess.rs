//! Image preprocessing for the DINOv2 encoder: resize, scale to [0, 1], normalise.
//!
//! The resize reproduces torchvision's `Resize((h, w))` on a PIL image bit for bit.
//! torchvision's default interpolation is `InterpolationMode.BILINEAR`, and for PIL input
//! it calls `PIL.Image.resize(size, Image.BILINEAR)`, which always antialiases (the
//! `antialias` argument only concerns tensor input; PIL's filter support widens with the
//! downscale factor). PIL resamples 8-bit images in two separable passes, horizontal first,
//! with coefficients rounded to 22-bit fixed point and each pass rounded back to `u8`; this
//! module follows the same arithmetic, so its output equals PIL's exactly (tested against
//! PIL-made fixtures).
//!
//! Then `ToTensor` (`u8 / 255` in f32) and `Normalize(mean, std)` (`(x - mean) / std` in
//! f32). The default normalisation is ImageNet's mean/std (as the paper and the issue
//! state). Note: the MAG-VLAQ data loader itself uses `TVT.Resize((s, s))` followed by
//! `Normalize(mean = 0.5, std = 0.22)` on every channel; [`Normalization::MagVlaqLoader`]
//! selects that.

use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{ModelError, Result};

/// The default square input side (DINOv2 at 16 x 16 patches).
pub const DEFAULT_SIZE: usize = 224;
/// ImageNet channel means (RGB).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Channel mean of the MAG-VLAQ data loader.
pub const MAGVLAQ_LOADER_MEAN: [f32; 3] = [0.5, 0.5, 0.5];
/// Channel standard deviation of the MAG-VLAQ data loader.
pub const MAGVLAQ_LOADER_STD: [f32; 3] = [0.22, 0.22, 0.22];
/// Colour channels.
const CHANNELS: usize = 3;
/// Largest 8-bit value (torchvision `ToTensor` divides by it).
const U8_MAX: f32 = 255.0;
/// Fractional bits of PIL's fixed-point resampling coefficients (32 - 8 - 2).
const PRECISION_BITS: u32 = 22;
/// Support radius of PIL's bilinear (triangle) filter.
const BILINEAR_SUPPORT: f64 = 1.0;
/// Version tag of the preprocessing algorithm, part of [`Preprocess::hash`].
const HASH_VERSION: &str = "magvlaq-preprocess-v1|pil-bilinear-aa";

/// Channel normalisation applied after scaling to [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub enum Normalization {
    /// ImageNet mean/std ([`IMAGENET_MEAN`], [`IMAGENET_STD`]): paper and issue default.
    #[default]
    ImageNet,
    /// The MAG-VLAQ loader's mean 0.5 / std 0.22 on every channel.
    MagVlaqLoader,
    /// Explicit per-channel mean and std (RGB).
    Custom {
        /// Channel means.
        mean: [f32; 3],
        /// Channel standard deviations (all > 0).
        std: [f32; 3],
    },
}

impl Normalization {
    /// (mean, std) per RGB channel.
    pub fn mean_std(&self) -> ([f32; 3], [f32; 3]) {
        match *self {
            Self::ImageNet => (IMAGENET_MEAN, IMAGENET_STD),
            Self::MagVlaqLoader => (MAGVLAQ_LOADER_MEAN, MAGVLAQ_LOADER_STD),
            Self::Custom { mean, std } => (mean, std),
        }
    }
}

/// Crop + resize + normalise settings. `Default` is 224 x 224 with ImageNet mean/std and
/// no crop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    /// Output height in pixels (DINOv2 needs a multiple of 14).
    pub height: usize,
    /// Output width in pixels (DINOv2 needs a multiple of 14).
    pub width: usize,
    /// Channel normalisation.
    pub normalization: Normalization,
    /// torchvision's `CenterCrop(c)` before the resize (None: the whole image). The
    /// official KITTI360-AG loader crops its 320 px tiles to 256.
    #[serde(default)]
    pub center_crop: Option<usize>,
    /// Equal-width camera images side by side in the input (nuScenes-AG's six): each is
    /// resized on its own to `width / panels` x `height` and the results are joined, as the
    /// official nuScenes-AG loader resizes each camera to 224 x 224 and joins them to
    /// 224 x 1344. 1 (the default): the whole image is resized at once.
    #[serde(default = "one_panel")]
    pub panels: usize,
}

fn one_panel() -> usize {
    1
}

impl Default for Preprocess {
    fn default() -> Self {
        Self::square(DEFAULT_SIZE)
    }
}

impl Preprocess {
    /// `size x size` with ImageNet normalisation.
    pub fn square(size: usize) -> Self {
        Self { height: size, width: size, normalization: Normalization::ImageNet, center_crop: None, panels: 1 }
    }

    /// The same settings for `panels` camera images side by side, each resized to
    /// `width x height`: the output is `height x (width * panels)`.
    pub fn with_panels(mut self, panels: usize) -> Self {
        self.width *= panels;
        self.panels = panels;
        self
    }

    /// The same settings with a centre crop of `side` pixels before the resize (0: none).
    pub fn with_center_crop(mut self, side: usize) -> Self {
        self.center_crop = (side > 0).then_some(side);
        self
    }

    /// The same settings with another normalisation.
    pub fn with_normalization(mut self, normalization: Normalization) -> Self {
        self.normalization = normalization;
        self
    }

    /// Errors on an empty output size, a panel count that does not divide the width, or a
    /// non-positive / non-finite std or mean.
    pub fn validate(&self) -> Result<()> {
        if self.height == 0 || self.width == 0 {
            return Err(ModelError::Config(format!("preprocess size {}x{} must be > 0", self.height, self.width)));
        }
        if self.panels == 0 || !self.width.is_multiple_of(self.panels) {
            return Err(ModelError::Config(format!(
                "preprocess width {} must split into {} equal panels",
                self.width, self.panels
            )));
        }
        let (mean, std) = self.normalization.mean_std();
        if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) || mean.iter().any(|m| !m.is_finite()) {
            return Err(ModelError::Config(format!("normalisation mean {mean:?} / std {std:?} is invalid")));
        }
        Ok(())
    }

    /// A digest of the settings (hex sha256), stable across runs and platforms: the key
    /// of the frozen-prefix cache (see [`crate::cache::PrefixCache::for_preprocess`]).
    pub fn hash(&self) -> String {
        let (mean, std) = self.normalization.mean_std();
        let bits = |v: [f32; 3]| v.map(|x| format!("{:08x}", x.to_bits())).join(",");
        let mut text = format!("{HASH_VERSION}|{}x{}|mean={}|std={}", self.height, self.width, bits(mean), bits(std));
        // Only a crop adds to the text, so the hashes (cache keys) without one stay.
        if let Some(c) = self.center_crop {
            text.push_str(&format!("|center_crop={c}"));
        }
        if self.panels > 1 {
            text.push_str(&format!("|panels={}", self.panels));
        }
        Sha256::digest(text.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Centre-crops (when set) and resizes to `height x width` exactly as torchvision's
    /// `CenterCrop` and PIL's bilinear `Image.resize` do. With several panels the image is
    /// cut into that many equal-width parts, each cropped and resized to its share of the
    /// width on its own, and the parts joined again in order.
    pub fn resize(&self, image: &RgbImage) -> Result<RgbImage> {
        self.validate()?;
        let one = |image: &RgbImage, width: usize| match self.center_crop {
            Some(side) => resize_bilinear_pil(&center_crop(image, side)?, width, self.height),
            None => resize_bilinear_pil(image, width, self.height),
        };
        if self.panels == 1 {
            return one(image, self.width);
        }
        let (w, h) = (image.width() as usize, image.height() as usize);
        if !w.is_multiple_of(self.panels) {
            return Err(ModelError::shape(
                format!("{} camera images of equal width side by side", self.panels),
                format!("an image {w} px wide"),
            ));
        }
        let part = w / self.panels;
        let parts = (0..self.panels)
            .map(|k| {
                let panel = image::imageops::crop_imm(image, (k * part) as u32, 0, part as u32, h as u32).to_image();
                one(&panel, self.width / self.panels)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(magvlaq_data::imageio::hconcat(&parts))
    }

    /// One image -> [1, 3, height, width], resized and normalised.
    pub fn image(&self, image: &RgbImage, device: &Device) -> Result<Tensor<4>> {
        self.batch(std::slice::from_ref(image), device)
    }

    /// Images -> [B, 3, height, width], each resized and normalised (B = images.len() > 0).
    pub fn batch(&self, images: &[RgbImage], device: &Device) -> Result<Tensor<4>> {
        if images.is_empty() {
            return Err(ModelError::Input("preprocess needs at least one image".into()));
        }
        let plane = self.height * self.width;
        // Resized in parallel (bilinear resampling of camera panoramas is per image).
        let planes =
            images.par_iter().map(|image| Ok(self.normalize(&self.resize(image)?))).collect::<Result<Vec<_>>>()?;
        let mut data = Vec::with_capacity(images.len() * CHANNELS * plane);
        for p in planes {
            data.extend(p);
        }
        Ok(Tensor::from_data(TensorData::new(data, [images.len(), CHANNELS, self.height, self.width]), device))
    }

    /// `ToTensor` + `Normalize` of an already resized image: CHW row-major f32 values,
    /// `(v / 255 - mean) / std` in f32 as torchvision computes it.
    pub fn normalize(&self, image: &RgbImage) -> Vec<f32> {
        let (mean, std) = self.normalization.mean_std();
        let raw = image.as_raw();
        let plane = raw.len() / CHANNELS;
        let mut out = Vec::with_capacity(raw.len());
        for c in 0..CHANNELS {
            out.extend((0..plane).map(|p| (raw[p * CHANNELS + c] as f32 / U8_MAX - mean[c]) / std[c]));
        }
        out
    }
}

/// torchvision's `CenterCrop(side)` of a PIL image no smaller than `side`: the box at
/// `round((w - side) / 2)`, `round((h - side) / 2)` (Python rounds halves to even).
pub fn center_crop(image: &RgbImage, side: usize) -> Result<RgbImage> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    if side == 0 || side > w || side > h {
        return Err(ModelError::shape(format!("an image of at least {side} x {side} pixels"), format!("{w} x {h}")));
    }
    let offset = |extra: usize| ((extra as f64) / 2.0).round_ties_even() as u32;
    let (left, top) = (offset(w - side), offset(h - side));
    Ok(image::imageops::crop_imm(image, left, top, side as u32, side as u32).to_image())
}

/// One output pixel's source window and its fixed-point weights.
struct Taps {
    /// (first source index, weights) per output index.
    windows: Vec<(usize, Vec<i32>)>,
}

/// PIL's `precompute_coeffs` + `normalize_coeffs_8bpc` for the bilinear filter over the
/// whole input (no box).
fn taps(in_size: usize, out_size: usize) -> Taps {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = BILINEAR_SUPPORT * filter_scale;
    let inv = 1.0 / filter_scale;
    let one = f64::from(1u32 << PRECISION_BITS);
    let windows = (0..out_size)
        .map(|o| {
            let center = (o as f64 + 0.5) * scale;
            // C's (int) truncation, then clamping, as PIL does.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(in_size as i64).max(lo as i64) as usize;
            let w: Vec<f64> = (lo..hi)
                .map(|x| {
                    let t = ((x as f64 - center + 0.5) * inv).abs();
                    if t < 1.0 {
                        1.0 - t
                    } else {
                        0.0
                    }
                })
                .collect();
            let total: f64 = w.iter().sum();
            let fixed = w
                .iter()
                .map(|&k| {
                    let k = if total != 0.0 { k / total } else { k };
                    if k < 0.0 {
                        (-0.5 + k * one) as i32
                    } else {
                        (0.5 + k * one) as i32
                    }
                })
                .collect();
            (lo, fixed)
        })
        .collect();
    Taps { windows }
}

/// Rounds a fixed-point accumulator back to `u8` (PIL's `clip8`).
fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, i64::from(u8::MAX)) as u8
}

/// Rounding bias added before the shift.
const HALF: i64 = 1 << (PRECISION_BITS - 1);

/// Resizes an RGB image to `width x height` as PIL's `Image.resize(.., BILINEAR)`:
/// antialiased triangle filter, horizontal pass then vertical, 8-bit fixed point.
pub fn resize_bilinear_pil(image: &RgbImage, width: usize, height: usize) -> Result<RgbImage> {
    let (in_w, in_h) = (image.width() as usize, image.height() as usize);
    if width == 0 || height == 0 || in_w == 0 || in_h == 0 {
        return Err(ModelError::shape(
            format!("non-empty {width}x{height}"),
            format!("{in_w}x{in_h} -> {width}x{height}"),
        ));
    }
    let out_w = u32::try_from(width).map_err(|_| ModelError::Input(format!("width {width} too large")))?;
    let out_h = u32::try_from(height).map_err(|_| ModelError::Input(format!("height {height} too large")))?;
    let src = image.as_raw();
    // Horizontal pass (only when the width changes), over all rows.
    let (row_data, row_w) = if width != in_w {
        let t = taps(in_w, width);
        let mut out = vec![0u8; in_h * width * CHANNELS];
        for y in 0..in_h {
            let row = &src[y * in_w * CHANNELS..(y + 1) * in_w * CHANNELS];
            for (x, (lo, w)) in t.windows.iter().enumerate() {
                for c in 0..CHANNELS {
                    let acc = w
                        .iter()
                        .enumerate()
                        .fold(HALF, |a, (i, &k)| a + i64::from(row[(lo + i) * CHANNELS + c]) * i64::from(k));
                    out[(y * width + x) * CHANNELS + c] = clip8(acc);
                }
            }
        }
        (out, width)
    } else {
        (src.clone(), in_w)
    };
    // Vertical pass (only when the height changes).
    let data = if height != in_h {
        let t = taps(in_h, height);
        let stride = row_w * CHANNELS;
        let mut out = vec![0u8; height * stride];
        for (y, (lo, w)) in t.windows.iter().enumerate() {
            for i in 0..stride {
                let acc = w
                    .iter()
                    .enumerate()
                    .fold(HALF, |a, (j, &k)| a + i64::from(row_data[(lo + j) * stride + i]) * i64::from(k));
                out[y * stride + i] = clip8(acc);
            }
        }
        out
    } else {
        row_data
    };
    RgbImage::from_raw(out_w, out_h, data).ok_or_else(|| ModelError::shape([height, width, CHANNELS], "buffer size"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_is_stable_and_tracks_settings() {
        let a = Preprocess::default();
        assert_eq!(a.hash(), Preprocess::square(DEFAULT_SIZE).hash());
        assert_eq!(a.hash().len(), 64);
        assert_ne!(a.hash(), Preprocess::square(DEFAULT_SIZE + 14).hash());
        assert_ne!(a.hash(), a.with_normalization(Normalization::MagVlaqLoader).hash());
        let same = Normalization::Custom { mean: IMAGENET_MEAN, std: IMAGENET_STD };
        assert_eq!(a.hash(), a.with_normalization(same).hash());
    }

    #[test]
    fn invalid_settings_are_errors() {
        assert!(Preprocess::square(0).validate().is_err());
        let bad = Normalization::Custom { mean: [0.0; 3], std: [1.0, 0.0, 1.0] };
        assert!(Preprocess::default().with_normalization(bad).validate().is_err());
        assert!(Preprocess::default().batch(&[], &Device::flex()).is_err());
    }

    #[test]
    fn same_size_is_identity_and_constant_stays_constant() {
        let img = RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 50, 7]));
        assert_eq!(resize_bilinear_pil(&img, 5, 4).ok(), Some(img));
        let flat = RgbImage::from_pixel(9, 7, image::Rgb([200, 13, 255]));
        let out = resize_bilinear_pil(&flat, 4, 11).expect("resize");
        assert!(out.pixels().all(|p| p.0 == [200, 13, 255]));
    }

    #[test]
    fn center_crop_takes_torchvisions_box_and_enters_the_hash() {
        // A 7 x 5 image whose pixel (x, y) is (x, y, 0): CenterCrop(4) starts at
        // round(1.5) = 2 and round(0.5) = 0 (Python rounds halves to even).
        let img = RgbImage::from_fn(7, 5, |x, y| image::Rgb([x as u8, y as u8, 0]));
        let c = center_crop(&img, 4).unwrap();
        assert_eq!((c.width(), c.height()), (4, 4));
        assert_eq!(c.get_pixel(0, 0).0, [2, 0, 0]);
        assert_eq!(c.get_pixel(3, 3).0, [5, 3, 0]);
        // 320 -> 256: the box at 32, 32.
        let tile = RgbImage::from_fn(320, 320, |x, y| image::Rgb([(x % 251) as u8, (y % 251) as u8, 7]));
        let t = center_crop(&tile, 256).unwrap();
        assert_eq!(t.get_pixel(0, 0).0, [32, 32, 7]);
        assert!(center_crop(&img, 6).is_err(), "larger than the image");
        assert!(center_crop(&img, 0).is_err());
        // The crop happens before the resize, and only a crop changes the hash.
        let plain = Preprocess::square(14);
        let cropped = plain.with_center_crop(256);
        assert_eq!(plain.with_center_crop(0), plain);
        assert_ne!(plain.hash(), cropped.hash());
        assert_eq!(plain.hash(), Preprocess::square(14).hash());
        let direct = resize_bilinear_pil(&t, 14, 14).unwrap();
        assert_eq!(cropped.resize(&tile).unwrap(), direct);
        assert!(cropped.resize(&img).is_err(), "an image smaller than the crop is an error");
    }
}
