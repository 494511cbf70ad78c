//! The KITTI360-AG writer: per sequence, per frame the LiDAR `.bin`, the oxts record,
//! image_00 and the fisheye pair; per tile a satellite and a road-map PNG; the
//! calibration folder and `synth.json`.

use std::path::{Path, PathBuf};

use magvlaq_data::tiles::{format_tile_name, tile_id};
use rayon::prelude::*;
use serde::Serialize;

use crate::aerial::{self, TileSpec};
use crate::calib;
use crate::camera::{self, Mei, Pinhole};
use crate::config::SynthConfig;
use crate::error::SynthError;
use crate::io::{mkdirs, write_atomic, write_png};
use crate::lidar;
use crate::oxts::{self, Oxts};
use crate::rig::Rig;
use crate::rng::{hash_keys, tag, Rng};
use crate::world::World;
use crate::{Progress, SequenceSummary, Stage, SynthSummary};

/// Most sequences a config may ask for.
pub const MAX_SEQUENCES: usize = 64;
/// Folder names of the tree.
pub use magvlaq_data::kitti360::{
    frame_name, CALIB_DIR, FISHEYE_DIR, IMAGE00_DIR, LIDAR_DIR as VELODYNE_DIR, POSES_DIR, ROADMAP_DIR, SATELLITE_DIR,
};
use magvlaq_data::kitti360::{FISHEYE_SUBDIR, IMAGE00_SUBDIR, LIDAR_SUBDIR, POSES_SUBDIR, REFERENCE_SEQUENCES};
/// The summary file.
pub const SUMMARY_FILE: &str = "synth.json";
/// Folders a previous run may have left (removed before writing again).
const OWN_DIRS: [&str; 7] = [VELODYNE_DIR, POSES_DIR, IMAGE00_DIR, FISHEYE_DIR, SATELLITE_DIR, ROADMAP_DIR, CALIB_DIR];

/// The name of sequence `k`: the paper's seven drives in order
/// ([`REFERENCE_SEQUENCES`]), then drive numbers counting on from the last.
pub fn sequence_name(k: usize) -> String {
    let drive = match REFERENCE_SEQUENCES.get(k) {
        Some(d) => d.to_string(),
        None => {
            let last: usize = REFERENCE_SEQUENCES[REFERENCE_SEQUENCES.len() - 1].parse().unwrap_or_default();
            format!("{:04}", last + k + 1 - REFERENCE_SEQUENCES.len())
        }
    };
    magvlaq_data::kitti360::sequence_name(&drive)
}

/// Paths of one frame's files.
pub struct FramePaths {
    pub velodyne: PathBuf,
    pub oxts: PathBuf,
    pub image00: PathBuf,
    pub fisheye: PathBuf,
}

/// The per-frame files of sequence `seq`, frame `k`, under `root`.
pub fn frame_paths(root: &Path, seq: &str, k: usize) -> FramePaths {
    let f = frame_name(k);
    FramePaths {
        velodyne: root.join(VELODYNE_DIR).join(seq).join(LIDAR_SUBDIR).join(format!("{f}.bin")),
        oxts: root.join(POSES_DIR).join(seq).join(POSES_SUBDIR).join(format!("{f}.txt")),
        image00: root.join(IMAGE00_DIR).join(seq).join(IMAGE00_SUBDIR).join(format!("{f}.png")),
        fisheye: root.join(FISHEYE_DIR).join(seq).join(FISHEYE_SUBDIR).join(format!("{f}.png")),
    }
}

/// Refuses a non-empty folder that is not a previous synth output; clears the folders a
/// previous output of either layout left.
pub(crate) fn prepare_root(out: &Path) -> Result<(), SynthError> {
    if out.exists() {
        let mut entries = std::fs::read_dir(out).map_err(|e| SynthError::io(out, e))?;
        let non_empty = entries.next().is_some();
        if non_empty {
            if !out.join(SUMMARY_FILE).is_file() {
                return Err(SynthError::Layout {
                    path: out.to_path_buf(),
                    reason: "exists, is not empty and holds no synth.json; refusing to write into it".into(),
                });
            }
            let mut own: Vec<PathBuf> = Vec::new();
            for e in std::fs::read_dir(out).map_err(|e| SynthError::io(out, e))? {
                let e = e.map_err(|e| SynthError::io(out, e))?;
                let name = e.file_name().to_string_lossy().into_owned();
                if OWN_DIRS.contains(&name.as_str()) || crate::layout_nuscenes::owns_dir(&name) {
                    own.push(e.path());
                }
            }
            own.sort();
            for p in own {
                if p.is_dir() {
                    std::fs::remove_dir_all(&p).map_err(|e| SynthError::io(&p, e))?;
                }
            }
        }
    }
    mkdirs(out)
}

/// One sequence prepared for rendering.
struct Prepared {
    name: String,
    world: World,
    origin: [f64; 2],
    records: Vec<Oxts>,
    tiles: Vec<TileSpec>,
    seq_seed: u64,
}

fn prepare(cfg: &SynthConfig, k: usize) -> Result<Prepared, SynthError> {
    let world = World::build(cfg, k)?;
    let seq_seed = hash_keys(&[cfg.seed, tag::SEQUENCE, k as u64]);
    let origin = [cfg.origin.easting_m + k as f64 * cfg.origin.sequence_offset_m, cfg.origin.northing_m];
    let records = oxts::records(
        &world.poses,
        origin,
        cfg.origin.zone,
        &cfg.gnss,
        cfg.trajectory.frame_rate_hz,
        &mut Rng::derive(&[seq_seed, tag::GNSS]),
    )?;
    let s_first = world.poses.first().map_or(0.0, |p| p.s);
    let s_last = world.poses.last().map_or(0.0, |p| p.s);
    let tiles = aerial::place_tiles(&world, &cfg.aerial, s_first, s_last, &mut Rng::derive(&[seq_seed, tag::TILES]));
    Ok(Prepared { name: sequence_name(k), world, origin, records, tiles, seq_seed })
}

/// Latitude of the origin (for the ground resolution).
pub(crate) fn origin_lat(cfg: &SynthConfig) -> Result<f64, SynthError> {
    let zone = magvlaq_geo::UtmZone::new(cfg.origin.zone, magvlaq_geo::Hemisphere::North)?;
    let ll = magvlaq_geo::utm_to_latlon(&magvlaq_geo::Utm {
        easting: cfg.origin.easting_m,
        northing: cfg.origin.northing_m,
        zone,
    })?;
    Ok(ll.lat)
}

#[derive(Serialize)]
struct SummaryFile<'a> {
    generator: &'static str,
    version: &'static str,
    seed: u64,
    layout: &'static str,
    ground_resolution_m_per_px: f64,
    sequences: &'a [SequenceSummary],
    config: &'a SynthConfig,
}

/// Writes `synth.json` (the marker that lets a later run replace this output).
pub(crate) fn write_summary(
    out: &Path,
    cfg: &SynthConfig,
    layout: &'static str,
    gsd: f64,
    sequences: &[SequenceSummary],
) -> Result<(), SynthError> {
    let file = SummaryFile {
        generator: "magvlaq-synth",
        version: env!("CARGO_PKG_VERSION"),
        seed: cfg.seed,
        layout,
        ground_resolution_m_per_px: gsd,
        sequences,
        config: cfg,
    };
    let json = serde_json::to_string_pretty(&file)?;
    write_atomic(&out.join(SUMMARY_FILE), json.as_bytes())
}

/// Generates the KITTI360-AG tree under `out`.
pub fn generate(cfg: &SynthConfig, out: &Path, progress: &dyn Fn(Progress)) -> Result<SynthSummary, SynthError> {
    cfg.validate()?;
    prepare_root(out)?;
    let rig = Rig::new(cfg);
    let pinhole = Pinhole::new(&cfg.camera);
    let mei = Mei::kitti360_scaled(cfg.camera.fisheye_size);
    let gsd = aerial::ground_resolution(origin_lat(cfg)?, cfg.aerial.zoom);
    progress(Progress { stage: Stage::World, sequence: 0, done: 0, total: 0 });
    let prepared: Vec<Prepared> = (0..cfg.sequences).map(|k| prepare(cfg, k)).collect::<Result<_, _>>()?;
    let total: usize = prepared.iter().map(|p| p.world.poses.len() + p.tiles.len()).sum();
    let mut done = 0usize;
    calib::write_all(&out.join(CALIB_DIR), &rig, &pinhole, &mei)?;
    let zone = magvlaq_geo::UtmZone::new(cfg.origin.zone, magvlaq_geo::Hemisphere::North)?;
    let mut summaries = Vec::with_capacity(prepared.len());
    for (k, seq) in prepared.iter().enumerate() {
        let first = frame_paths(out, &seq.name, 0);
        for p in [&first.velodyne, &first.oxts, &first.image00, &first.fisheye] {
            if let Some(dir) = p.parent() {
                mkdirs(dir)?;
            }
        }
        // Frames and tiles in chunks rendered in parallel (each item's files depend on its
        // own seeds only, so the output is the same on any number of threads); each item's
        // progress report comes once its chunk is written.
        let mut points_total = 0usize;
        let frames: Vec<usize> = (0..seq.world.poses.len()).collect();
        for chunk in frames.chunks(PARALLEL_CHUNK) {
            let counts: Vec<usize> = chunk
                .par_iter()
                .map(|&f| write_frame(cfg, out, seq, &rig, &pinhole, &mei, f))
                .collect::<Result<_, _>>()?;
            points_total += counts.iter().sum::<usize>();
            for _ in chunk {
                done += 1;
                progress(Progress { stage: Stage::Frames, sequence: k, done, total });
            }
        }
        let sat_dir = out.join(SATELLITE_DIR).join(&seq.name);
        let map_dir = out.join(ROADMAP_DIR).join(&seq.name);
        mkdirs(&sat_dir)?;
        mkdirs(&map_dir)?;
        for chunk in seq.tiles.chunks(PARALLEL_CHUNK) {
            chunk.par_iter().try_for_each(|tile| write_tile(cfg, seq, tile, gsd, zone, &sat_dir, &map_dir))?;
            for _ in chunk {
                done += 1;
                progress(Progress { stage: Stage::Tiles, sequence: k, done, total });
            }
        }
        summaries.push(SequenceSummary {
            name: seq.name.clone(),
            frames: seq.world.poses.len(),
            tiles: seq.tiles.len(),
            buildings: seq.world.buildings().len(),
            primitives: seq.world.bvh.prims.len(),
            mean_points: points_total as f64 / seq.world.poses.len().max(1) as f64,
            origin_easting: seq.origin[0],
            origin_northing: seq.origin[1],
            path_length_m: seq.world.poses.last().map_or(0.0, |p| p.s) - seq.world.poses.first().map_or(0.0, |p| p.s),
            nuscenes: None,
        });
    }
    write_summary(out, cfg, "kitti360-ag", gsd, &summaries)?;
    progress(Progress { stage: Stage::Done, sequence: cfg.sequences.saturating_sub(1), done, total });
    Ok(SynthSummary { root: out.to_path_buf(), ground_resolution_m_per_px: gsd, sequences: summaries })
}

/// Items rendered in parallel at a time.
const PARALLEL_CHUNK: usize = 16;

/// Renders and writes frame `f` of `seq` (LiDAR, oxts, camera 00, fisheye pair); returns
/// the number of LiDAR points written.
fn write_frame(
    cfg: &SynthConfig,
    out: &Path,
    seq: &Prepared,
    rig: &Rig,
    pinhole: &Pinhole,
    mei: &Mei,
    f: usize,
) -> Result<usize, SynthError> {
    let (pose, rec) = (&seq.world.poses[f], &seq.records[f]);
    let paths = frame_paths(out, &seq.name, f);
    let noise_key = hash_keys(&[seq.seed_for_frame(f)]);
    let raw = lidar::scan(&seq.world, &cfg.lidar, &rig.velodyne, pose, noise_key);
    let points = lidar::voxel_subsample(&raw, cfg.lidar.voxel_m);
    write_atomic(&paths.velodyne, &lidar::to_bin(&points))?;
    write_atomic(&paths.oxts, rec.line().as_bytes())?;
    let img = camera::render_pinhole(&seq.world, pinhole, &rig.cam00, pose);
    write_png(&paths.image00, &img, pinhole.width, pinhole.height)?;
    let left = camera::render_fisheye(&seq.world, mei, &rig.cam02, pose);
    let right = camera::render_fisheye(&seq.world, mei, &rig.cam03, pose);
    let side = mei.width as usize;
    let pair = camera::concat_side_by_side(&left, &right, side, mei.height as usize);
    write_png(&paths.fisheye, &pair, mei.width * 2, mei.height)?;
    Ok(points.len())
}

/// Renders and writes one tile's satellite and road-map images.
fn write_tile(
    cfg: &SynthConfig,
    seq: &Prepared,
    tile: &TileSpec,
    gsd: f64,
    zone: magvlaq_geo::UtmZone,
    sat_dir: &Path,
    map_dir: &Path,
) -> Result<(), SynthError> {
    let east = seq.origin[0] + tile.x;
    let north = seq.origin[1] + tile.y;
    let ll = magvlaq_geo::utm_to_latlon(&magvlaq_geo::Utm { easting: east, northing: north, zone })?;
    let name = format_tile_name(&tile_id(tile.index), east, north, ll.lat, ll.lon);
    let sat = aerial::render_satellite(&seq.world, &cfg.aerial, tile, gsd, hash_keys(&[seq.seq_seed, tag::SAT_NOISE]));
    write_png(&sat_dir.join(&name), &sat, cfg.aerial.tile_px, cfg.aerial.tile_px)?;
    let map = aerial::render_roadmap(&seq.world, &cfg.aerial, tile, gsd);
    write_png(&map_dir.join(&name), &map, cfg.aerial.tile_px, cfg.aerial.tile_px)
}

impl Prepared {
    fn seed_for_frame(&self, f: usize) -> u64 {
        hash_keys(&[self.seq_seed, tag::LIDAR_NOISE, f as u64])
    }
}
