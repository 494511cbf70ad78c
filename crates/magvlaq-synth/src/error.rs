//! The error type of the generator.

use std::path::PathBuf;

/// Everything that can go wrong while generating or previewing a synthetic world.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A configuration value is out of its valid range.
    #[error("invalid config: {field} = {value} ({reason})")]
    BadConfig { field: &'static str, value: String, reason: &'static str },
    /// The road network could not host a route of the requested length.
    #[error("could not plan a route of {needed_m:.0} m (got {got_m:.0} m)")]
    Route { needed_m: f64, got_m: f64 },
    /// A file or directory operation failed.
    #[error("io error at {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Encoding or decoding an image failed.
    #[error("image error at {path}: {source}")]
    Image { path: PathBuf, source: image::ImageError },
    /// Serialising the summary failed.
    #[error("json error: {0}")]
    Json(#[from] serde_json::Error),
    /// Writing through the dataset layout (magvlaq-data) failed.
    #[error("{0}")]
    Data(#[from] magvlaq_data::DataError),
    /// A coordinate conversion failed.
    #[error("geo error: {0}")]
    Geo(#[from] magvlaq_geo::GeoError),
    /// A generated tree does not have the expected structure (preview reader).
    #[error("layout error at {path}: {reason}")]
    Layout { path: PathBuf, reason: String },
}

impl SynthError {
    /// Wraps an io error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
}
