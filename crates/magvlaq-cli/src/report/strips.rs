//! Retrieval strips: one row per query showing what the model saw and what it retrieved.
//!
//! Row layout, every panel [`PANEL_H`] pixels high: the query image (aspect kept, at most
//! [`MAX_QUERY_W`] wide), the LiDAR bird's-eye view ([`super::bev`], 50 m x 50 m), the
//! target tile (the nearest true tile), then the top-k retrieved tiles, each inside a
//! [`BORDER_PX`] frame, green when the hit is correct (within 25 m), red otherwise, with
//! its rank and geo distance written under it. A missing piece (camera dropped, no LiDAR,
//! no target) is a grey panel saying so.

use std::path::Path;

use anyhow::{bail, Result};
use image::Rgb;
use magvlaq_data::imageio::RgbImage;
use plotters::style::RGBColor;

use super::bev::render_bev;
use super::{filled, fit, frame, paste, save_png, Label, BACKGROUND, LABEL_PX, MISSING_FILL};

/// Height of every panel in pixels.
pub const PANEL_H: u32 = 128;
/// The widest a query image panel gets (six nuScenes cameras side by side get narrower).
pub const MAX_QUERY_W: u32 = 4 * PANEL_H;
/// Frame thickness of a retrieved tile.
pub const BORDER_PX: u32 = 5;
/// Frame colour of a correct hit.
pub const CORRECT: Rgb<u8> = Rgb([30, 170, 60]);
/// Frame colour of a wrong hit.
pub const WRONG: Rgb<u8> = Rgb([220, 40, 40]);
/// Space between panels, between the target and the hits, and around the figure.
const GAP: u32 = 6;
const SECTION_GAP: u32 = 18;
const MARGIN: u32 = 10;
/// Title band and caption band under each panel.
const TITLE_H: u32 = 30;
const TITLE_PX: u32 = 18;
const CAPTION_H: u32 = 20;
/// Below this distance a hit is written in metres, above in kilometres.
const KM_FROM_M: f64 = 1000.0;

/// One retrieved tile.
#[derive(Debug, Clone)]
pub struct StripHit {
    /// The tile image (any size; scaled to the panel).
    pub tile: RgbImage,
    /// Geo distance between the tile and the query, metres.
    pub distance_m: f64,
    /// Whether the retrieval counts as correct (within the test radius, 25 m).
    pub correct: bool,
}

/// One query and its retrievals.
#[derive(Debug, Clone, Default)]
pub struct StripRow {
    /// The camera image (None: camera dropped or failed).
    pub query_image: Option<RgbImage>,
    /// The LiDAR scan, metres in the sensor frame (None: no LiDAR).
    pub lidar_xyz: Option<Vec<[f32; 3]>>,
    /// The nearest true tile (None when the query has none).
    pub target_tile: Option<RgbImage>,
    /// Retrieved tiles, best first.
    pub top: Vec<StripHit>,
}

/// A panel's column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Column {
    Query,
    Bev,
    Target,
    Hit(usize),
}

/// Pixel positions of the figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Layout {
    query_w: u32,
    hits: usize,
    rows: usize,
}

impl Layout {
    fn new(rows: &[StripRow]) -> Self {
        let query_w = rows
            .iter()
            .filter_map(|r| r.query_image.as_ref())
            .map(|img| fit(img, MAX_QUERY_W, PANEL_H).width())
            .max()
            .unwrap_or(PANEL_H)
            .max(PANEL_H);
        let hits = rows.iter().map(|r| r.top.len()).max().unwrap_or(0);
        Self { query_w, hits, rows: rows.len() }
    }

    fn row_h() -> u32 {
        PANEL_H + CAPTION_H + GAP
    }

    fn width(&self) -> u32 {
        let hits = self.hits as u32;
        2 * MARGIN
            + self.query_w
            + 2 * (GAP + PANEL_H)
            + if hits > 0 { SECTION_GAP + hits * PANEL_H + (hits - 1) * GAP } else { 0 }
    }

    fn height(&self) -> u32 {
        MARGIN + TITLE_H + self.rows as u32 * Self::row_h() + MARGIN - GAP
    }

    /// Top of row `r`'s panels.
    fn y(&self, r: usize) -> u32 {
        MARGIN + TITLE_H + r as u32 * Self::row_h()
    }

    /// Left of a column, and its width.
    fn x(&self, c: Column) -> (u32, u32) {
        let bev = MARGIN + self.query_w + GAP;
        let target = bev + PANEL_H + GAP;
        match c {
            Column::Query => (MARGIN, self.query_w),
            Column::Bev => (bev, PANEL_H),
            Column::Target => (target, PANEL_H),
            Column::Hit(k) => (target + PANEL_H + SECTION_GAP + k as u32 * (PANEL_H + GAP), PANEL_H),
        }
    }
}

/// A grey `w` x `h` panel saying what is missing.
pub fn missing_panel(w: u32, h: u32, what: &str, labels: &mut Vec<Label>, at: (u32, u32)) -> RgbImage {
    labels.push(Label::centred(what, at.0 + w / 2, at.1 + h / 2).styled(LABEL_PX, RGBColor(250, 250, 250)));
    filled(w, h, MISSING_FILL)
}

/// `img` fitted into a `w` x `h` box and centred on a background of that size.
fn boxed(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let f = fit(img, w, h);
    let mut out = filled(w, h, BACKGROUND);
    paste(&mut out, &f, (w - f.width()) / 2, (h - f.height()) / 2);
    out
}

/// A distance as text: metres with one decimal below 1 km, kilometres above.
pub fn format_distance(m: f64) -> String {
    if !m.is_finite() {
        "? m".into()
    } else if m < KM_FROM_M {
        format!("{m:.1} m")
    } else {
        format!("{:.2} km", m / KM_FROM_M)
    }
}

fn caption_colour(c: Rgb<u8>) -> RGBColor {
    RGBColor(c.0[0], c.0[1], c.0[2])
}

/// Renders the strips (see the module docs) into an image.
pub fn render_strips(rows: &[StripRow], title: &str) -> Result<RgbImage> {
    if rows.is_empty() {
        bail!("no query rows to draw");
    }
    let lay = Layout::new(rows);
    let mut img = filled(lay.width(), lay.height(), BACKGROUND);
    let mut labels = vec![Label::new(title, MARGIN, MARGIN).styled(TITLE_PX, super::TEXT)];
    for (r, row) in rows.iter().enumerate() {
        let y = lay.y(r);
        let cap_y = y + PANEL_H + 3;
        // Query image.
        let (qx, qw) = lay.x(Column::Query);
        let panel = match &row.query_image {
            Some(q) => boxed(q, qw, PANEL_H),
            None => missing_panel(qw, PANEL_H, "no camera", &mut labels, (qx, y)),
        };
        paste(&mut img, &panel, qx, y);
        labels.push(Label::new(format!("query {}", r + 1), qx, cap_y));
        // LiDAR from above.
        let (bx, _) = lay.x(Column::Bev);
        let panel = match &row.lidar_xyz {
            Some(p) => render_bev(p, PANEL_H),
            None => missing_panel(PANEL_H, PANEL_H, "no LiDAR", &mut labels, (bx, y)),
        };
        paste(&mut img, &panel, bx, y);
        labels.push(Label::new("LiDAR, 50 m", bx, cap_y));
        // The true tile.
        let (tx, _) = lay.x(Column::Target);
        let panel = match &row.target_tile {
            Some(t) => boxed(t, PANEL_H, PANEL_H),
            None => missing_panel(PANEL_H, PANEL_H, "no target", &mut labels, (tx, y)),
        };
        paste(&mut img, &panel, tx, y);
        labels.push(Label::new("target", tx, cap_y));
        // The retrievals.
        for (k, hit) in row.top.iter().enumerate() {
            let (hx, _) = lay.x(Column::Hit(k));
            let inner = PANEL_H - 2 * BORDER_PX;
            paste(&mut img, &boxed(&hit.tile, inner, inner), hx + BORDER_PX, y + BORDER_PX);
            let colour = if hit.correct { CORRECT } else { WRONG };
            frame(&mut img, (hx, y, PANEL_H, PANEL_H), BORDER_PX, colour);
            labels.push(
                Label::new(format!("#{}  {}", k + 1, format_distance(hit.distance_m)), hx, cap_y)
                    .styled(LABEL_PX, caption_colour(colour)),
            );
        }
    }
    super::draw_labels(&mut img, &labels)?;
    Ok(img)
}

/// Writes the strips (see the module docs) as a PNG.
pub fn write_strips(rows: &[StripRow], title: &str, out: &Path) -> Result<()> {
    save_png(render_strips(rows, title)?, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(c: [u8; 3]) -> RgbImage {
        RgbImage::from_pixel(256, 256, Rgb(c))
    }

    fn rows() -> Vec<StripRow> {
        let scan: Vec<[f32; 3]> = (0..200).map(|i| [i as f32 * 0.1 - 10.0, (i % 20) as f32 - 10.0, -1.7]).collect();
        vec![
            StripRow {
                query_image: Some(RgbImage::from_pixel(704, 188, Rgb([90, 120, 200]))),
                lidar_xyz: Some(scan),
                target_tile: Some(tile([120, 160, 90])),
                top: vec![
                    StripHit { tile: tile([120, 160, 90]), distance_m: 3.2, correct: true },
                    StripHit { tile: tile([200, 190, 170]), distance_m: 1234.0, correct: false },
                    StripHit { tile: tile([80, 80, 80]), distance_m: 40.0, correct: false },
                ],
            },
            StripRow {
                query_image: None,
                lidar_xyz: None,
                target_tile: None,
                top: vec![StripHit { tile: tile([10, 10, 10]), distance_m: 12.0, correct: true }],
            },
        ]
    }

    #[test]
    fn strips_have_green_and_red_frames_and_grey_gaps() {
        let rows = rows();
        let lay = Layout::new(&rows);
        // 704 x 188 at 128 px high: 479 px wide.
        assert_eq!(lay.query_w, 479);
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("strips.png");
        write_strips(&rows, "test strips", &out).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (lay.width(), lay.height()));
        let y0 = lay.y(0);
        let (h0, _) = lay.x(Column::Hit(0));
        let (h1, _) = lay.x(Column::Hit(1));
        for (x, y) in [(h0 + 1, y0 + 1), (h0 + PANEL_H - 2, y0 + PANEL_H / 2), (h0 + PANEL_H / 2, y0 + PANEL_H - 1)] {
            assert_eq!(*img.get_pixel(x, y), CORRECT, "correct hit frame at ({x}, {y})");
        }
        assert_eq!(*img.get_pixel(h1 + 2, y0 + 2), WRONG);
        assert_eq!(*img.get_pixel(h1 + PANEL_H / 2, y0 + PANEL_H / 2), Rgb([200, 190, 170]), "the tile inside");
        // Second row: grey panels for the missing camera, LiDAR and target; a green hit.
        let y1 = lay.y(1);
        for c in [Column::Query, Column::Bev, Column::Target] {
            let (x, _) = lay.x(c);
            assert_eq!(*img.get_pixel(x + 2, y1 + 2), MISSING_FILL, "{c:?}");
        }
        assert_eq!(*img.get_pixel(h0 + 1, y1 + 1), CORRECT);
        assert_eq!(*img.get_pixel(h1 + 1, y1 + 1), BACKGROUND, "row 2 has one hit");
        // The query panel holds the camera image, the BEV panel is dark.
        let (qx, _) = lay.x(Column::Query);
        assert_eq!(*img.get_pixel(qx + 100, y0 + 60), Rgb([90, 120, 200]));
        let (bx, _) = lay.x(Column::Bev);
        assert_eq!(*img.get_pixel(bx + 1, y0 + 1), super::super::bev::BEV_BACKGROUND);
        assert!(write_strips(&[], "none", &out).is_err());
    }

    #[test]
    fn distances_read_well() {
        assert_eq!(format_distance(3.24), "3.2 m");
        assert_eq!(format_distance(1234.0), "1.23 km");
        assert_eq!(format_distance(f64::NAN), "? m");
    }
}
