//! Plain domain types shared by the readers.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use magvlaq_geo::UtmZone;
use serde::{Deserialize, Serialize};

use crate::error::DataError;

/// Which dataset layout a root holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetKind {
    Kitti360Ag,
    NuscenesAg,
}

impl FromStr for DatasetKind {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "kitti360-ag" | "kitti360" => Ok(Self::Kitti360Ag),
            "nuscenes-ag" | "nuscenes" => Ok(Self::NuscenesAg),
            other => Err(DataError::BadConfig(format!("unknown dataset {other:?} (kitti360-ag | nuscenes-ag)"))),
        }
    }
}

impl DatasetKind {
    /// Camera images of one query: KITTI360-AG's perspective camera, nuScenes-AG's six
    /// ([`crate::nuscenes::CAMERAS`]).
    pub fn cameras_per_query(&self) -> usize {
        match self {
            Self::Kitti360Ag => 1,
            Self::NuscenesAg => crate::nuscenes::CAMERAS.len(),
        }
    }
}

impl fmt::Display for DatasetKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(match self {
            Self::Kitti360Ag => "kitti360-ag",
            Self::NuscenesAg => "nuscenes-ag",
        })
    }
}

/// A split of a dataset. `Val` is carved from the end of each training part.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];
}

impl FromStr for Split {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Self::Train),
            "val" | "validation" => Ok(Self::Val),
            "test" => Ok(Self::Test),
            other => Err(DataError::BadConfig(format!("unknown split {other:?} (train | val | test)"))),
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(match self {
            Self::Train => "train",
            Self::Val => "val",
            Self::Test => "test",
        })
    }
}

/// Aerial map type of a tile image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapType {
    Satellite,
    Roadmap,
}

impl MapType {
    /// Folder-name suffix used by the released datasets.
    pub fn suffix(&self) -> &'static str {
        match self {
            Self::Satellite => "satellite",
            Self::Roadmap => "roadmap",
        }
    }
}

/// Which map types a dataset view loads: one of them or both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapSelection {
    Satellite,
    Roadmap,
    Both,
}

impl MapSelection {
    /// The map types in a fixed order (satellite first).
    pub fn types(&self) -> Vec<MapType> {
        match self {
            Self::Satellite => vec![MapType::Satellite],
            Self::Roadmap => vec![MapType::Roadmap],
            Self::Both => vec![MapType::Satellite, MapType::Roadmap],
        }
    }
}

impl FromStr for MapSelection {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "satellite" => Ok(Self::Satellite),
            "roadmap" | "road-map" => Ok(Self::Roadmap),
            "both" | "satellite_roadmap" => Ok(Self::Both),
            other => Err(DataError::BadConfig(format!("unknown map type {other:?} (satellite | roadmap | both)"))),
        }
    }
}

/// On-disk record of a LiDAR file: float32 values per point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PointFormat {
    /// x, y, z (KITTI360-AG `data_3d_voxel0.5`).
    Xyz,
    /// x, y, z, intensity (raw KITTI velodyne).
    Xyzi,
    /// x, y, z, intensity, ring (nuScenes LIDAR_TOP `.pcd.bin`).
    NuScenes5,
}

impl FromStr for PointFormat {
    type Err = DataError;
    /// `xyz`, `xyzi` or `nuscenes5` (any case, surrounding blanks ignored).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "xyz" => Ok(Self::Xyz),
            "xyzi" => Ok(Self::Xyzi),
            "nuscenes5" => Ok(Self::NuScenes5),
            other => Err(DataError::BadConfig(format!("unknown point format {other:?} (xyz | xyzi | nuscenes5)"))),
        }
    }
}

impl PointFormat {
    /// float32 values per point.
    pub fn floats(&self) -> usize {
        match self {
            Self::Xyz => 3,
            Self::Xyzi => 4,
            Self::NuScenes5 => 5,
        }
    }

    /// Bytes per point.
    pub fn record_bytes(&self) -> usize {
        self.floats() * std::mem::size_of::<f32>()
    }
}

/// One ground query of a split: where its files are and where it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryRecord {
    /// Sequence (KITTI-360 drive) or location (nuScenes) the query belongs to.
    pub sequence: String,
    /// Frame name (KITTI) or sample token (nuScenes).
    pub frame: String,
    pub lat: f64,
    pub lon: f64,
    /// UTM `[easting, northing]` in metres.
    pub utm: [f64; 2],
    pub zone: UtmZone,
    /// Camera images of this query, in the dataset's reference order.
    pub images: Vec<PathBuf>,
    /// The LiDAR file.
    pub lidar: PathBuf,
    pub point_format: PointFormat,
    /// The pose file (KITTI oxts) or the devkit table the pose came from.
    pub pose_source: PathBuf,
    /// KITTI360-AG's fisheye pair image of this frame (02 and 03 side by side), when the
    /// root has the fisheye folder: the points can be coloured from it
    /// ([`crate::lidar::colour::PointColours::FisheyePair`]).
    #[serde(default)]
    pub fisheye_pair: Option<PathBuf>,
    /// nuScenes-AG: each camera of `images` (same order) as its LiDAR scan sees it, so the
    /// points can be coloured from the six cameras; None for a camera whose
    /// calibrated_sensor has no `camera_intrinsic`. Empty for KITTI360-AG (its
    /// calibration is the root's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub camera_views: Vec<Option<crate::nuscenes_camera::PinholeView>>,
}

/// One aerial tile of a split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileRecord {
    pub sequence: String,
    /// File name without extension (the `@`-separated name).
    pub name: String,
    pub lat: f64,
    pub lon: f64,
    pub utm: [f64; 2],
    pub zone: UtmZone,
    /// One image per selected map type, in `MapSelection::types()` order.
    pub images: Vec<(MapType, PathBuf)>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kitti360::KittiCamera;

    /// Every name a user, a config or the service's form may give parses to one variant,
    /// serde's own name included; anything else is an error naming the choices.
    #[test]
    fn point_formats_and_cameras_parse_from_their_names() {
        for (name, want) in
            [("xyz", PointFormat::Xyz), (" XYZI ", PointFormat::Xyzi), ("nuscenes5", PointFormat::NuScenes5)]
        {
            assert_eq!(name.parse::<PointFormat>().expect("parses"), want);
            let serde_name = serde_json::to_string(&want).expect("json");
            assert_eq!(serde_name.trim_matches('"').parse::<PointFormat>().expect("serde's name"), want);
        }
        let e = "xyzrgb".parse::<PointFormat>().expect_err("unknown");
        assert!(e.to_string().contains("xyz | xyzi | nuscenes5"), "{e}");
        for (name, want) in
            [("image00", KittiCamera::Image00), ("00", KittiCamera::Image00), ("0203", KittiCamera::Fisheye0203)]
        {
            assert_eq!(name.parse::<KittiCamera>().expect("parses"), want);
        }
        assert!("fisheye".parse::<KittiCamera>().is_err());
    }
}
