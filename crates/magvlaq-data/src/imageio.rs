//! Image files: decoding with errors that name the file.

use std::path::Path;

pub use image::RgbImage;

use crate::error::{DataError, Result};

/// Reads an image file as RGB8.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    if !path.is_file() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), hint: "image listed by the dataset".into() });
    }
    let reader = image::ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?;
    let img = reader.decode().map_err(|e| DataError::BadImage { path: path.to_path_buf(), reason: e.to_string() })?;
    Ok(img.to_rgb8())
}

/// Concatenates images along the width (nuScenes' six views), padding shorter ones with
/// black at the bottom.
pub fn hconcat(images: &[RgbImage]) -> RgbImage {
    let w: u32 = images.iter().map(|i| i.width()).sum();
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbImage::new(w, h);
    let mut x0 = 0;
    for img in images {
        for (x, y, p) in img.enumerate_pixels() {
            out.put_pixel(x0 + x, y, *p);
        }
        x0 += img.width();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unreadable_and_missing_images_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("broken.png");
        std::fs::write(&p, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let e = read_rgb(&p).unwrap_err().to_string();
        assert!(e.contains("unreadable image") && e.contains("broken.png"), "{e}");
        let e = read_rgb(&dir.path().join("gone.png")).unwrap_err().to_string();
        assert!(e.contains("missing file") && e.contains("gone.png"), "{e}");
    }

    #[test]
    fn decodes_and_concatenates() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        let mut img = RgbImage::new(3, 2);
        img.put_pixel(2, 1, image::Rgb([10, 20, 30]));
        img.save(&p).unwrap();
        let back = read_rgb(&p).unwrap();
        assert_eq!(back, img);
        let cat = hconcat(&[back.clone(), RgbImage::new(2, 4)]);
        assert_eq!((cat.width(), cat.height()), (5, 4));
        assert_eq!(cat.get_pixel(2, 1).0, [10, 20, 30]);
    }
}
