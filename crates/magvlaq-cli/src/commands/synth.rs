//! `magvlaq synth`: generate a synthetic aerial-ground world (KITTI360-AG or nuScenes-AG
//! layout) and, optionally (KITTI360-AG), a preview contact sheet.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use magvlaq_synth::{generate, write_preview, Layout, Preset, Progress, Stage, SynthConfig};

use crate::ui::Ui;

/// Size preset of the generated world.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PresetArg {
    /// 2 sequences x 40 frames (seconds).
    Tiny,
    /// 2 sequences x 400 frames (a few minutes).
    Small,
    /// The demo's world: 4 sequences x 700 frames 4.5 m apart (about 400 test tiles).
    Demo,
    /// 4 sequences x 1200 frames.
    Medium,
}

/// On-disk layout.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayoutArg {
    /// KITTI360-AG: forward camera, fisheye pair, 64-beam LiDAR, oxts, calibration.
    #[value(name = "kitti360-ag")]
    Kitti360Ag,
    /// nuScenes-AG: devkit tables (v1.0-trainval, v1.0-test), six 256 px cameras,
    /// LIDAR_TOP x y z intensity ring, Singapore / Boston map origins.
    #[value(name = "nuscenes-ag")]
    NuscenesAg,
}

/// Generate a synthetic city drive with camera, LiDAR, GNSS and aerial tiles.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output folder (missing, empty, or a previous synth output).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Size preset.
    #[arg(long, value_enum, default_value = "small")]
    pub preset: PresetArg,
    /// Random seed: the same seed gives byte-identical files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// On-disk layout: kitti360-ag, or nuscenes-ag (each sequence gives a trainval and a
    /// separate test drive at a nuScenes location; the tiny preset drives 24 samples).
    #[arg(long, value_enum, default_value = "kitti360-ag")]
    pub layout: LayoutArg,
    /// Write a contact sheet (camera, LiDAR bird's-eye view, satellite, road map) here
    /// (kitti360-ag only).
    #[arg(long, value_name = "PNG")]
    pub preview: Option<PathBuf>,
    /// Rows of the preview.
    #[arg(long, default_value_t = 6)]
    pub preview_frames: usize,
    /// Override: number of sequences.
    #[arg(long)]
    pub sequences: Option<usize>,
    /// Override: frames per sequence.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Override: mean distance between frames (m).
    #[arg(long)]
    pub frame_spacing: Option<f64>,
    /// Override: LiDAR azimuth steps per revolution.
    #[arg(long)]
    pub azimuth_steps: Option<u32>,
    /// Override: GNSS white position noise (m, each axis).
    #[arg(long)]
    pub gnss_noise: Option<f64>,
    /// Override: GNSS slowly drifting bias (m, each axis).
    #[arg(long)]
    pub gnss_bias: Option<f64>,
    /// Override: side of each fisheye view (px).
    #[arg(long)]
    pub fisheye_size: Option<u32>,
    /// Override: LiDAR voxel size of the written clouds (m, 0 keeps every return).
    #[arg(long)]
    pub voxel: Option<f32>,
    /// Print the resolved configuration as JSON and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl SynthArgs {
    /// The configuration these arguments select.
    pub fn config(&self) -> SynthConfig {
        let preset = match self.preset {
            PresetArg::Tiny => Preset::Tiny,
            PresetArg::Small => Preset::Small,
            PresetArg::Demo => Preset::Demo,
            PresetArg::Medium => Preset::Medium,
        };
        let layout = match self.layout {
            LayoutArg::Kitti360Ag => Layout::Kitti360Ag,
            LayoutArg::NuscenesAg => Layout::NuscenesAg,
        };
        let mut cfg = SynthConfig::preset_for(preset, layout, self.seed);
        if let Some(v) = self.sequences {
            cfg.sequences = v;
        }
        if let Some(v) = self.frames {
            cfg.frames_per_sequence = v;
        }
        if let Some(v) = self.frame_spacing {
            cfg.trajectory.frame_spacing_m = v;
            cfg.trajectory.frame_spacing_jitter_m = cfg.trajectory.frame_spacing_jitter_m.min(v * 0.3);
        }
        if let Some(v) = self.azimuth_steps {
            cfg.lidar.azimuth_steps = v;
        }
        if let Some(v) = self.gnss_noise {
            cfg.gnss.noise_m = v;
        }
        if let Some(v) = self.gnss_bias {
            cfg.gnss.bias_m = v;
        }
        if let Some(v) = self.fisheye_size {
            cfg.camera.fisheye_size = v;
        }
        if let Some(v) = self.voxel {
            cfg.lidar.voxel_m = v;
        }
        cfg
    }
}

fn stage_name(stage: Stage) -> &'static str {
    match stage {
        Stage::World => "building worlds",
        Stage::Frames => "frames",
        Stage::Tiles => "aerial tiles",
        Stage::Done => "done",
    }
}

/// Runs `magvlaq synth`.
pub fn run(args: &SynthArgs) -> anyhow::Result<()> {
    let cfg = args.config();
    cfg.validate().context("invalid synth configuration")?;
    if args.preview.is_some() && cfg.layout != Layout::Kitti360Ag {
        anyhow::bail!("--preview reads a KITTI360-AG tree; it is not available with --layout nuscenes-ag");
    }
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg).context("serialising the config")?);
        return Ok(());
    }
    let ui = Ui::detect(false);
    let phase = ui.phase("synth", 0);
    let start = Instant::now();
    let progress = |p: Progress| {
        phase.note(&format!("seq {} {}", p.sequence, stage_name(p.stage)));
        phase.set(p.done as u64, p.total as u64);
    };
    let summary = generate(&cfg, &args.out, &progress)
        .with_context(|| format!("generating a synthetic world under {}", args.out.display()))?;
    phase.finish(&format!("{} sequences", summary.sequences.len()));
    println!(
        "wrote {} frames and {} tile pairs in {} sequences to {} in {:.1} s (seed {})",
        summary.frames(),
        summary.tiles(),
        summary.sequences.len(),
        args.out.display(),
        start.elapsed().as_secs_f64(),
        cfg.seed
    );
    for s in &summary.sequences {
        println!(
            "  {}: {} frames, {} tiles, {} buildings, {:.0} LiDAR points per scan, {:.0} m driven",
            s.name, s.frames, s.tiles, s.buildings, s.mean_points, s.path_length_m
        );
    }
    if let Some(png) = &args.preview {
        write_preview(&args.out, png, args.preview_frames)
            .with_context(|| format!("writing the preview {}", png.display()))?;
        println!("preview: {}", png.display());
    }
    Ok(())
}
