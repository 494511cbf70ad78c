//! Run reports as PNGs: training curves ([`curves`]), retrieval strips ([`strips`]),
//! attention heatmaps ([`heatmaps`]) and LiDAR bird's-eye views ([`bev`]).
//!
//! Everything here takes plain data (images, `Vec<f32>`, sizes), never tensors, so a
//! command can draw what the model or the metrics file gave it. Figures are composed in an
//! [`RgbImage`], text is drawn on the same buffer through plotters, and the PNG is written
//! atomically.

pub mod bev;
pub mod curves;
pub mod heatmaps;
pub mod strips;

use std::path::Path;

use anyhow::{Context, Result};
use image::imageops::{self, FilterType};
use image::Rgb;
use magvlaq_data::imageio::RgbImage;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Figure background.
pub const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
/// A missing panel's fill.
pub const MISSING_FILL: Rgb<u8> = Rgb([150, 150, 150]);
/// Text colour on light backgrounds.
pub const TEXT: RGBColor = RGBColor(20, 20, 20);
/// Font family (plotters resolves it through fontconfig).
pub const FONT: &str = "sans-serif";
/// Label font size in pixels.
pub const LABEL_PX: u32 = 13;

/// Stops of matplotlib's viridis colour map (8 evenly spaced samples).
const VIRIDIS: [[u8; 3]; 8] = [
    [68, 1, 84],
    [70, 50, 127],
    [54, 92, 141],
    [39, 127, 143],
    [31, 162, 136],
    [74, 194, 110],
    [160, 219, 57],
    [254, 232, 37],
];

/// Stops of a blue -> cyan -> green -> yellow -> red ramp (height colouring).
const RAINBOW: [[u8; 3]; 5] = [[40, 90, 255], [0, 220, 230], [60, 230, 60], [250, 230, 30], [255, 50, 30]];

fn ramp(stops: &[[u8; 3]], t: f32) -> Rgb<u8> {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let x = t * (stops.len() - 1) as f32;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f32;
    let (a, b) = (stops[i], stops[i + 1]);
    Rgb(std::array::from_fn(|c| (a[c] as f32 + (b[c] as f32 - a[c] as f32) * f).round() as u8))
}

/// Viridis at `t` in [0, 1] (clamped; NaN maps to 0).
pub fn viridis(t: f32) -> Rgb<u8> {
    ramp(&VIRIDIS, t)
}

/// A blue (0) to red (1) rainbow at `t` in [0, 1] (clamped; NaN maps to 0).
pub fn rainbow(t: f32) -> Rgb<u8> {
    ramp(&RAINBOW, t)
}

/// Values rescaled to [0, 1] by their finite minimum and maximum (all 0.5 when they are
/// all equal, NaN stays NaN).
pub fn normalise(values: &[f32]) -> Vec<f32> {
    let finite = values.iter().copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let span = hi - lo;
    let flat = span.is_nan() || span <= 0.0;
    values
        .iter()
        .map(|&v| match (flat, v.is_finite()) {
            (_, false) => v,
            (true, true) => 0.5,
            (false, true) => (v - lo) / span,
        })
        .collect()
}

/// Linear blend of two colours, `t` = weight of `b`.
pub fn blend(a: Rgb<u8>, b: Rgb<u8>, t: f32) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0);
    Rgb(std::array::from_fn(|c| (a.0[c] as f32 * (1.0 - t) + b.0[c] as f32 * t).round() as u8))
}

/// `img` scaled (aspect kept, triangle filter) to fit a `max_w` x `h` box: height `h`
/// unless that would be wider than `max_w`.
pub fn fit(img: &RgbImage, max_w: u32, h: u32) -> RgbImage {
    let (w0, h0) = (img.width().max(1), img.height().max(1));
    let mut nh = h.max(1);
    let mut nw = ((w0 as f64 * nh as f64 / h0 as f64).round() as u32).max(1);
    if nw > max_w {
        nw = max_w.max(1);
        nh = ((h0 as f64 * nw as f64 / w0 as f64).round() as u32).clamp(1, h.max(1));
    }
    imageops::resize(img, nw, nh, FilterType::Triangle)
}

/// A filled `w` x `h` image.
pub fn filled(w: u32, h: u32, colour: Rgb<u8>) -> RgbImage {
    RgbImage::from_pixel(w.max(1), h.max(1), colour)
}

/// Draws a `thickness`-pixel frame just inside the rectangle `(x, y, w, h)` of `img`.
pub fn frame(img: &mut RgbImage, (x, y, w, h): (u32, u32, u32, u32), thickness: u32, colour: Rgb<u8>) {
    for py in y..(y + h).min(img.height()) {
        for px in x..(x + w).min(img.width()) {
            let (dx, dy) = (px - x, py - y);
            if dx < thickness || dy < thickness || dx + thickness >= w || dy + thickness >= h {
                img.put_pixel(px, py, colour);
            }
        }
    }
}

/// One text label placed at a pixel position: the top-left corner of the text, or its
/// centre when `centred`.
#[derive(Debug, Clone)]
pub struct Label {
    pub text: String,
    pub x: i32,
    pub y: i32,
    pub size: u32,
    pub colour: RGBColor,
    pub centred: bool,
}

impl Label {
    /// A label of the default size and colour, top-left at `(x, y)`.
    pub fn new(text: impl Into<String>, x: u32, y: u32) -> Self {
        Self { text: text.into(), x: x as i32, y: y as i32, size: LABEL_PX, colour: TEXT, centred: false }
    }

    /// A label of the default size and colour centred on `(x, y)`.
    pub fn centred(text: impl Into<String>, x: u32, y: u32) -> Self {
        Self { centred: true, ..Self::new(text, x, y) }
    }

    /// The same label with another size and colour.
    pub fn styled(mut self, size: u32, colour: RGBColor) -> Self {
        self.size = size;
        self.colour = colour;
        self
    }
}

/// Draws `labels` on `img` (plotters text over the existing pixels).
pub fn draw_labels(img: &mut RgbImage, labels: &[Label]) -> Result<()> {
    if labels.is_empty() {
        return Ok(());
    }
    let (w, h) = img.dimensions();
    let buf: &mut [u8] = img;
    let root = BitMapBackend::with_buffer(buf, (w, h)).into_drawing_area();
    for l in labels {
        let mut style = TextStyle::from((FONT, l.size).into_font()).color(&l.colour);
        if l.centred {
            style = style.pos(Pos::new(HPos::Center, VPos::Center));
        }
        root.draw_text(&l.text, &style, (l.x, l.y)).with_context(|| format!("drawing the label {:?}", l.text))?;
    }
    root.present().context("drawing labels")?;
    Ok(())
}

/// Copies `src` into `dst` with its top-left corner at `(x, y)` (clipped).
pub fn paste(dst: &mut RgbImage, src: &RgbImage, x: u32, y: u32) {
    imageops::replace(dst, src, i64::from(x), i64::from(y));
}

/// Writes `img` as a PNG, atomically.
pub fn save_png(img: RgbImage, out: &Path) -> Result<()> {
    let (w, h) = img.dimensions();
    crate::plots::write_png(out, w, h, img.into_raw()).with_context(|| format!("writing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_maps_and_normalisation() {
        assert_eq!(viridis(0.0), Rgb(VIRIDIS[0]));
        assert_eq!(viridis(1.0), Rgb(VIRIDIS[7]));
        assert_eq!(viridis(f32::NAN), Rgb(VIRIDIS[0]));
        assert_eq!(rainbow(2.0), Rgb(RAINBOW[4]));
        assert_eq!(normalise(&[1.0, 3.0, 2.0]), vec![0.0, 1.0, 0.5]);
        assert_eq!(normalise(&[4.0, 4.0]), vec![0.5, 0.5]);
        assert_eq!(blend(Rgb([0, 0, 0]), Rgb([200, 100, 50]), 0.5), Rgb([100, 50, 25]));
    }

    #[test]
    fn fit_keeps_the_aspect_and_the_box() {
        let img = RgbImage::new(400, 100);
        assert_eq!(fit(&img, 1000, 50).dimensions(), (200, 50));
        assert_eq!(fit(&img, 100, 50).dimensions(), (100, 25));
    }

    #[test]
    fn frames_and_labels_draw_on_the_buffer() {
        let mut img = filled(40, 30, BACKGROUND);
        frame(&mut img, (5, 5, 20, 10), 2, Rgb([255, 0, 0]));
        assert_eq!(img.get_pixel(5, 5).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(24, 14).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(10, 10).0, [255, 255, 255], "inside stays");
        let mut txt = filled(60, 20, BACKGROUND);
        draw_labels(&mut txt, &[Label::new("42 m", 2, 2)]).unwrap();
        assert!(txt.pixels().any(|p| p.0[0] < 128), "text drew dark pixels");
    }
}
