//! LiDAR bird's-eye views: the scan seen from above, a square of [`BEV_EXTENT_M`] metres
//! centred on the sensor, on a dark background.
//!
//! Orientation (KITTI's velodyne frame: x forward, y left, z up): forward (+x) points up in
//! the image and left (+y) points left, so the view reads like a map in the direction of
//! travel. Pixel of a point: `col = (1/2 - y / extent) * size`,
//! `row = (1/2 - x / extent) * size`.

use image::Rgb;
use magvlaq_data::imageio::RgbImage;

use super::{normalise, rainbow, viridis};

/// Side of the square shown, in metres (50 m x 50 m around the sensor).
pub const BEV_EXTENT_M: f32 = 50.0;
/// Heights (metres, sensor frame) mapped to the ends of the colour ramp; KITTI's velodyne
/// sits 1.73 m above the road, so the road is blue and roofs red.
pub const HEIGHT_MIN_M: f32 = -2.0;
pub const HEIGHT_MAX_M: f32 = 2.0;
/// Background.
pub const BEV_BACKGROUND: Rgb<u8> = Rgb([18, 18, 26]);
/// Range rings every this many metres.
const RING_STEP_M: f32 = 10.0;
const RING_COLOUR: Rgb<u8> = Rgb([48, 48, 62]);
/// The sensor marker.
const SENSOR_COLOUR: Rgb<u8> = Rgb([255, 255, 255]);
const SENSOR_HALF_PX: i64 = 3;
/// The scan under importance dots.
const CONTEXT_COLOUR: Rgb<u8> = Rgb([80, 80, 92]);
/// Radius of the importance dots in pixels (the smallest and the most important).
const DOT_MIN_PX: f32 = 1.5;
const DOT_MAX_PX: f32 = 4.0;
/// Rim around each importance dot.
const DOT_RIM_PX: f32 = 1.0;
const DOT_RIM: Rgb<u8> = Rgb([95, 95, 112]);

/// The pixel `(col, row)` of a sensor-frame point in a `size` x `size` view, or None
/// outside it.
pub fn bev_pixel(p: [f32; 3], size: u32) -> Option<(u32, u32)> {
    if !(p[0].is_finite() && p[1].is_finite()) {
        return None;
    }
    let s = size as f32;
    let col = ((0.5 - p[1] / BEV_EXTENT_M) * s).floor();
    let row = ((0.5 - p[0] / BEV_EXTENT_M) * s).floor();
    ((0.0..s).contains(&col) && (0.0..s).contains(&row)).then_some((col as u32, row as u32))
}

fn background(size: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(size.max(1), size.max(1), BEV_BACKGROUND);
    let px_per_m = size as f32 / BEV_EXTENT_M;
    let c = size as f32 / 2.0;
    let rings = (BEV_EXTENT_M / 2.0 / RING_STEP_M).floor() as usize;
    for (x, y, p) in img.enumerate_pixels_mut() {
        let r = ((x as f32 + 0.5 - c).powi(2) + (y as f32 + 0.5 - c).powi(2)).sqrt() / px_per_m;
        let near_ring = (1..=rings).any(|k| (r - k as f32 * RING_STEP_M).abs() * px_per_m < 0.5);
        if near_ring {
            *p = RING_COLOUR;
        }
    }
    img
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A small upward triangle (the driving direction) at the centre.
fn sensor_marker(img: &mut RgbImage) {
    let c = i64::from(img.width() / 2);
    for dy in -SENSOR_HALF_PX..=SENSOR_HALF_PX {
        let half = (dy + SENSOR_HALF_PX) / 2;
        for dx in -half..=half {
            put(img, c + dx, c + dy, SENSOR_COLOUR);
        }
    }
}

fn disc(img: &mut RgbImage, (cx, cy): (u32, u32), radius: f32, c: Rgb<u8>) {
    let r = radius.ceil() as i64;
    for dy in -r..=r {
        for dx in -r..=r {
            if ((dx * dx + dy * dy) as f32) <= radius * radius {
                put(img, i64::from(cx) + dx, i64::from(cy) + dy, c);
            }
        }
    }
}

/// The scan from above, each point one pixel coloured by its height (blue low, red high;
/// higher points drawn last), range rings every 10 m and the sensor as a white triangle.
/// points: [N][3] metres, sensor frame -> `size` x `size` RGB
pub fn render_bev(points: &[[f32; 3]], size: u32) -> RgbImage {
    let mut img = background(size);
    let mut order: Vec<usize> = (0..points.len()).filter(|&i| points[i][2].is_finite()).collect();
    order.sort_by(|&a, &b| points[a][2].total_cmp(&points[b][2]));
    for i in order {
        if let Some(px) = bev_pixel(points[i], size) {
            let t = (points[i][2] - HEIGHT_MIN_M) / (HEIGHT_MAX_M - HEIGHT_MIN_M);
            img.put_pixel(px.0, px.1, rainbow(t));
        }
    }
    sensor_marker(&mut img);
    img
}

/// Token importances from above: the scan (optional) as dim grey context, each token a
/// disc coloured by its importance (viridis, min-max normalised; larger and drawn later
/// when more important).
/// tokens: [N][3] metres, sensor frame; weights: [N]; context: [M][3] -> `size` x `size` RGB
pub fn render_bev_weights(tokens: &[[f32; 3]], weights: &[f32], context: Option<&[[f32; 3]]>, size: u32) -> RgbImage {
    let mut img = background(size);
    for p in context.unwrap_or(&[]) {
        if let Some((x, y)) = bev_pixel(*p, size) {
            img.put_pixel(x, y, CONTEXT_COLOUR);
        }
    }
    let t = normalise(weights);
    let mut order: Vec<usize> = (0..tokens.len().min(t.len())).collect();
    order.sort_by(|&a, &b| t[a].total_cmp(&t[b]));
    for i in order {
        if let Some(px) = bev_pixel(tokens[i], size) {
            let w = if t[i].is_finite() { t[i] } else { 0.0 };
            let r = DOT_MIN_PX + (DOT_MAX_PX - DOT_MIN_PX) * w;
            // A light rim keeps the dark low end of viridis visible on the dark background.
            disc(&mut img, px, r + DOT_RIM_PX, DOT_RIM);
            disc(&mut img, px, r, viridis(w));
        }
    }
    sensor_marker(&mut img);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_lands_on_its_pixel() {
        // 200 px for 50 m: 4 px per metre, sensor at (100, 100).
        assert_eq!(bev_pixel([10.0, 0.0, 0.0], 200), Some((100, 60)), "10 m ahead: 40 px up");
        assert_eq!(bev_pixel([0.0, 5.0, 0.0], 200), Some((80, 100)), "5 m left: 20 px left");
        assert_eq!(bev_pixel([-2.0, -3.0, 0.0], 200), Some((112, 108)));
        assert_eq!(bev_pixel([30.0, 0.0, 0.0], 200), None, "outside the 25 m half-extent");
        assert_eq!(bev_pixel([f32::NAN, 0.0, 0.0], 200), None);
        let img = render_bev(&[[10.0, 0.0, HEIGHT_MAX_M], [0.0, 5.0, HEIGHT_MIN_M]], 200);
        assert_eq!(img.dimensions(), (200, 200));
        assert_eq!(*img.get_pixel(100, 60), rainbow(1.0), "high point red");
        assert_eq!(*img.get_pixel(80, 100), rainbow(0.0), "low point blue");
        assert_eq!(*img.get_pixel(100, 100), SENSOR_COLOUR);
        assert_eq!(*img.get_pixel(3, 3), BEV_BACKGROUND);
    }

    #[test]
    fn weights_colour_the_tokens() {
        let tokens = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]];
        let img = render_bev_weights(&tokens, &[0.2, 0.9], Some(&[[0.0, 8.0, 0.0]]), 200);
        assert_eq!(*img.get_pixel(100, 60), viridis(0.0), "least important");
        assert_eq!(*img.get_pixel(100, 140), viridis(1.0), "most important");
        assert_eq!(*img.get_pixel(68, 100), CONTEXT_COLOUR);
    }
}
