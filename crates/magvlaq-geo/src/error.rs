use thiserror::Error;

/// Errors of the geographic layer.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GeoError {
    #[error("latitude {lat} is outside the UTM domain [-80, 84] degrees")]
    LatitudeOutOfRange { lat: f64 },
    #[error("longitude {lon} is outside [-180, 180] degrees")]
    LongitudeOutOfRange { lon: f64 },
    #[error("coordinate is not finite (lat/east {a}, lon/north {b})")]
    NotFinite { a: f64, b: f64 },
    #[error("UTM zone number {zone} is outside 1..=60")]
    BadZone { zone: u8 },
    #[error("UTM easting {easting} m is outside the valid band (100 km .. 900 km)")]
    EastingOutOfRange { easting: f64 },
    #[error("UTM northing {northing} m is outside [0, 10000 km]")]
    NorthingOutOfRange { northing: f64 },
    #[error("radius must be positive and finite, got {radius}")]
    BadRadius { radius: f64 },
    #[error(
        "mining radii are inconsistent: positives within {positive} m must not exceed negatives beyond {negative} m"
    )]
    BadMiningRadii { positive: f64, negative: f64 },
    #[error("kd-tree construction failed: {reason}")]
    KdTree { reason: String },
}
