//! `magvlaq eval`: Recall@K of a trained run on a split (test by default), against
//! satellite, road-map or both databases, optionally with a sensor dropped; writes
//! `results.json`, `results.md`, the Recall@K curve, retrieval strips and attention
//! heatmaps into an output folder.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use magvlaq_data::{MapSelection, Split, SplitView};
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::embed::{load_ground_raw, tile_batch, SensorDrop};
use magvlaq_model::explain::{aerial_attention, ground_attention};
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_train::eval::{evaluate_run, EvalSetting, Evaluation};
use magvlaq_train::trainer::build_model;
use magvlaq_train::{RunConfig, RunDir};

use crate::report::heatmaps::{write_heatmaps, GroundHeat};
use crate::report::strips::{write_strips, StripHit, StripRow};

/// Options of `magvlaq eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A run directory made by `magvlaq train`.
    #[arg(long)]
    pub run: PathBuf,
    #[arg(long, default_value = "test")]
    pub split: Split,
    /// Database maps (default: the ones the run trained on).
    #[arg(long)]
    pub maps: Option<MapSelection>,
    /// Drop a sensor at test time: camera or lidar.
    #[arg(long)]
    pub drop: Option<String>,
    /// Weights (default: the run's best validation epoch).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Evaluate on another dataset root of the run's layout instead of the one it trained
    /// on (a synthetic world of another seed, say): the run's split rule applies to it.
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Output folder (default: RUN/eval/<split>-<maps>[-no-<sensor>], with `@<root folder
    /// name>` appended under --root).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Queries shown in the retrieval strips (0: none).
    #[arg(long, default_value_t = 8)]
    pub strips: usize,
    /// Read and keep the frozen encoders' outputs under this directory (as `train
    /// --feature-cache`).
    #[arg(long)]
    pub feature_cache: Option<PathBuf>,
    /// Retrieved tiles per strip row.
    #[arg(long, default_value_t = 5)]
    pub strip_k: usize,
    /// Queries with attention heatmaps (0: none; VLAQ aggregators only).
    #[arg(long, default_value_t = 3)]
    pub heatmaps: usize,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

/// Parses `--drop`.
pub fn parse_drop(s: Option<&str>) -> Result<Option<SensorDrop>> {
    match s {
        None => Ok(None),
        Some("camera") => Ok(Some(SensorDrop::Camera)),
        Some("lidar") => Ok(Some(SensorDrop::Lidar)),
        Some(other) => anyhow::bail!("--drop {other:?}: camera or lidar"),
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Evenly spaced query rows (deterministic).
fn pick(n: usize, k: usize) -> Vec<usize> {
    let k = k.min(n);
    (0..k).map(|i| i * n / k.max(1)).collect()
}

/// The first map type's image of a tile.
fn tile_image(view: &SplitView, i: usize) -> Result<magvlaq_data::imageio::RgbImage> {
    let t = view.load_tile(i).with_context(|| format!("reading tile {}", view.tiles[i].name))?;
    t.images.into_iter().next().map(|(_, img)| img).context("a tile without images")
}

/// Retrieval strips of `n` queries: query image, LiDAR, true tile, top-k.
pub fn strips(view: &SplitView, e: &Evaluation, n: usize, k: usize, radius: f64, out: &Path) -> Result<()> {
    let mut rows = Vec::new();
    for q in pick(view.queries.len(), n) {
        let raw = load_ground_raw(view, q, e.setting.drop, None)?;
        let qpos = view.queries[q].utm;
        let target = (0..view.tiles.len())
            .min_by(|&a, &b| dist(qpos, view.tiles[a].utm).total_cmp(&dist(qpos, view.tiles[b].utm)));
        let target_tile = target.map(|t| tile_image(view, t)).transpose()?;
        let mut top = Vec::new();
        for &t in e.ranked.indices[q].iter().take(k) {
            let d = dist(qpos, view.tiles[t].utm);
            top.push(StripHit { tile: tile_image(view, t)?, distance_m: d, correct: d <= radius });
        }
        rows.push(StripRow { query_image: raw.image, lidar_xyz: raw.xyz, target_tile, top });
    }
    write_strips(&rows, &format!("{}: top-{k} (green: within {radius} m)", e.setting.label()), out)
}

/// Attention heatmaps of `n` queries and their true tiles.
#[allow(clippy::too_many_arguments)]
pub fn heatmaps(
    model: &MagVlaq,
    cfg: &RunConfig,
    view: &SplitView,
    drop: Option<SensorDrop>,
    n: usize,
    device: &Device,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    let gpre = cfg.model.image.preprocess();
    let apre = cfg.model.aerial.preprocess();
    let mut written = Vec::new();
    for q in pick(view.queries.len(), n) {
        let raw = load_ground_raw(view, q, drop, Some(cfg.model.lidar.colours))?;
        let image = raw.image.as_ref().map(|img| gpre.image(img, device)).transpose()?;
        let cloud = magvlaq_model::embed::cloud_of(&raw, &cfg.model.lidar.input_config(Default::default()))?;
        let att = ground_attention(model, image, cloud.as_ref(), device)?;
        let qpos = view.queries[q].utm;
        let Some(t) = (0..view.tiles.len())
            .min_by(|&a, &b| dist(qpos, view.tiles[a].utm).total_cmp(&dist(qpos, view.tiles[b].utm)))
        else {
            continue;
        };
        let tiles = tile_batch(view, &[t], &apre, device)?;
        let tile_att = aerial_attention(model, &tiles)?;
        let side = cfg.model.aerial.input_size / 14;
        let heat = GroundHeat { image: att.image, grid: att.grid, lidar: att.lidar };
        let path = dir.join(format!("heatmap-{q:04}.png"));
        write_heatmaps(
            raw.image.as_ref(),
            &heat,
            raw.xyz.as_deref(),
            &tile_image(view, t)?,
            &tile_att,
            (side, side),
            &path,
        )?;
        written.push(path);
    }
    Ok(written)
}

/// Evaluates a run in one setting and writes everything, its progress on `ui`; returns
/// the evaluation.
pub fn eval_run(
    run: &RunDir,
    setting: EvalSetting,
    checkpoint: Option<&Path>,
    out: &Path,
    args: Option<&EvalArgs>,
    ui: &crate::ui::Ui,
) -> Result<Evaluation> {
    let (mut cfg, mut spec) = run.load_setup().with_context(|| format!("reading the run {}", run.root.display()))?;
    // Before the build, so the feature caches key their entries by it too.
    if let Some(p) = args.and_then(|a| a.precision.frozen_precision) {
        cfg.model.set_frozen_precision(p);
    }
    if let Some(root) = args.and_then(|a| a.root.as_ref()) {
        spec.root = root.clone();
    }
    let view = spec
        .open_with_maps(setting.split, setting.maps)
        .with_context(|| format!("opening the {} split of {}", setting.split, spec.root.display()))?;
    let device = Device::flex();
    let weights = match checkpoint {
        Some(c) => magvlaq_model::checkpoint::resolve(c)?,
        None => run.best_model(),
    };
    let model = build_model(&cfg, Some(&super::embed::resolve_weights), Some(&weights), &device)
        .with_context(|| format!("loading {}", weights.display()))?;
    let mut caches = super::feature_caches(&cfg.model, args.and_then(|a| a.feature_cache.as_deref()))?;
    let t = &cfg.train;
    let phase = ui.phase(&format!("eval {}", setting.label()), 0);
    let e =
        evaluate_run(&model, &cfg, &view, setting, Some(&mut caches), &device, &|d, n| phase.set(d as u64, n as u64))?;
    phase.finish(&format!("R@1 {:.1}", e.report.recall_at.get("1").unwrap_or(f64::NAN)));
    magvlaq_train::report::write_results(out, &[&e], None)?;
    let curve: Vec<(usize, f64)> =
        e.report.recall_at.iter().filter_map(|(k, v)| k.parse::<usize>().ok().map(|k| (k, v))).collect();
    crate::report::curves::plot_recall_curve(&[(setting.label(), curve)], &out.join("recall_at_k.png"))?;
    let (n_strips, strip_k, n_heat) = args.map_or((8, 5, 3), |a| (a.strips, a.strip_k, a.heatmaps));
    if n_strips > 0 {
        strips(&view, &e, n_strips, strip_k, t.negative_radius, &out.join("strips.png"))?;
    }
    if n_heat > 0 {
        match heatmaps(&model, &cfg, &view, setting.drop, n_heat, &device, out) {
            Ok(_) => {}
            Err(err) => tracing::warn!("no attention heatmaps: {err:#}"),
        }
    }
    Ok(e)
}

/// Runs `magvlaq eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    let run = RunDir::new(&args.run);
    let (_, spec) = run.load_setup().with_context(|| format!("reading the run {}", run.root.display()))?;
    let setting = EvalSetting {
        split: args.split,
        maps: args.maps.unwrap_or(spec.maps),
        drop: parse_drop(args.drop.as_deref())?,
    };
    let slug = match &args.root {
        Some(root) => {
            let name = root.file_name().map_or_else(|| "root".into(), |n| n.to_string_lossy().into_owned());
            format!("{}@{name}", setting.slug())
        }
        None => setting.slug(),
    };
    // Another arithmetic gets its own folder, beside the f32 results.
    let slug = match args.precision.frozen_precision {
        Some(p) if !p.is_default() => format!("{slug}-{}", p.name()),
        _ => slug,
    };
    let out = args.out.clone().unwrap_or_else(|| run.root.join("eval").join(slug));
    let e = eval_run(&run, setting, args.checkpoint.as_deref(), &out, Some(args), &crate::ui::Ui::detect(false))?;
    let recall: Vec<String> = e.report.recall_at.iter().map(|(k, v)| format!("R@{k} {v:.1}")).collect();
    let on = args.root.as_ref().map(|r| format!(" on {}", r.display())).unwrap_or_default();
    println!(
        "{}{on}: {} ({} queries, {} tiles) -> {}",
        setting.label(),
        recall.join(" "),
        e.report.queries,
        e.report.database,
        out.display()
    );
    println!("{}", magvlaq_train::diagnostics::markdown(&e.diagnostics));
    Ok(())
}
