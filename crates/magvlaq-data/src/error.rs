use std::path::PathBuf;

use thiserror::Error;

/// Errors of the dataset layer. Every variant names the file or folder at fault.
#[derive(Debug, Error)]
pub enum DataError {
    #[error("missing folder {path}: {hint}")]
    MissingDir { path: PathBuf, hint: String },
    #[error("missing file {path}: {hint}")]
    MissingFile { path: PathBuf, hint: String },
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("count mismatch in sequence {sequence}: {detail}")]
    CountMismatch { sequence: String, detail: String },
    #[error("malformed tile name {path}: {reason} (expected <id>@<east>@<north>@<lat>@<lon>.png)")]
    BadTileName { path: PathBuf, reason: String },
    #[error("truncated point file {path}: {len} bytes is not a multiple of the {record}-byte record ({floats} float32 per point)")]
    TruncatedPoints { path: PathBuf, len: u64, record: usize, floats: usize },
    #[error("point file {path} holds no points (0 bytes): an empty or never-written scan")]
    EmptyPoints { path: PathBuf },
    #[error("point file {path} holds a non-finite coordinate at point {index}")]
    NonFinitePoint { path: PathBuf, index: usize },
    #[error("point file {path}: point {index} lies {distance} m from the sensor on one axis, beyond the {limit} m any LiDAR sees (wrong units or a corrupt file?)")]
    PointOutOfRange { path: PathBuf, index: usize, distance: f32, limit: f32 },
    #[error("unreadable image {path}: {reason}")]
    BadImage { path: PathBuf, reason: String },
    #[error("malformed pose file {path}: {reason}")]
    BadPose { path: PathBuf, reason: String },
    #[error("malformed calibration file {path}: {reason}")]
    BadCalibration { path: PathBuf, reason: String },
    #[error("malformed table {path}: {reason}")]
    BadTable { path: PathBuf, reason: String },
    #[error("empty {split} split in {root}: {detail}")]
    EmptySplit { split: String, root: PathBuf, detail: String },
    #[error("bad dataset configuration: {0}")]
    BadConfig(String),
    #[error("geo error for {path}: {source}")]
    Geo { path: PathBuf, source: magvlaq_geo::GeoError },
}

impl From<magvlaq_io::Error> for DataError {
    fn from(e: magvlaq_io::Error) -> Self {
        Self::Write { path: e.path, source: e.source }
    }
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, DataError>;
