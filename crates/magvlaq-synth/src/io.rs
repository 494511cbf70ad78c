//! Atomic file writes (magvlaq-io's writer, without syncs) and PNG / JPEG encoding.

use std::io::Write;
use std::path::Path;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use magvlaq_io::Durability;

use crate::error::SynthError;

/// Writes `bytes` to `path` atomically, without syncing to disk: a generated world is
/// regenerated from its seed, and the two syncs would cost ~1.2 ms per file, about 30 s of
/// the demo's 25,000-file world (magvlaq-io's [`Durability::Regenerable`]). The parent
/// directory must exist.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    magvlaq_io::write_atomic_with(path, Durability::Regenerable, &mut |w: &mut dyn Write| w.write_all(bytes))
        .map_err(|e| SynthError::io(e.path, e.source))
}

/// PNG bytes of an RGB8 image.
pub fn encode_png(rgb: &[u8], width: u32, height: u32, path_for_errors: &Path) -> Result<Vec<u8>, SynthError> {
    let mut out = Vec::with_capacity(rgb.len() / 2);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(rgb, width, height, ExtendedColorType::Rgb8)
        .map_err(|e| SynthError::Image { path: path_for_errors.to_path_buf(), source: e })?;
    Ok(out)
}

/// Writes an RGB8 image as PNG, atomically.
pub fn write_png(path: &Path, rgb: &[u8], width: u32, height: u32) -> Result<(), SynthError> {
    let bytes = encode_png(rgb, width, height, path)?;
    write_atomic(path, &bytes)
}

/// JPEG quality of the written camera images.
pub const JPEG_QUALITY: u8 = 90;

/// Writes an RGB8 image as baseline JPEG (deterministic encoder), atomically.
pub fn write_jpeg(path: &Path, rgb: &[u8], width: u32, height: u32) -> Result<(), SynthError> {
    let mut out = Vec::with_capacity(rgb.len() / 8);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
        .write_image(rgb, width, height, ExtendedColorType::Rgb8)
        .map_err(|e| SynthError::Image { path: path.to_path_buf(), source: e })?;
    write_atomic(path, &out)
}

/// Creates a directory and its parents.
pub fn mkdirs(path: &Path) -> Result<(), SynthError> {
    std::fs::create_dir_all(path).map_err(|e| SynthError::io(path, e))
}
