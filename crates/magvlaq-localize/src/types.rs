//! What a localisation takes and gives: a decoded ground query, the JSON answer, and the
//! errors, split into the caller's fault (bad input) and ours.

use magvlaq_data::imageio::RgbImage;
use magvlaq_data::points::decode_points;
use magvlaq_data::types::PointFormat;
use serde::{Deserialize, Serialize};

/// A ground query: one or more camera images (placed side by side, as the datasets
/// concatenate a fisheye pair) and an optional LiDAR scan. Either may be missing (a
/// failed sensor), not both.
#[derive(Debug, Clone, Default)]
pub struct QueryInput {
    pub images: Vec<RgbImage>,
    /// `[N][3]` sensor-frame points, metres.
    pub points: Option<Vec<[f32; 3]>>,
    /// Vehicle heading (rad, east = 0, counter-clockwise): needed with the scan by a model
    /// that reads north-up scans (`lidar.north_up`), ignored otherwise.
    pub heading: Option<f64>,
}

/// Default [`DecodeLimits::max_images`]: nuScenes' six cameras with room to spare.
pub const DEFAULT_MAX_IMAGES: usize = 8;
/// Default [`DecodeLimits::max_pixels`]: 16 megapixels in all (nuScenes' six 1600 x 900
/// views are 8.6, KITTI-360's fisheye pair 3.9).
pub const DEFAULT_MAX_PIXELS: u64 = 16_000_000;
/// Bytes per pixel an image decoder may allocate: the decoded buffer at its widest
/// (16-bit RGBA, 8) plus the RGB8 copy the model reads (3).
const DECODE_BYTES_PER_PIXEL: u64 = 11;

/// How many images, and how many pixels in all, one query may decode. The sizes are read
/// from the image headers before any pixel is decoded, so a small file that claims a huge
/// image is refused without allocating it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Images per query.
    pub max_images: usize,
    /// Pixels over all images of the query.
    pub max_pixels: u64,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self { max_images: DEFAULT_MAX_IMAGES, max_pixels: DEFAULT_MAX_PIXELS }
    }
}

impl DecodeLimits {
    /// No limit beyond the image decoder's own (for the user's own files on the command line).
    pub const NONE: Self = Self { max_images: usize::MAX, max_pixels: u64::MAX };

    /// Reads each image's width and height from its header (nothing is decoded) and refuses
    /// more than `max_images` images or more than `max_pixels` pixels in all, naming the
    /// image that crossed the limit. Returns the pixels in all.
    pub fn check(&self, images: &[(String, Vec<u8>)]) -> Result<u64, LocalizeError> {
        if images.len() > self.max_images {
            return Err(LocalizeError::bad(
                "query",
                format!("{} images; a query may carry at most {}", images.len(), self.max_images),
            ));
        }
        let mut total: u64 = 0;
        for (name, bytes) in images {
            let (w, h) = reader(name, bytes)?
                .into_dimensions()
                .map_err(|e| LocalizeError::bad(name, format!("not a readable PNG/JPEG image: {e}")))?;
            total = total.saturating_add(u64::from(w) * u64::from(h));
            if total > self.max_pixels {
                return Err(LocalizeError::bad(
                    name,
                    format!(
                        "{w} x {h} pixels brings the query to {total} pixels; a query may carry at most {} pixels in all",
                        self.max_pixels
                    ),
                ));
            }
        }
        Ok(total)
    }
}

/// An image reader over encoded bytes with its format guessed from the content.
fn reader<'a>(name: &str, bytes: &'a [u8]) -> Result<image::ImageReader<std::io::Cursor<&'a [u8]>>, LocalizeError> {
    image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| LocalizeError::bad(name, format!("cannot read the image: {e}")))
}

impl QueryInput {
    /// Decodes encoded images (PNG or JPEG bytes, `name` used in errors) and a point
    /// buffer of the given format, refusing images beyond `limits` before decoding them
    /// (the decoder's allocation is capped by the same budget).
    pub fn decode(
        images: &[(String, Vec<u8>)],
        points: Option<(&str, &[u8], PointFormat)>,
        limits: &DecodeLimits,
    ) -> Result<Self, LocalizeError> {
        let total = limits.check(images)?;
        let mut decoder_limits = image::Limits::default();
        if limits.max_pixels != u64::MAX {
            decoder_limits.max_alloc = Some(total.max(1).saturating_mul(DECODE_BYTES_PER_PIXEL));
        }
        let mut out = QueryInput::default();
        for (name, bytes) in images {
            let mut r = reader(name, bytes)?;
            r.limits(decoder_limits.clone());
            let img =
                r.decode().map_err(|e| LocalizeError::bad(name, format!("not a readable PNG/JPEG image: {e}")))?;
            out.images.push(img.to_rgb8());
        }
        if let Some((name, bytes, format)) = points {
            let cloud = decode_points(std::path::Path::new(name), bytes, format)
                .map_err(|e| LocalizeError::bad(name, e.to_string()))?;
            if cloud.is_empty() {
                return Err(LocalizeError::bad(name, "the scan has no points"));
            }
            out.points = Some(cloud.xyz);
        }
        out.check()?;
        Ok(out)
    }

    /// Refuses a query with neither sensor, or an empty image.
    pub fn check(&self) -> Result<(), LocalizeError> {
        if self.images.is_empty() && self.points.is_none() {
            return Err(LocalizeError::bad("query", "neither an image nor a LiDAR scan was given"));
        }
        if let Some(i) = self.images.iter().position(|im| im.width() == 0 || im.height() == 0) {
            return Err(LocalizeError::bad(&format!("image {i}"), "the image is empty"));
        }
        if self.points.as_ref().is_some_and(|p| p.is_empty()) {
            return Err(LocalizeError::bad("points", "the scan has no points"));
        }
        if let Some(h) = self.heading.filter(|h| !h.is_finite()) {
            return Err(LocalizeError::bad("heading", format!("{h} is not a finite angle in radians")));
        }
        Ok(())
    }
}

/// One retrieved tile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hit {
    /// 1-based rank.
    pub rank: usize,
    /// Row of the index.
    pub row: usize,
    pub id: String,
    pub east: f64,
    pub north: f64,
    /// UTM zone, e.g. "32N".
    pub zone: String,
    pub lat: f64,
    pub lon: f64,
    /// Squared L2 distance between the query's and the tile's descriptors.
    pub distance: f32,
}

/// Where the vehicle is estimated to be.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionEstimate {
    pub east: f64,
    pub north: f64,
    pub zone: String,
    pub lat: f64,
    pub lon: f64,
    /// Hits that voted (the top-1 and the hits within the consensus radius of it).
    pub support: usize,
    /// Weighted RMS distance of the voting tiles from the estimate, metres.
    pub spread_m: f64,
}

/// Milliseconds spent per stage.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timing {
    pub embed_ms: f64,
    pub search_ms: f64,
}

/// The answer to one query (`magvlaq localize --json`, `POST /localize`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localization {
    pub estimate: PositionEstimate,
    /// Best first.
    pub hits: Vec<Hit>,
    /// "exact" or "hnsw".
    pub search: String,
    /// Which sensors the query had.
    pub camera: bool,
    pub lidar: bool,
    pub timing: Timing,
}

/// Why a localisation failed.
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    /// The caller's input is unusable (HTTP 400).
    #[error("{what}: {reason}")]
    BadInput { what: String, reason: String },
    /// The model, the index or the search failed (HTTP 500).
    #[error("{0}")]
    Internal(String),
}

impl LocalizeError {
    pub fn bad(what: &str, reason: impl Into<String>) -> Self {
        Self::BadInput { what: what.to_string(), reason: reason.into() }
    }

    /// Whether the caller is at fault.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::BadInput { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An encoded PNG of `w` x `h` black grey pixels.
    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image::GrayImage::new(w, h).write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn limits_count_pixels_from_the_headers() {
        let images = vec![("a.png".to_string(), png(30, 20)), ("b.png".to_string(), png(7, 5))];
        assert_eq!(DecodeLimits::default().check(&images).unwrap(), 30 * 20 + 7 * 5);
        // One pixel short: the second image is named.
        let tight = DecodeLimits { max_images: 2, max_pixels: 30 * 20 + 7 * 5 - 1 };
        let e = tight.check(&images).unwrap_err().to_string();
        assert!(e.starts_with("b.png:") && e.contains("at most 634 pixels"), "{e}");
        let e = DecodeLimits { max_images: 1, ..tight }.check(&images).unwrap_err().to_string();
        assert!(e.contains("2 images; a query may carry at most 1"), "{e}");
        let e = DecodeLimits::default().check(&[("junk".to_string(), b"not an image".to_vec())]).unwrap_err();
        assert!(e.to_string().starts_with("junk:"), "{e}");
    }

    #[test]
    fn a_huge_image_is_refused_before_it_is_decoded() {
        // 36 megapixels in a small file (about 35 KB): the header alone refuses it.
        let big = png(6000, 6000);
        assert!(big.len() < 1 << 20, "{} bytes", big.len());
        let images = vec![("big.png".to_string(), big)];
        let e = QueryInput::decode(&images, None, &DecodeLimits::default()).unwrap_err().to_string();
        assert!(e.contains("36000000 pixels") && e.contains(&DEFAULT_MAX_PIXELS.to_string()), "{e}");
        // The command line's own files are not limited.
        let q = QueryInput::decode(&images[..0], Some(("s.bin", &[0u8; 16], PointFormat::Xyzi)), &DecodeLimits::NONE);
        assert_eq!(q.unwrap().points.map(|p| p.len()), Some(1));
        let small = vec![("s.png".to_string(), png(9, 4))];
        let q = QueryInput::decode(&small, None, &DecodeLimits::NONE).unwrap();
        assert_eq!((q.images[0].width(), q.images[0].height()), (9, 4));
    }
}
