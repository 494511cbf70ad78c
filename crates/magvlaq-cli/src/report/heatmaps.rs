//! Attention heatmaps: where the VLAQ aggregator looked, in three panels of
//! [`HEAT_H`] pixels: the ground image with its patch importances upsampled (bilinear) and
//! blended over it as viridis, the LiDAR bird's-eye view with each token a disc coloured by
//! its importance, and the aerial tile with its importance overlay; a colour bar at the
//! right.
//!
//! Importance is `sum_s alpha[n, s]` per token (see `magvlaq_model::explain`). Every panel
//! is min-max normalised on its own; the captions give the image and LiDAR shares of the
//! ground side's total weight, which the softmax over both sensors' tokens makes
//! comparable.

use std::path::Path;

use anyhow::{ensure, Result};
use magvlaq_data::imageio::RgbImage;
use plotters::style::RGBColor;

use super::bev::render_bev_weights;
use super::strips::missing_panel;
use super::{blend, filled, fit, normalise, paste, save_png, viridis, Label, BACKGROUND, LABEL_PX};

/// Height of the panels in pixels (the BEV and tile panels are square).
pub const HEAT_H: u32 = 256;
/// The widest the ground image panel gets.
pub const MAX_IMAGE_W: u32 = 3 * HEAT_H;
/// Weight of the colour map over the image.
pub const OVERLAY_ALPHA: f32 = 0.5;
const GAP: u32 = 10;
const MARGIN: u32 = 10;
const CAPTION_H: u32 = 22;
/// Colour bar: width and the space its labels take.
const BAR_W: u32 = 14;
const BAR_LABEL_W: u32 = 40;

/// Ground-side importances as plain data (mirrors `magvlaq_model::explain::GroundAttention`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GroundHeat {
    /// Patch importances, row-major over `grid`, `[gh * gw]` (None without a camera).
    pub image: Option<Vec<f32>>,
    /// The patch grid `(gh, gw)`.
    pub grid: (usize, usize),
    /// LiDAR token positions (metres, sensor frame) and their importances, `[N]` each.
    pub lidar: Option<(Vec<[f32; 3]>, Vec<f32>)>,
}

/// Bilinear upsampling of a row-major grid (pixel centres, edges clamped, as
/// `align_corners = false`).
/// values: [gh * gw] -> [h * w], row-major
pub fn upsample_bilinear(values: &[f32], (gh, gw): (usize, usize), (w, h): (u32, u32)) -> Result<Vec<f32>> {
    ensure!(gh > 0 && gw > 0, "an empty {gh} x {gw} importance grid");
    ensure!(values.len() == gh * gw, "{} importances for a {gh} x {gw} grid", values.len());
    let coords = |n_out: u32, n_in: usize| -> Vec<(usize, usize, f32)> {
        (0..n_out)
            .map(|i| {
                let u = ((i as f32 + 0.5) * n_in as f32 / n_out as f32 - 0.5).clamp(0.0, (n_in - 1) as f32);
                let lo = u.floor() as usize;
                (lo, (lo + 1).min(n_in - 1), u - lo as f32)
            })
            .collect()
    };
    let (xs, ys) = (coords(w, gw), coords(h, gh));
    let mut out = Vec::with_capacity((w * h) as usize);
    for &(y0, y1, fy) in &ys {
        for &(x0, x1, fx) in &xs {
            let top = values[y0 * gw + x0] * (1.0 - fx) + values[y0 * gw + x1] * fx;
            let bottom = values[y1 * gw + x0] * (1.0 - fx) + values[y1 * gw + x1] * fx;
            out.push(top * (1.0 - fy) + bottom * fy);
        }
    }
    Ok(out)
}

/// `img` with `importance` (a grid over the whole image) upsampled, min-max normalised and
/// blended over it as viridis.
/// importance: [gh * gw] -> an image of `img`'s size
pub fn overlay(img: &RgbImage, importance: &[f32], grid: (usize, usize)) -> Result<RgbImage> {
    let (w, h) = img.dimensions();
    // Normalise on the grid (the bilinear values lie between its extremes).
    let up = upsample_bilinear(&normalise(importance), grid, (w, h))?;
    let mut out = img.clone();
    for (p, t) in out.pixels_mut().zip(up) {
        *p = blend(*p, viridis(t), OVERLAY_ALPHA);
    }
    Ok(out)
}

/// Panel positions of the figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Layout {
    image_w: u32,
}

impl Layout {
    fn image_x(&self) -> u32 {
        MARGIN
    }
    fn bev_x(&self) -> u32 {
        MARGIN + self.image_w + GAP
    }
    fn tile_x(&self) -> u32 {
        self.bev_x() + HEAT_H + GAP
    }
    fn bar_x(&self) -> u32 {
        self.tile_x() + HEAT_H + GAP
    }
    fn width(&self) -> u32 {
        self.bar_x() + BAR_W + BAR_LABEL_W + MARGIN
    }
    fn height(&self) -> u32 {
        MARGIN + HEAT_H + CAPTION_H + MARGIN
    }
}

fn percent(part: f32, total: f32) -> String {
    if total > 0.0 {
        format!("{:.0}%", 100.0 * part / total)
    } else {
        "-".into()
    }
}

/// Renders the three heatmap panels (see the module docs).
/// ground.image: [gh * gw]; lidar_xyz: the scan [M][3] (context under the tokens);
/// tile_att: [tile_grid.0 * tile_grid.1], row-major
pub fn render_heatmaps(
    query_image: Option<&RgbImage>,
    ground: &GroundHeat,
    lidar_xyz: Option<&[[f32; 3]]>,
    tile: &RgbImage,
    tile_att: &[f32],
    tile_grid: (usize, usize),
) -> Result<RgbImage> {
    if let Some((pos, w)) = &ground.lidar {
        ensure!(pos.len() == w.len(), "{} LiDAR token positions for {} importances", pos.len(), w.len());
    }
    let image = query_image.map(|q| fit(q, MAX_IMAGE_W, HEAT_H));
    let lay = Layout { image_w: image.as_ref().map_or(HEAT_H, |i| i.width()) };
    let mut img = filled(lay.width(), lay.height(), BACKGROUND);
    let mut labels = Vec::new();
    let top = MARGIN;
    let cap_y = MARGIN + HEAT_H + 4;
    let image_total: f32 = ground.image.as_ref().map_or(0.0, |v| v.iter().filter(|x| x.is_finite()).sum());
    let lidar_total: f32 = ground.lidar.as_ref().map_or(0.0, |(_, v)| v.iter().filter(|x| x.is_finite()).sum());
    let total = image_total + lidar_total;
    // Ground image.
    let panel = match (&image, &ground.image) {
        (Some(i), Some(att)) => {
            labels.push(Label::new(
                format!("camera: {} of the ground attention", percent(image_total, total)),
                lay.image_x(),
                cap_y,
            ));
            overlay(i, att, ground.grid)?
        }
        (Some(i), None) => {
            labels.push(Label::new("camera (no attention given)", lay.image_x(), cap_y));
            i.clone()
        }
        (None, _) => missing_panel(lay.image_w, HEAT_H, "no camera", &mut labels, (lay.image_x(), top)),
    };
    // A wide image (shorter than the panel) sits vertically centred.
    paste(&mut img, &panel, lay.image_x(), top + (HEAT_H - panel.height().min(HEAT_H)) / 2);
    // LiDAR from above.
    let panel = match &ground.lidar {
        Some((pos, w)) => {
            labels.push(Label::new(format!("LiDAR tokens: {}", percent(lidar_total, total)), lay.bev_x(), cap_y));
            render_bev_weights(pos, w, lidar_xyz, HEAT_H)
        }
        None => missing_panel(HEAT_H, HEAT_H, "no LiDAR", &mut labels, (lay.bev_x(), top)),
    };
    paste(&mut img, &panel, lay.bev_x(), top);
    // Aerial tile (stretched to the square panel, as the model resizes it).
    let t = image::imageops::resize(tile, HEAT_H, HEAT_H, image::imageops::FilterType::Triangle);
    paste(&mut img, &overlay(&t, tile_att, tile_grid)?, lay.tile_x(), top);
    labels.push(Label::new("aerial tile", lay.tile_x(), cap_y));
    // Colour bar, high at the top.
    for y in 0..HEAT_H {
        let c = viridis(1.0 - y as f32 / (HEAT_H - 1) as f32);
        paste(&mut img, &filled(BAR_W, 1, c), lay.bar_x(), top + y);
    }
    let lx = lay.bar_x() + BAR_W + 4;
    labels.push(Label::new("high", lx, top).styled(LABEL_PX, super::TEXT));
    labels.push(Label::new("low", lx, top + HEAT_H - LABEL_PX).styled(LABEL_PX, RGBColor(90, 90, 90)));
    super::draw_labels(&mut img, &labels)?;
    Ok(img)
}

/// Writes the three heatmap panels (see the module docs) as a PNG.
/// ground.image: [gh * gw]; lidar_xyz: the scan [M][3]; tile_att: [tile_grid.0 * tile_grid.1]
pub fn write_heatmaps(
    query_image: Option<&RgbImage>,
    ground: &GroundHeat,
    lidar_xyz: Option<&[[f32; 3]]>,
    tile: &RgbImage,
    tile_att: &[f32],
    tile_grid: (usize, usize),
    out: &Path,
) -> Result<()> {
    save_png(render_heatmaps(query_image, ground, lidar_xyz, tile, tile_att, tile_grid)?, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// The pixel colour an overlay gives `base` at normalised importance `t`.
    fn expected(base: Rgb<u8>, t: f32) -> Rgb<u8> {
        blend(base, viridis(t), OVERLAY_ALPHA)
    }

    #[test]
    fn bilinear_upsampling() {
        let v = upsample_bilinear(&[0.0, 1.0], (1, 2), (4, 1)).unwrap();
        assert_eq!(v, vec![0.0, 0.25, 0.75, 1.0]);
        let c = upsample_bilinear(&[2.0; 4], (2, 2), (5, 3)).unwrap();
        assert!(c.iter().all(|&x| x == 2.0));
        assert!(upsample_bilinear(&[1.0; 3], (2, 2), (4, 4)).is_err());
    }

    #[test]
    fn heatmaps_overlay_the_importances() {
        let grey = Rgb([128, 128, 128]);
        let query = RgbImage::from_pixel(512, 256, grey);
        let tile = RgbImage::from_pixel(300, 300, grey);
        // The top-left patch matters most on both images.
        let ground = GroundHeat {
            image: Some(vec![3.0, 1.0, 1.0, 0.0]),
            grid: (2, 2),
            lidar: Some((vec![[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]], vec![0.5, 0.1])),
        };
        let scan: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.2 - 10.0, 5.0, -1.7]).collect();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("heat.png");
        let tile_att = vec![1.0, 0.0, 0.0, 0.0];
        write_heatmaps(Some(&query), &ground, Some(&scan), &tile, &tile_att, (2, 2), &out).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        let lay = Layout { image_w: 512 };
        assert_eq!(img.dimensions(), (lay.width(), lay.height()));
        assert_eq!(*img.get_pixel(lay.image_x() + 5, MARGIN + 5), expected(grey, 1.0), "top-left hot");
        assert_eq!(*img.get_pixel(lay.image_x() + 506, MARGIN + 250), expected(grey, 0.0), "bottom-right cold");
        assert_eq!(*img.get_pixel(lay.tile_x() + 5, MARGIN + 5), expected(grey, 1.0));
        assert_eq!(*img.get_pixel(lay.tile_x() + 250, MARGIN + 250), expected(grey, 0.0));
        // LiDAR: 10 m ahead is 256 * (1/2 - 10/50) = 76.8 -> row 76 at the centre column.
        assert_eq!(*img.get_pixel(lay.bev_x() + 128, MARGIN + 76), viridis(1.0));
        assert_eq!(*img.get_pixel(lay.bev_x() + 128, MARGIN + 179), viridis(0.0));
        // Camera dropped: a grey panel, still three panels wide.
        let no_cam = GroundHeat { image: None, grid: (0, 0), lidar: ground.lidar.clone() };
        let r = render_heatmaps(None, &no_cam, None, &tile, &tile_att, (2, 2)).unwrap();
        let lay = Layout { image_w: HEAT_H };
        assert_eq!(r.dimensions(), (lay.width(), lay.height()));
        assert_eq!(*r.get_pixel(lay.image_x() + 2, MARGIN + 2), super::super::MISSING_FILL);
        assert!(render_heatmaps(None, &no_cam, None, &tile, &[1.0], (2, 2)).is_err(), "grid mismatch");
    }
}
