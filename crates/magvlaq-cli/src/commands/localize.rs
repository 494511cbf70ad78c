//! `magvlaq localize`: one ground query against an aerial index: the top-k tiles with
//! coordinates and descriptor distances, and a position estimate.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use magvlaq_data::calib::Kitti360Calib;
use magvlaq_data::types::PointFormat;
use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Split};
use magvlaq_localize::evaluate::localize_split;
use magvlaq_localize::{CameraModel, DecodeLimits, Localization, Localizer, LocalizerOptions, QueryInput};
use magvlaq_retrieval::index::SearchMode;

use crate::ui::Ui;

/// Options shared by `localize` and `serve`: what to load and how to search.
#[derive(clap::Args, Debug, Clone)]
pub struct LocalizerArgs {
    /// Index folder written by `magvlaq index build`.
    #[arg(long)]
    pub index: PathBuf,
    /// The checkpoint the index was built with (run folder or model.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// KITTI-360 calibration folder, to colour the points from the camera (without it
    /// the points' RGB channels are zeros).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// The images are the fisheye pair (02 | 03) rather than the perspective camera 00.
    #[arg(long)]
    pub fisheye: bool,
    /// auto (HNSW for large indexes that have one), exact or approx.
    #[arg(long, default_value = "auto")]
    pub search: String,
    /// HNSW search breadth.
    #[arg(long)]
    pub ef: Option<usize>,
    /// Hits within this distance of the top-1 tile refine the position estimate (metres).
    #[arg(long, default_value_t = magvlaq_localize::DEFAULT_CONSENSUS_RADIUS_M)]
    pub consensus_radius: f64,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

impl LocalizerArgs {
    /// Opens the index and loads the model (refusing a checkpoint of another model).
    pub fn load(&self) -> Result<Localizer> {
        let search = match self.search.as_str() {
            "auto" => SearchMode::Auto,
            "exact" => SearchMode::Exact,
            "approx" | "hnsw" => SearchMode::Approx,
            other => bail!("--search {other:?}: auto, exact or approx"),
        };
        let calib = match &self.calib {
            Some(dir) => {
                Some(Kitti360Calib::read(dir).with_context(|| format!("reading the calibration {}", dir.display()))?)
            }
            None => None,
        };
        let opts = LocalizerOptions {
            search,
            ef: self.ef,
            consensus_radius_m: self.consensus_radius,
            calib,
            camera: if self.fisheye { CameraModel::FisheyePair } else { CameraModel::Perspective },
            frozen_precision: self.precision.frozen_precision,
            ..Default::default()
        };
        Localizer::load(&self.index, &self.checkpoint, Some(&super::embed::resolve_weights), opts).with_context(|| {
            format!("opening the index {} with the checkpoint {}", self.index.display(), self.checkpoint.display())
        })
    }
}

/// Options of `magvlaq localize`.
#[derive(clap::Args, Debug)]
pub struct LocalizeArgs {
    #[command(flatten)]
    pub localizer: LocalizerArgs,
    /// Ground camera image (PNG/JPEG); repeat for images placed side by side.
    #[arg(long)]
    pub image: Vec<PathBuf>,
    /// LiDAR scan: little-endian float32 records.
    #[arg(long)]
    pub points: Option<PathBuf>,
    /// Record layout of --points: xyz (KITTI360-AG voxel files), xyzi (KITTI velodyne)
    /// or nuscenes5.
    #[arg(long, default_value = "xyzi")]
    pub points_format: String,
    /// Vehicle heading with --points (rad, east = 0, counter-clockwise): needed by models
    /// that read north-up scans (`lidar.north_up`, the demo preset).
    #[arg(long, allow_hyphen_values = true)]
    pub heading: Option<f64>,
    /// Tiles to return.
    #[arg(short = 'k', long = "k", default_value_t = 10)]
    pub k: usize,
    /// Print the answer as JSON.
    #[arg(long)]
    pub json: bool,
    /// Instead of one query: localise every query of a dataset split (with --root) and
    /// report the position errors.
    #[arg(long, requires = "root", conflicts_with_all = ["image", "points"])]
    pub dataset: Option<DatasetKind>,
    #[arg(long)]
    pub root: Option<PathBuf>,
    #[arg(long, default_value = "test")]
    pub split: Split,
    #[command(flatten)]
    pub sequences: super::SequenceArgs,
    /// With --dataset: drop a sensor (camera or lidar).
    #[arg(long)]
    pub drop: Option<String>,
    /// With --dataset: write every answer and the summary to this JSON file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Parses a point-record layout name.
pub fn parse_point_format(s: &str) -> Result<PointFormat> {
    s.parse().map_err(|_| anyhow::anyhow!("point format {s:?}: xyz, xyzi or nuscenes5"))
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// Runs `magvlaq localize`.
pub fn run(a: &LocalizeArgs) -> Result<()> {
    if let (Some(kind), Some(root)) = (a.dataset, &a.root) {
        return run_split(a, kind, root);
    }
    if a.image.is_empty() && a.points.is_none() {
        bail!("give the query: --image X and/or --points Y");
    }
    let format = parse_point_format(&a.points_format)?;
    // Read and decode the query before the (slower) model load, so bad input fails fast.
    let images: Vec<(String, Vec<u8>)> =
        a.image.iter().map(|p| Ok((p.display().to_string(), read(p)?))).collect::<Result<_>>()?;
    let points = a.points.as_ref().map(|p| Ok::<_, anyhow::Error>((p.display().to_string(), read(p)?))).transpose()?;
    // The user's own files: no size limit beyond the image decoder's.
    let mut query = QueryInput::decode(
        &images,
        points.as_ref().map(|(n, b)| (n.as_str(), b.as_slice(), format)),
        &DecodeLimits::NONE,
    )?;
    query.heading = a.heading;
    query.check()?;
    let localizer = a.localizer.load()?;
    let answer = localizer.localize(&query, a.k)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&answer)?);
    } else {
        print_answer(&answer);
    }
    Ok(())
}

fn run_split(a: &LocalizeArgs, kind: DatasetKind, root: &Path) -> Result<()> {
    let drop = super::eval::parse_drop(a.drop.as_deref())?;
    let mut localizer = a.localizer.load()?;
    let maps = localizer.index().schema().map_types.clone();
    let maps = match maps.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["roadmap"] => MapSelection::Roadmap,
        ["satellite", "roadmap"] => MapSelection::Both,
        _ => MapSelection::Satellite,
    };
    let cfg = DatasetConfig { maps, kitti: a.sequences.kitti(), ..Default::default() };
    let view = super::open_split(kind, root, a.split, &cfg, true)?;
    let ui = Ui::detect(false);
    let n = view.queries.len() as u64;
    let phase = ui.phase("localize", n);
    let report = localize_split(&mut localizer, &view, drop, a.k, &|done, _| phase.set(done as u64, n))
        .context("localising the split")?;
    phase.finish(&format!("{n} queries"));
    if let Some(out) = &a.out {
        magvlaq_data::atomic::write_atomic(out, &serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("writing {}", out.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("| queries | median error (estimate) | median error (top-1) | estimate <= 25 m | top-1 <= 25 m | embed ms | search ms |");
    println!("|---:|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {} | {:.1} m | {:.1} m | {:.1}% | {:.1}% | {:.1} | {:.3} |",
        report.queries,
        report.median_estimate_error_m,
        report.median_top1_error_m,
        report.estimate_within_25m,
        report.top1_within_25m,
        report.mean_embed_ms,
        report.mean_search_ms
    );
    Ok(())
}

fn print_answer(a: &Localization) {
    let e = &a.estimate;
    println!(
        "estimate  E {:.1} N {:.1} ({}), lat {:.7} lon {:.7}; {} tile(s) voted, spread {:.1} m",
        e.east, e.north, e.zone, e.lat, e.lon, e.support, e.spread_m
    );
    println!(
        "query     camera {}, lidar {}; {} search; embed {:.0} ms, search {:.2} ms",
        a.camera, a.lidar, a.search, a.timing.embed_ms, a.timing.search_ms
    );
    println!("| rank | tile | east | north | lat | lon | distance |");
    println!("|---:|---|---:|---:|---:|---:|---:|");
    for h in &a.hits {
        println!(
            "| {} | {} | {:.1} | {:.1} | {:.7} | {:.7} | {:.4} |",
            h.rank, h.id, h.east, h.north, h.lat, h.lon, h.distance
        );
    }
}
