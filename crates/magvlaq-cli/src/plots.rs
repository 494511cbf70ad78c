//! PNG plots (plotters), rendered in memory and written atomically.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use magvlaq_data::{Split, SplitView};
use plotters::prelude::*;

/// Panel size in pixels.
const PANEL_W: u32 = 560;
const PANEL_H: u32 = 460;
/// Panels per row.
const COLUMNS: usize = 3;

fn split_colour(s: Split) -> RGBColor {
    match s {
        Split::Train => RGBColor(31, 119, 180),
        Split::Val => RGBColor(255, 127, 14),
        Split::Test => RGBColor(44, 160, 44),
    }
}

/// Encodes an RGB buffer as PNG and writes it atomically.
pub fn write_png(path: &Path, w: u32, h: u32, rgb: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, rgb).context("plot buffer has the wrong size")?;
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)?;
    magvlaq_data::atomic::write_atomic(path, &bytes)?;
    Ok(())
}

/// One panel per sequence (or nuScenes location): query tracks as dots and tile centres
/// as squares, coloured by split, in metres relative to the panel's south-west corner.
pub fn plot_inspect(views: &[SplitView], path: &Path) -> Result<()> {
    // sequence -> split -> (queries, tiles)
    type Pts = Vec<(f64, f64)>;
    let mut groups: BTreeMap<String, BTreeMap<Split, (Pts, Pts)>> = BTreeMap::new();
    for v in views {
        for q in &v.queries {
            groups.entry(q.sequence.clone()).or_default().entry(v.split).or_default().0.push((q.utm[0], q.utm[1]));
        }
        for t in &v.tiles {
            groups.entry(t.sequence.clone()).or_default().entry(v.split).or_default().1.push((t.utm[0], t.utm[1]));
        }
    }
    anyhow::ensure!(!groups.is_empty(), "nothing to plot: the dataset has no queries or tiles");
    let cols = groups.len().min(COLUMNS);
    let rows = groups.len().div_ceil(COLUMNS);
    let (w, h) = (PANEL_W * cols as u32, PANEL_H * rows as u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let panels = root.split_evenly((rows, cols));
        for ((name, splits), panel) in groups.iter().zip(panels.iter()) {
            let all = splits.values().flat_map(|(q, t)| q.iter().chain(t.iter()));
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for &(x, y) in all {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
            // Equal axes: pad the shorter side, with a margin.
            let span = (x1 - x0).max(y1 - y0).max(10.0) * 1.08;
            let (cx, cy) = ((x0 + x1) / 2.0 - x0, (y0 + y1) / 2.0 - y0);
            let mut chart = ChartBuilder::on(panel)
                .caption(name, ("sans-serif", 16))
                .margin(8)
                .x_label_area_size(28)
                .y_label_area_size(48)
                .build_cartesian_2d(cx - span / 2.0..cx + span / 2.0, cy - span / 2.0..cy + span / 2.0)?;
            chart.configure_mesh().x_desc("east (m)").y_desc("north (m)").light_line_style(WHITE.mix(0.0)).draw()?;
            for (split, (q, t)) in splits {
                let c = split_colour(*split);
                chart
                    .draw_series(t.iter().map(|&(x, y)| {
                        Rectangle::new(
                            [(x - x0 - 1.5, y - y0 - 1.5), (x - x0 + 1.5, y - y0 + 1.5)],
                            c.mix(0.35).filled(),
                        )
                    }))?
                    .label(format!("{split} tiles ({})", t.len()))
                    .legend(move |(x, y)| Rectangle::new([(x, y - 4), (x + 8, y + 4)], c.mix(0.35).filled()));
                chart
                    .draw_series(q.iter().map(|&(x, y)| Circle::new((x - x0, y - y0), 2, c.filled())))?
                    .label(format!("{split} queries ({})", q.len()))
                    .legend(move |(x, y)| Circle::new((x + 4, y), 3, c.filled()));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.6))
                .border_style(BLACK.mix(0.5))
                .draw()?;
        }
        root.present()?;
    }
    write_png(path, w, h, buf)
}
