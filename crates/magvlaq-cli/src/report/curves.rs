//! Training curves from a run's `metrics.jsonl`: losses per step, validation recall per
//! epoch, and Recall@K against K for one or several settings.
//!
//! `metrics.jsonl` holds one JSON object a line, told apart by `kind`
//! (`magvlaq_train::metrics::MetricsLine`, the trainer's own types, read here):
//! - `{"kind":"step","epoch":0,"step":12,"loss":0.31,"terms":{"triplet":0.2,...},
//!   "lr":{"image":1e-6,...},"samples_per_s":3.2}` (terms may lack a dropped modality's);
//! - `{"kind":"epoch","epoch":0,"train_loss":0.3,"val":{"1":12.5,"5":40.0,...},
//!   "lr":{...},"seconds":31.2}` (`val` may be absent).
//!
//! Other kinds are skipped with a warning, unknown fields are ignored, and a number written
//! as `null` (serde_json's NaN) reads as NaN and is left out of the plots.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use magvlaq_train::metrics::{MetricsLine, KINDS};
use plotters::prelude::*;
use serde::Deserialize;

/// Figure size in pixels.
pub const CURVE_W: u32 = 900;
pub const CURVE_H: u32 = 520;
/// The validation recalls plotted per epoch.
pub const VAL_KS: [usize; 3] = [1, 5, 10];
/// Use a log axis when the plotted values span more than this factor.
const LOG_SPAN: f64 = 20.0;
/// Moving-average window: this fraction of the steps, within the bounds below.
const SMOOTH_FRACTION: usize = 20;
const SMOOTH_MIN: usize = 1;
const SMOOTH_MAX: usize = 200;
/// Series colours (matplotlib's tab10).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
/// Opacity of the raw (unsmoothed) loss values.
const RAW_ALPHA: f64 = 0.2;
const CAPTION_PX: u32 = 20;
/// Space left of the first and right of the last epoch on the recall plot.
const EPOCH_PAD: f64 = 0.5;
const AXIS_PX: u32 = 14;

/// One finished epoch (the trainer's own record type).
pub use magvlaq_train::metrics::EpochLine as EpochRecord;
/// One optimisation step (the trainer's own record type).
pub use magvlaq_train::metrics::StepLine as StepRecord;

/// The records of one `metrics.jsonl`, in file order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metrics {
    pub steps: Vec<StepRecord>,
    pub epochs: Vec<EpochRecord>,
}

impl Metrics {
    /// Whether any epoch carries validation recalls.
    pub fn has_val(&self) -> bool {
        self.epochs.iter().any(|e| !e.recall_by_k().is_empty())
    }
}

#[derive(Deserialize)]
struct Kind {
    kind: String,
}

/// Reads a `metrics.jsonl`. A last line that does not parse and has no line end (a run
/// killed while writing) is skipped with a warning; any other unreadable line is an error
/// naming the file and the line.
pub fn read_metrics(path: &Path) -> Result<Metrics> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let lines: Vec<&str> = text.split('\n').collect();
    let mut m = Metrics::default();
    for (i, line) in lines.iter().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        // split('\n') leaves the unterminated tail as the last piece.
        let unterminated = i + 1 == lines.len();
        let parsed = parse_line(line, &mut m);
        match parsed {
            Ok(()) => {}
            Err(e) if unterminated => {
                tracing::warn!("{}: skipping the truncated last line {} ({e:#})", path.display(), i + 1);
            }
            Err(e) => return Err(e.context(format!("{} line {}", path.display(), i + 1))),
        }
    }
    Ok(m)
}

fn parse_line(line: &str, m: &mut Metrics) -> Result<()> {
    let value: serde_json::Value = serde_json::from_str(line).context("not a JSON object")?;
    let kind: Kind = serde_json::from_value(value.clone()).context("no \"kind\" field")?;
    if !KINDS.contains(&kind.kind.as_str()) {
        tracing::warn!("skipping a metrics record of kind {:?}", kind.kind);
        return Ok(());
    }
    match serde_json::from_value(value).with_context(|| format!("a bad {} record", kind.kind))? {
        MetricsLine::Step(s) => m.steps.push(s),
        MetricsLine::Epoch(e) => m.epochs.push(e),
    }
    Ok(())
}

/// Trailing moving average over the finite values (NaN where none is in the window yet).
pub fn moving_average(values: &[f64], window: usize) -> Vec<f64> {
    let window = window.max(1);
    let mut out = Vec::with_capacity(values.len());
    let (mut sum, mut count) = (0.0, 0usize);
    for (i, &v) in values.iter().enumerate() {
        if v.is_finite() {
            sum += v;
            count += 1;
        }
        if i >= window {
            let old = values[i - window];
            if old.is_finite() {
                sum -= old;
                count -= 1;
            }
        }
        out.push(if count > 0 { sum / count as f64 } else { f64::NAN });
    }
    out
}

/// A y axis: linear, or log10 of the values when they are positive and span a wide range.
#[derive(Debug, Clone, Copy)]
struct YAxis {
    log: bool,
    lo: f64,
    hi: f64,
}

impl YAxis {
    fn fit(values: impl Iterator<Item = f64>, allow_log: bool) -> Option<Self> {
        let v: Vec<f64> = values.filter(|v| v.is_finite()).collect();
        let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        if v.is_empty() {
            return None;
        }
        let pos: Vec<f64> = v.iter().copied().filter(|&x| x > 0.0).collect();
        let plo = pos.iter().copied().fold(f64::INFINITY, f64::min);
        if allow_log && !pos.is_empty() && hi / plo > LOG_SPAN {
            let (l, h) = (plo.log10(), hi.log10());
            let pad = ((h - l) * 0.05).max(0.05);
            return Some(Self { log: true, lo: l - pad, hi: h + pad });
        }
        let pad = ((hi - lo) * 0.05).max(hi.abs().max(1e-3) * 0.05);
        Some(Self { log: false, lo: lo - pad, hi: hi + pad })
    }

    /// The plotted coordinate of a value (None when the axis cannot show it).
    fn map(&self, v: f64) -> Option<f64> {
        match (v.is_finite(), self.log) {
            (false, _) => None,
            (true, true) => (v > 0.0).then(|| v.log10()),
            (true, false) => Some(v),
        }
    }

    fn label(&self, y: f64) -> String {
        if self.log {
            format!("{:.1e}", 10f64.powf(y))
        } else {
            format!("{y:.3}")
        }
    }
}

/// Tick text for a whole-number axis (epochs, steps, K): empty between integers.
fn integer_tick(v: f64) -> String {
    if (v - v.round()).abs() < 1e-6 {
        format!("{:.0}", v.round())
    } else {
        String::new()
    }
}

fn series_colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// Total loss and every loss term per step (raw values faint, a moving average solid);
/// log y when the values span more than a factor 20; thin lines at epoch starts.
pub fn plot_losses(m: &Metrics, out: &Path) -> Result<()> {
    if m.steps.is_empty() {
        bail!("no step records to plot losses from");
    }
    let n = m.steps.len();
    // x: the logged step when it grows through the file, else the record's position.
    let monotonic = m.steps.windows(2).all(|w| w[1].step > w[0].step);
    let xs: Vec<f64> =
        m.steps.iter().enumerate().map(|(i, s)| if monotonic { s.step as f64 } else { i as f64 }).collect();
    let mut series: Vec<(String, Vec<f64>)> = vec![("total".into(), m.steps.iter().map(|s| s.loss).collect())];
    let names: std::collections::BTreeSet<&String> = m.steps.iter().flat_map(|s| s.terms.keys()).collect();
    for name in names {
        let v: Vec<f64> = m.steps.iter().map(|s| s.terms.get(name).copied().unwrap_or(f64::NAN)).collect();
        // A term that is zero throughout (e.g. an unused penalty) says nothing on a log axis.
        if v.iter().any(|x| x.is_finite() && *x != 0.0) {
            series.push((name.clone(), v));
        }
    }
    let window = (n / SMOOTH_FRACTION).clamp(SMOOTH_MIN, SMOOTH_MAX);
    let y = YAxis::fit(series.iter().flat_map(|(_, v)| v.iter().copied()), true)
        .context("every loss value is NaN: nothing to plot")?;
    let (x0, x1) = (xs[0], xs[n - 1].max(xs[0] + 1.0));
    let epoch_starts: Vec<f64> =
        m.steps.windows(2).zip(&xs[1..]).filter(|(w, _)| w[1].epoch != w[0].epoch).map(|(_, &x)| x).collect();
    let mut buf = vec![255u8; (CURVE_W * CURVE_H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (CURVE_W, CURVE_H)).into_drawing_area();
        root.fill(&WHITE)?;
        let caption =
            format!("training loss ({}moving average over {window} steps)", if y.log { "log scale, " } else { "" });
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, (super::FONT, CAPTION_PX))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y.lo..y.hi)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .x_label_formatter(&|v| integer_tick(*v))
            .label_style((super::FONT, AXIS_PX))
            .y_label_formatter(&|v| y.label(*v))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        for &x in &epoch_starts {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(x, y.lo), (x, y.hi)],
                RGBColor(200, 200, 200).stroke_width(1),
            )))?;
        }
        for (i, (name, v)) in series.iter().enumerate() {
            let c = series_colour(i);
            let raw: Vec<(f64, f64)> = xs.iter().zip(v).filter_map(|(&x, &val)| Some((x, y.map(val)?))).collect();
            chart.draw_series(raw.iter().map(|&p| Circle::new(p, 1, c.mix(RAW_ALPHA).filled())))?;
            let smooth = moving_average(v, window);
            let pts: Vec<(f64, f64)> = xs.iter().zip(&smooth).filter_map(|(&x, &val)| Some((x, y.map(val)?))).collect();
            let width = if i == 0 { 3 } else { 2 };
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(width)))?
                .label(name.as_str())
                .legend(move |(x, yy)| PathElement::new(vec![(x, yy), (x + 16, yy)], c.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((super::FONT, AXIS_PX))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.4))
            .draw()?;
        root.present()?;
    }
    crate::plots::write_png(out, CURVE_W, CURVE_H, buf).with_context(|| format!("writing {}", out.display()))
}

/// Validation Recall@1/5/10 (percent) per epoch, the best epoch (largest R@1 + R@5 + R@10)
/// marked.
pub fn plot_val_recall(m: &Metrics, out: &Path) -> Result<()> {
    let rows: Vec<(usize, BTreeMap<usize, f64>)> =
        m.epochs.iter().map(|e| (e.epoch, e.recall_by_k())).filter(|(_, v)| !v.is_empty()).collect();
    if rows.is_empty() {
        bail!("no epoch carries validation recalls");
    }
    let ks: Vec<usize> = VAL_KS.iter().copied().filter(|k| rows.iter().any(|(_, v)| v.contains_key(k))).collect();
    if ks.is_empty() {
        bail!("the validation recalls hold none of R@{VAL_KS:?}");
    }
    let score = |v: &BTreeMap<usize, f64>| ks.iter().filter_map(|k| v.get(k)).filter(|x| x.is_finite()).sum::<f64>();
    let best = rows.iter().max_by(|a, b| score(&a.1).total_cmp(&score(&b.1))).map(|r| r.0);
    let e0 = rows.iter().map(|r| r.0).min().unwrap_or(0) as f64;
    let e1 = (rows.iter().map(|r| r.0).max().unwrap_or(0) as f64).max(e0 + 1.0);
    let mut buf = vec![255u8; (CURVE_W * CURVE_H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (CURVE_W, CURVE_H)).into_drawing_area();
        root.fill(&WHITE)?;
        let caption = match best {
            Some(b) => format!("validation recall per epoch (best epoch {b})"),
            None => "validation recall per epoch".to_string(),
        };
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, (super::FONT, CAPTION_PX))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(52)
            .build_cartesian_2d(e0 - EPOCH_PAD..e1 + EPOCH_PAD, 0.0..100.0)?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc("recall (%)")
            .label_style((super::FONT, AXIS_PX))
            .x_label_formatter(&|v| integer_tick(*v))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        if let Some(b) = best {
            let b = b as f64;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(b, 0.0), (b, 100.0)],
                RGBColor(190, 190, 190).stroke_width(2),
            )))?;
        }
        for (i, &k) in ks.iter().enumerate() {
            let c = series_colour(i);
            let pts: Vec<(f64, f64)> =
                rows.iter().filter_map(|(e, v)| v.get(&k).filter(|x| x.is_finite()).map(|&r| (*e as f64, r))).collect();
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                .label(format!("R@{k}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font((super::FONT, AXIS_PX))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.4))
            .draw()?;
        root.present()?;
    }
    crate::plots::write_png(out, CURVE_W, CURVE_H, buf).with_context(|| format!("writing {}", out.display()))
}

/// Recall@K (percent) against K, one line per setting (e.g. satellite vs road map, or a
/// sensor dropped); K on a log axis when it spans more than a factor 20.
/// curves: (label, [(K, recall %)]) per setting
pub fn plot_recall_curve(curves: &[(String, Vec<(usize, f64)>)], out: &Path) -> Result<()> {
    let ks: Vec<usize> = curves.iter().flat_map(|(_, p)| p.iter().map(|q| q.0)).collect();
    if ks.is_empty() {
        bail!("no Recall@K points to plot");
    }
    if ks.contains(&0) {
        bail!("Recall@K needs K >= 1");
    }
    let x = YAxis::fit(ks.iter().map(|&k| k as f64), true).context("no K to plot")?;
    let (kmin, kmax) = (ks.iter().copied().min().unwrap_or(1), ks.iter().copied().max().unwrap_or(1));
    let (x0, x1) = if x.log { (x.lo, x.hi) } else { (kmin as f64 - 0.5, (kmax as f64).max(kmin as f64 + 1.0) + 0.5) };
    let mut buf = vec![255u8; (CURVE_W * CURVE_H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (CURVE_W, CURVE_H)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Recall@K", (super::FONT, CAPTION_PX))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(52)
            .build_cartesian_2d(x0..x1, 0.0..100.0)?;
        chart
            .configure_mesh()
            .x_desc(if x.log { "K (log scale)" } else { "K" })
            .y_desc("recall (%)")
            .label_style((super::FONT, AXIS_PX))
            .x_label_formatter(&|v| if x.log { format!("{:.0}", 10f64.powf(*v)) } else { integer_tick(*v) })
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        for (i, (label, pts)) in curves.iter().enumerate() {
            let c = series_colour(i);
            let mut pts: Vec<(f64, f64)> =
                pts.iter().filter(|p| p.1.is_finite()).filter_map(|&(k, r)| Some((x.map(k as f64)?, r))).collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font((super::FONT, AXIS_PX))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.4))
            .draw()?;
        root.present()?;
    }
    crate::plots::write_png(out, CURVE_W, CURVE_H, buf).with_context(|| format!("writing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three epochs of 30 steps; the image term is missing while the camera was dropped;
    /// the middle epoch has no validation; the file ends in a half-written line.
    fn sample() -> String {
        let mut s = String::new();
        for e in 0..3 {
            for i in 0..30 {
                let step = e * 30 + i;
                let loss = 0.5 / (1.0 + step as f64 * 0.1);
                let image =
                    if i % 7 == 3 { String::new() } else { format!(",\"aux_image\":{}", 0.6 - step as f64 * 0.002) };
                s.push_str(&format!(
                    "{{\"kind\":\"step\",\"epoch\":{e},\"step\":{step},\"loss\":{loss},\"terms\":{{\"triplet\":{},\
                     \"aux_aerial\":0.6{image},\"query_shift\":0.0}},\"lr\":{{\"image\":1e-6,\"head\":1e-5}},\
                     \"samples_per_s\":3.2}}\n",
                    loss * 0.8
                ));
            }
            let val = match e {
                0 => ",\"val\":{\"1\":12.5,\"5\":40.0,\"10\":55.0,\"20\":70.0}",
                2 => ",\"val\":{\"1\":31.0,\"5\":52.5,\"10\":64.0,\"20\":75.0}",
                _ => "",
            };
            s.push_str(&format!(
                "{{\"kind\":\"epoch\",\"epoch\":{e},\"train_loss\":0.3{val},\"lr\":{{\"head\":1e-5}},\"seconds\":31.2}}\n"
            ));
        }
        s.push_str("{\"kind\":\"epoch\",\"epoch\":3,\"train_loss\":0.2,\"val\":{\"1\":20.0,\"5\":5");
        s
    }

    fn png_size(p: &Path) -> (u32, u32) {
        let img = image::open(p).unwrap();
        (img.width(), img.height())
    }

    #[test]
    fn reads_metrics_and_skips_a_truncated_tail() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        std::fs::write(&p, sample()).unwrap();
        let m = read_metrics(&p).unwrap();
        assert_eq!(m.steps.len(), 90);
        assert_eq!(m.epochs.len(), 3, "the truncated fourth epoch is skipped");
        assert_eq!(m.steps[3].terms.get("aux_image"), None);
        assert_eq!(m.steps[0].lr["head"], 1e-5);
        assert_eq!(m.epochs[0].recall_by_k()[&5], 40.0);
        assert!(m.epochs[1].val.is_none());
        assert!(m.has_val());
    }

    #[test]
    fn a_bad_line_inside_the_file_names_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let good = "{\"kind\":\"step\",\"epoch\":0,\"step\":0,\"loss\":0.1}\n";
        std::fs::write(&p, format!("{good}{good}{{\"kind\":\"step\",\"epoch\":0\n{good}")).unwrap();
        let e = format!("{:#}", read_metrics(&p).unwrap_err());
        assert!(e.contains("metrics.jsonl line 3"), "{e}");
        // A complete (newline-terminated) bad last line is not a truncation.
        std::fs::write(&p, format!("{good}not json\n")).unwrap();
        assert!(format!("{:#}", read_metrics(&p).unwrap_err()).contains("line 2"));
        // null (NaN) numbers and unknown kinds are fine.
        std::fs::write(
            &p,
            format!("{good}{{\"kind\":\"step\",\"epoch\":0,\"step\":1,\"loss\":null}}\n{{\"kind\":\"note\"}}\n"),
        )
        .unwrap();
        let m = read_metrics(&p).unwrap();
        assert!(m.steps[1].loss.is_nan());
    }

    #[test]
    fn moving_average_skips_nan() {
        let v = moving_average(&[1.0, 3.0, f64::NAN, 5.0], 2);
        assert_eq!(v[0], 1.0);
        assert_eq!(v[1], 2.0);
        assert_eq!(v[2], 3.0);
        assert_eq!(v[3], 5.0);
    }

    #[test]
    fn plots_decode_at_their_size() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        std::fs::write(&p, sample()).unwrap();
        let m = read_metrics(&p).unwrap();
        let losses = dir.path().join("losses.png");
        plot_losses(&m, &losses).unwrap();
        assert_eq!(png_size(&losses), (CURVE_W, CURVE_H));
        let val = dir.path().join("val.png");
        plot_val_recall(&m, &val).unwrap();
        assert_eq!(png_size(&val), (CURVE_W, CURVE_H));
        let rk = dir.path().join("recall.png");
        let curves = vec![
            ("satellite".to_string(), vec![(1, 61.1), (5, 77.8), (10, 83.0), (20, 88.0)]),
            ("road map".to_string(), vec![(1, 42.6), (5, 63.1), (10, 72.7)]),
        ];
        plot_recall_curve(&curves, &rk).unwrap();
        assert_eq!(png_size(&rk), (CURVE_W, CURVE_H));
        // Wide K range: log axis.
        plot_recall_curve(&[("wide".into(), vec![(1, 10.0), (100, 90.0)])], &rk).unwrap();
        assert!(plot_losses(&Metrics::default(), &losses).is_err());
        assert!(plot_val_recall(&Metrics { steps: m.steps.clone(), epochs: vec![] }, &val).is_err());
        assert!(plot_recall_curve(&[], &rk).is_err());
    }
}
