//! magvlaq-geo: the geographic floor of magvlaq.
//!
//! - [`utm`]: WGS84 latitude/longitude <-> UTM (Krüger series to sixth order, sub-millimetre
//!   inside a zone), zones, hemispheres and latitude bands.
//! - [`distance`]: metric distances (UTM plane, haversine, within-zone checks).
//! - [`radius`]: radius ground truth over a kd-tree: for every query the database rows
//!   within R metres, as the evaluation protocol needs.
//! - [`mining`]: train positives (within 10 m) and negatives (beyond 25 m) by position.
//!
//! No tensors live here.

pub mod distance;
pub mod error;
pub mod mining;
pub mod radius;
pub mod utm;

pub use distance::{haversine_m, planar_distance_m};
pub use error::GeoError;
pub use mining::{MiningRadii, PositionMiner};
pub use radius::RadiusIndex;
pub use utm::{latlon_to_utm, latlon_to_utm_in_zone, utm_to_latlon, Hemisphere, LatLon, Utm, UtmZone};
