//! KITTI360-AG (released as cmvpr.zip), read exactly as the AGPlace / MAG-VLAQ loaders do:
//!
//! ```text
//! <root>/data_3d_voxel0.5/<seq>/velodyne_points/data/<frame>.bin    float32 xyz
//! <root>/data_poses/<seq>/oxts/data/<frame>.txt                     lat lon ...
//! <root>/data_2d_raw_resize320/<seq>/image_00/data_rect/<frame>.png
//! <root>/data_2d_cat0203/<seq>/image_0203/data_rgb/<frame>.png
//! <root>/data_aerial_1_20_320_{satellite,roadmap}/<seq>/<id>@e@n@lat@lon.png
//! <root>/calibration/...
//! ```

use std::path::{Path, PathBuf};

use magvlaq_geo::{latlon_to_utm, latlon_to_utm_in_zone, UtmZone};
use serde::{Deserialize, Serialize};

use crate::calib::Kitti360Calib;
use crate::error::{DataError, Result};
use crate::fsutil::{list_dirs, list_files, require_dir};
use crate::oxts::{check_drive_span, read_oxts};
use crate::points::check_point_file;
use crate::split::SplitConfig;
use crate::tiles::parse_tile_name;
use crate::types::{MapSelection, MapType, PointFormat, QueryRecord, Split, TileRecord};

/// Folder names of the layout.
pub const LIDAR_DIR: &str = "data_3d_voxel0.5";
pub const LIDAR_SUBDIR: &str = "velodyne_points/data";
pub const POSES_DIR: &str = "data_poses";
pub const POSES_SUBDIR: &str = "oxts/data";
pub const IMAGE00_DIR: &str = "data_2d_raw_resize320";
pub const IMAGE00_SUBDIR: &str = "image_00/data_rect";
pub const FISHEYE_DIR: &str = "data_2d_cat0203";
pub const FISHEYE_SUBDIR: &str = "image_0203/data_rgb";
pub const CALIB_DIR: &str = "calibration";
/// Aerial tiles at scale 1, zoom 20, 320 px.
pub const AERIAL_PREFIX: &str = "data_aerial_1_20_320_";
/// The two aerial folders ([`AERIAL_PREFIX`] + the map type's suffix).
pub const SATELLITE_DIR: &str = "data_aerial_1_20_320_satellite";
pub const ROADMAP_DIR: &str = "data_aerial_1_20_320_roadmap";
/// Digits of a frame's file name (`0000000042.bin`).
pub const FRAME_DIGITS: usize = 10;

/// The file stem of frame `k` ([`FRAME_DIGITS`] digits).
pub fn frame_name(k: usize) -> String {
    format!("{k:0width$}", width = FRAME_DIGITS)
}
/// The sequences the paper uses (2013_05_28_drive_XXXX_sync).
pub const REFERENCE_SEQUENCES: [&str; 7] = ["0000", "0003", "0004", "0005", "0006", "0007", "0010"];

/// The full name of a KITTI-360 drive.
pub fn sequence_name(drive: &str) -> String {
    format!("2013_05_28_drive_{drive}_sync")
}

/// Which ground camera a query uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KittiCamera {
    /// The forward perspective camera 00 (the MAG-VLAQ default, `camnames: "00"`).
    Image00,
    /// The side fisheye pair 02 + 03, concatenated.
    Fisheye0203,
}

impl std::str::FromStr for KittiCamera {
    type Err = DataError;
    /// `image00` (or `00`) and `fisheye0203` (or `0203`).
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "image00" | "00" => Ok(Self::Image00),
            "fisheye0203" | "0203" => Ok(Self::Fisheye0203),
            other => Err(DataError::BadConfig(format!("unknown camera {other:?} (image00 | fisheye0203)"))),
        }
    }
}

/// Options of the KITTI360-AG reader.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KittiOptions {
    /// Sequences to read (`0003` or the full name); empty means the paper's seven
    /// ([`REFERENCE_SEQUENCES`], as the official code reads) among those found under
    /// `data_poses`.
    pub sequences: Vec<String>,
    /// With `sequences` empty: every sequence found under `data_poses`, not only the
    /// paper's seven.
    pub all_sequences: bool,
    pub camera: KittiCamera,
    pub point_format: PointFormat,
}

impl Default for KittiOptions {
    fn default() -> Self {
        Self {
            sequences: Vec::new(),
            all_sequences: false,
            camera: KittiCamera::Image00,
            point_format: PointFormat::Xyz,
        }
    }
}

/// Paths of one sequence's folders.
struct SeqDirs {
    lidar: PathBuf,
    poses: PathBuf,
    image00: PathBuf,
    fisheye: PathBuf,
}

fn seq_dirs(root: &Path, seq: &str) -> SeqDirs {
    SeqDirs {
        lidar: root.join(LIDAR_DIR).join(seq).join(LIDAR_SUBDIR),
        poses: root.join(POSES_DIR).join(seq).join(POSES_SUBDIR),
        image00: root.join(IMAGE00_DIR).join(seq).join(IMAGE00_SUBDIR),
        fisheye: root.join(FISHEYE_DIR).join(seq).join(FISHEYE_SUBDIR),
    }
}

/// The folder of one map type's tiles of a sequence.
pub fn aerial_dir(root: &Path, map: MapType, seq: &str) -> PathBuf {
    let top = match map {
        MapType::Satellite => SATELLITE_DIR,
        MapType::Roadmap => ROADMAP_DIR,
    };
    root.join(top).join(seq)
}

/// The sequences a reader uses and those found under `data_poses` that it leaves out
/// (not among the paper's seven, read only when named or with `all_sequences`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SequenceChoice {
    pub used: Vec<String>,
    pub skipped: Vec<String>,
}

/// Which sequences of `root` a reader with `opts` reads, and which it leaves out.
pub fn sequence_choice(root: &Path, opts: &KittiOptions) -> Result<SequenceChoice> {
    require_dir(root, "dataset root")?;
    if !opts.sequences.is_empty() {
        let used = opts.sequences.iter().map(|s| if s.len() == 4 { sequence_name(s) } else { s.clone() }).collect();
        return Ok(SequenceChoice { used, skipped: Vec::new() });
    }
    let found = list_dirs(&root.join(POSES_DIR), "KITTI360-AG poses (data_poses/<seq>/oxts/data)")?;
    if found.is_empty() {
        return Err(DataError::MissingDir {
            path: root.join(POSES_DIR).join("<sequence>"),
            hint: "no sequence folders found".into(),
        });
    }
    if opts.all_sequences {
        return Ok(SequenceChoice { used: found, skipped: Vec::new() });
    }
    let reference: Vec<String> = REFERENCE_SEQUENCES.iter().map(|d| sequence_name(d)).collect();
    let (used, skipped): (Vec<String>, Vec<String>) = found.into_iter().partition(|s| reference.contains(s));
    if used.is_empty() {
        return Err(DataError::BadConfig(format!(
            "{} holds none of the paper's KITTI360-AG sequences ({}), only {}: name them in \
             data.kitti.sequences or set data.kitti.all_sequences = true",
            root.join(POSES_DIR).display(),
            REFERENCE_SEQUENCES.join(", "),
            skipped.join(", ")
        )));
    }
    Ok(SequenceChoice { used, skipped })
}

/// Sorted frame names of a sequence, checked to have a LiDAR file, a pose and the
/// camera images; the counts of the folders must agree.
fn frames(seq: &str, d: &SeqDirs, camera: KittiCamera) -> Result<Vec<String>> {
    let lidar = list_files(&d.lidar, ".bin", "KITTI360-AG LiDAR folder")?;
    let poses = list_files(&d.poses, ".txt", "KITTI360-AG oxts folder")?;
    let primary_dir = match camera {
        KittiCamera::Image00 => &d.image00,
        KittiCamera::Fisheye0203 => &d.fisheye,
    };
    let primary = list_files(primary_dir, ".png", "KITTI360-AG camera folder")?;
    let stems =
        |v: &[String], ext: &str| -> Vec<String> { v.iter().map(|n| n.trim_end_matches(ext).to_string()).collect() };
    let names = stems(&primary, ".png");
    let mut others = vec![(stems(&lidar, ".bin"), &d.lidar, ".bin"), (stems(&poses, ".txt"), &d.poses, ".txt")];
    // The other camera folder, when present, must match too (the reference asserts it).
    let other_dir = match camera {
        KittiCamera::Image00 => &d.fisheye,
        KittiCamera::Fisheye0203 => &d.image00,
    };
    if other_dir.is_dir() {
        others.push((stems(&list_files(other_dir, ".png", "camera folder")?, ".png"), other_dir, ".png"));
    }
    for (other, dir, ext) in &others {
        if other.len() != names.len() {
            return Err(DataError::CountMismatch {
                sequence: seq.to_string(),
                detail: format!(
                    "{} holds {} files, {} holds {}",
                    primary_dir.display(),
                    names.len(),
                    dir.display(),
                    other.len()
                ),
            });
        }
        if let Some((a, _)) = names.iter().zip(other.iter()).find(|(a, b)| a != b) {
            return Err(DataError::MissingFile {
                path: dir.join(format!("{a}{ext}")),
                hint: format!("frame {a} of sequence {seq} has no file here"),
            });
        }
    }
    if names.is_empty() {
        return Err(DataError::EmptySplit {
            split: "all".into(),
            root: primary_dir.clone(),
            detail: format!("sequence {seq} has no frames"),
        });
    }
    Ok(names)
}

/// One split of a KITTI360-AG root as read: its queries and tiles, and the sequences
/// found under the root that the options left out.
#[derive(Debug, Clone)]
pub struct KittiSplit {
    pub queries: Vec<QueryRecord>,
    pub tiles: Vec<TileRecord>,
    pub skipped_sequences: Vec<String>,
}

/// Reads one split of a KITTI360-AG root. `zone` is decided by the first query.
pub fn read_split(
    root: &Path,
    split: Split,
    maps: MapSelection,
    split_cfg: &SplitConfig,
    opts: &KittiOptions,
) -> Result<KittiSplit> {
    split_cfg.validate()?;
    let mut queries = Vec::new();
    let mut tiles = Vec::new();
    let mut zone: Option<UtmZone> = None;
    let choice = sequence_choice(root, opts)?;
    for seq in choice.used {
        let d = seq_dirs(root, &seq);
        for dir in [&d.lidar, &d.poses] {
            require_dir(dir, &format!("sequence {seq}"))?;
        }
        let names = frames(&seq, &d, opts.camera)?;
        // `frames` checked the fisheye folder's frames against the others when it exists.
        let has_fisheye = d.fisheye.is_dir();
        let mut poses = Vec::new();
        for i in split_cfg.indices(names.len(), split) {
            let pose_path = d.poses.join(format!("{}.txt", names[i]));
            let pose = read_oxts(&pose_path)?;
            poses.push((i, pose_path, pose));
        }
        // A corrupt pose is blamed here, before it picks the zone the tiles are read in.
        check_drive_span(&poses.iter().map(|(_, p, o)| (p.clone(), *o)).collect::<Vec<_>>())?;
        for (i, pose_path, pose) in poses {
            let frame = &names[i];
            let z = match zone {
                Some(z) => z,
                None => {
                    let z = latlon_to_utm(pose.lat, pose.lon)
                        .map_err(|e| DataError::Geo { path: pose_path.clone(), source: e })?
                        .zone;
                    zone = Some(z);
                    z
                }
            };
            let u = latlon_to_utm_in_zone(pose.lat, pose.lon, z)
                .map_err(|e| DataError::Geo { path: pose_path.clone(), source: e })?;
            let lidar = d.lidar.join(format!("{frame}.bin"));
            check_point_file(&lidar, opts.point_format)?;
            let image = match opts.camera {
                KittiCamera::Image00 => d.image00.join(format!("{frame}.png")),
                KittiCamera::Fisheye0203 => d.fisheye.join(format!("{frame}.png")),
            };
            queries.push(QueryRecord {
                sequence: seq.clone(),
                frame: frame.clone(),
                lat: pose.lat,
                lon: pose.lon,
                utm: u.en(),
                zone: z,
                images: vec![image],
                lidar,
                point_format: opts.point_format,
                pose_source: pose_path,
                fisheye_pair: has_fisheye.then(|| d.fisheye.join(format!("{frame}.png"))),
                camera_views: Vec::new(),
            });
        }
        tiles.extend(read_tiles(root, &seq, split, maps, split_cfg, zone)?);
    }
    Ok(KittiSplit { queries, tiles, skipped_sequences: choice.skipped })
}

/// The tiles of one sequence and split. Names come from the first selected map type's
/// folder; every other selected type must hold the same names.
fn read_tiles(
    root: &Path,
    seq: &str,
    split: Split,
    maps: MapSelection,
    split_cfg: &SplitConfig,
    zone: Option<UtmZone>,
) -> Result<Vec<TileRecord>> {
    let types = maps.types();
    let first_dir = aerial_dir(root, types[0], seq);
    let names = list_files(&first_dir, ".png", "KITTI360-AG aerial tiles")?;
    for t in &types[1..] {
        let dir = aerial_dir(root, *t, seq);
        let other = list_files(&dir, ".png", "KITTI360-AG aerial tiles")?;
        if let Some(missing) = names.iter().find(|n| other.binary_search(n).is_err()) {
            return Err(DataError::MissingFile {
                path: dir.join(missing),
                hint: format!("tile present in {}", first_dir.display()),
            });
        }
        if other.len() != names.len() {
            return Err(DataError::CountMismatch {
                sequence: seq.to_string(),
                detail: format!(
                    "{} holds {} tiles, {} holds {}",
                    first_dir.display(),
                    names.len(),
                    dir.display(),
                    other.len()
                ),
            });
        }
    }
    // Every name is parsed, not only the split's: a malformed tile is reported wherever it is.
    let parsed: Vec<_> = names.iter().map(|n| parse_tile_name(&first_dir.join(n), zone)).collect::<Result<_>>()?;
    let mut out = Vec::new();
    for i in split_cfg.indices(names.len(), split) {
        let (name, t) = (&names[i], parsed[i]);
        let path = first_dir.join(name);
        let z = match zone {
            Some(z) => z,
            None => latlon_to_utm(t.lat, t.lon).map_err(|e| DataError::Geo { path: path.clone(), source: e })?.zone,
        };
        out.push(TileRecord {
            sequence: seq.to_string(),
            name: name.trim_end_matches(".png").to_string(),
            lat: t.lat,
            lon: t.lon,
            utm: [t.east, t.north],
            zone: z,
            images: types.iter().map(|m| (*m, aerial_dir(root, *m, seq).join(name))).collect(),
        });
    }
    Ok(out)
}

/// The calibration of a root, when its folder exists.
pub fn read_calibration(root: &Path) -> Result<Option<Kitti360Calib>> {
    let dir = root.join(CALIB_DIR);
    if dir.is_dir() {
        Kitti360Calib::read(&dir).map(Some)
    } else {
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folder_names_follow_the_layout() {
        for (map, dir) in [(MapType::Satellite, SATELLITE_DIR), (MapType::Roadmap, ROADMAP_DIR)] {
            assert_eq!(dir, format!("{AERIAL_PREFIX}{}", map.suffix()));
            assert_eq!(aerial_dir(Path::new("/r"), map, "s"), Path::new("/r").join(dir).join("s"));
        }
        assert_eq!(frame_name(42), "0000000042");
        assert_eq!(sequence_name("0003"), "2013_05_28_drive_0003_sync");
    }
}
