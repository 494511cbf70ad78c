//! What a localisation takes and gives: a decoded ground query, the JSON answer, and the
//! errors, split into the caller's fault (bad input) and ours.

use magvlaq_data::imageio::RgbImage;
use magvlaq_data::points::decode_points;
use magvlaq_data::types::PointFormat;
use serde::{Deserialize, Serialize};

/// A ground query: one or more camera images (placed side by side, as the datasets
/// concatenate a fisheye pair) and an optional LiDAR scan. Either may be missing (a
/// failed sensor), not both.
#[derive(Debug, Clone, Default)]
pub struct QueryInput {
    pub images: Vec<RgbImage>,
    /// `[N][3]` sensor-frame points, metres.
    pub points: Option<Vec<[f32; 3]>>,
    /// Vehicle heading (rad, east = 0, counter-clockwise): needed with the scan by a model
    /// that reads north-up scans (`lidar.north_up`), ignored otherwise.
    pub heading: Option<f64>,
}

impl QueryInput {
    /// Decodes encoded images (PNG or JPEG bytes, `name` used in errors) and a point
    /// buffer of the given format.
    pub fn decode(
        images: &[(String, Vec<u8>)],
        points: Option<(&str, &[u8], PointFormat)>,
    ) -> Result<Self, LocalizeError> {
        let mut out = QueryInput::default();
        for (name, bytes) in images {
            let img = image::load_from_memory(bytes)
                .map_err(|e| LocalizeError::bad(name, format!("not a readable PNG/JPEG image: {e}")))?;
            out.images.push(img.to_rgb8());
        }
        if let Some((name, bytes, format)) = points {
            let cloud = decode_points(std::path::Path::new(name), bytes, format)
                .map_err(|e| LocalizeError::bad(name, e.to_string()))?;
            if cloud.is_empty() {
                return Err(LocalizeError::bad(name, "the scan has no points"));
            }
            out.points = Some(cloud.xyz);
        }
        out.check()?;
        Ok(out)
    }

    /// Refuses a query with neither sensor, or an empty image.
    pub fn check(&self) -> Result<(), LocalizeError> {
        if self.images.is_empty() && self.points.is_none() {
            return Err(LocalizeError::bad("query", "neither an image nor a LiDAR scan was given"));
        }
        if let Some(i) = self.images.iter().position(|im| im.width() == 0 || im.height() == 0) {
            return Err(LocalizeError::bad(&format!("image {i}"), "the image is empty"));
        }
        if self.points.as_ref().is_some_and(|p| p.is_empty()) {
            return Err(LocalizeError::bad("points", "the scan has no points"));
        }
        if let Some(h) = self.heading.filter(|h| !h.is_finite()) {
            return Err(LocalizeError::bad("heading", format!("{h} is not a finite angle in radians")));
        }
        Ok(())
    }
}

/// One retrieved tile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hit {
    /// 1-based rank.
    pub rank: usize,
    /// Row of the index.
    pub row: usize,
    pub id: String,
    pub east: f64,
    pub north: f64,
    /// UTM zone, e.g. "32N".
    pub zone: String,
    pub lat: f64,
    pub lon: f64,
    /// Squared L2 distance between the query's and the tile's descriptors.
    pub distance: f32,
}

/// Where the vehicle is estimated to be.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionEstimate {
    pub east: f64,
    pub north: f64,
    pub zone: String,
    pub lat: f64,
    pub lon: f64,
    /// Hits that voted (the top-1 and the hits within the consensus radius of it).
    pub support: usize,
    /// Weighted RMS distance of the voting tiles from the estimate, metres.
    pub spread_m: f64,
}

/// Milliseconds spent per stage.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timing {
    pub embed_ms: f64,
    pub search_ms: f64,
}

/// The answer to one query (`magvlaq localize --json`, `POST /localize`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localization {
    pub estimate: PositionEstimate,
    /// Best first.
    pub hits: Vec<Hit>,
    /// "exact" or "hnsw".
    pub search: String,
    /// Which sensors the query had.
    pub camera: bool,
    pub lidar: bool,
    pub timing: Timing,
}

/// Why a localisation failed.
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    /// The caller's input is unusable (HTTP 400).
    #[error("{what}: {reason}")]
    BadInput { what: String, reason: String },
    /// The model, the index or the search failed (HTTP 500).
    #[error("{0}")]
    Internal(String),
}

impl LocalizeError {
    pub fn bad(what: &str, reason: impl Into<String>) -> Self {
        Self::BadInput { what: what.to_string(), reason: reason.into() }
    }

    /// Whether the caller is at fault.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::BadInput { .. })
    }
}
