//! `magvlaq inspect`: counts per sequence and split, coverage, extents, and a plot.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use magvlaq_data::inspect::{deep_check, inspect, InspectReport};
use magvlaq_data::kitti360::{KittiCamera, KittiOptions};
use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, PointFormat};

/// Options of `magvlaq inspect`.
#[derive(Args, Debug)]
pub struct InspectArgs {
    /// Dataset layout: kitti360-ag or nuscenes-ag.
    #[arg(long)]
    pub dataset: DatasetKind,
    /// Dataset root folder.
    #[arg(long)]
    pub root: PathBuf,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write query tracks and tile centres per split to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Decode every image and point file (slow on real data).
    #[arg(long)]
    pub deep: bool,
    /// Map types: satellite, roadmap or both.
    #[arg(long, default_value = "satellite")]
    pub maps: MapSelection,
    /// KITTI ground camera: image00 or fisheye0203.
    #[arg(long, default_value = "image00")]
    pub camera: String,
    /// KITTI point record: xyz or xyzi.
    #[arg(long, default_value = "xyz")]
    pub points: String,
    /// nuScenes locations to read; default: all four.
    #[arg(long, value_delimiter = ',')]
    pub locations: Vec<String>,
    #[command(flatten)]
    pub split: super::SplitArgs,
}

impl InspectArgs {
    /// The dataset configuration these flags describe.
    pub fn config(&self) -> Result<DatasetConfig> {
        let camera: KittiCamera = self
            .camera
            .parse()
            .map_err(|_| anyhow::anyhow!("unknown camera {:?} (image00 | fisheye0203)", self.camera))?;
        let point_format: PointFormat =
            self.points.parse().map_err(|_| anyhow::anyhow!("unknown point format {:?} (xyz | xyzi)", self.points))?;
        if point_format == PointFormat::NuScenes5 {
            anyhow::bail!("point format nuscenes5 is nuScenes' own: a KITTI360-AG tree has xyz or xyzi");
        }
        let mut cfg = DatasetConfig {
            maps: self.maps,
            split: self.split.config(),
            kitti: KittiOptions { camera, point_format, ..self.split.sequences.kitti() },
            ..Default::default()
        };
        cfg.nuscenes.locations = self.locations.clone();
        Ok(cfg)
    }
}

/// Renders the report as a plain-text table.
pub fn render_table(r: &InspectReport) -> String {
    let mut out = format!(
        "{} at {}\ncalibration: {}\n\n{:<6} {:<30} {:>8} {:>8} {:>12}\n",
        r.dataset,
        r.root.display(),
        match (r.dataset, r.calibration) {
            (DatasetKind::NuscenesAg, _) => "devkit calibrated_sensor tables",
            (_, true) => "found",
            (_, false) => "absent (points cannot be coloured from the camera)",
        },
        "split",
        "sequence",
        "queries",
        "tiles",
        format!("no tile<{:.0}m", r.coverage_radius_m),
    );
    if !r.skipped_sequences.is_empty() {
        out.insert_str(
            0,
            &format!(
                "not read: {} (not among the paper's sequences; --sequences or --all-sequences)\n",
                r.skipped_sequences.join(", ")
            ),
        );
    }
    for s in &r.splits {
        for (name, q) in &s.sequences {
            out.push_str(&format!(
                "{:<6} {:<30} {:>8} {:>8} {:>12}\n",
                s.split, name, q.queries, q.tiles, q.queries_without_tile
            ));
        }
        out.push_str(&format!(
            "{:<6} {:<30} {:>8} {:>8} {:>12}\n",
            s.split, "(all)", s.queries, s.tiles, s.queries_without_tile
        ));
    }
    out.push('\n');
    for s in &r.splits {
        for (name, q) in &s.sequences {
            if let Some(e) = q.query_extent {
                out.push_str(&format!(
                    "{:<6} {:<30} query extent E {:.1}..{:.1}, N {:.1}..{:.1} ({:.0} m x {:.0} m)\n",
                    s.split,
                    name,
                    e.min_e,
                    e.max_e,
                    e.min_n,
                    e.max_n,
                    e.max_e - e.min_e,
                    e.max_n - e.min_n
                ));
            }
        }
    }
    out
}

/// Runs `magvlaq inspect`.
pub fn run(args: &InspectArgs) -> Result<()> {
    let cfg = args.config()?;
    let (report, views) = inspect(args.dataset, &args.root, &cfg)
        .with_context(|| format!("inspecting {} at {}", args.dataset, args.root.display()))?;
    if args.deep {
        let mut files = 0;
        for v in &views {
            files += deep_check(v).with_context(|| format!("deep check of the {} split", v.split))?;
        }
        tracing::info!("deep check: {files} files decoded without error");
    }
    if let Some(p) = &args.plot {
        crate::plots::plot_inspect(&views, p).with_context(|| format!("writing the plot {}", p.display()))?;
        tracing::info!("wrote {}", p.display());
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render_table(&report));
    }
    Ok(())
}
