//! Per-row metadata of an index: which tile a descriptor belongs to and where it is.

use magvlaq_geo::UtmZone;
use serde::{Deserialize, Serialize};

/// The UTM zone numbers.
const UTM_ZONES: std::ops::RangeInclusive<u8> = 1..=60;

/// One aerial tile of the index (row metadata, one JSON line each in `tiles-*.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileMeta {
    /// Unique within the index (e.g. `2013_05_28_drive_0000_sync/000123`).
    pub id: String,
    /// UTM easting, northing (metres) in `zone`.
    pub east: f64,
    pub north: f64,
    pub zone: UtmZone,
    pub lat: f64,
    pub lon: f64,
    /// The map types the descriptor fused, in the model's order.
    pub map_types: Vec<String>,
    /// The image file of each map type.
    pub sources: Vec<String>,
}

impl TileMeta {
    /// Why the row cannot be stored (or, read back, trusted), if anything: empty id,
    /// non-finite position, latitude or longitude out of range, a UTM zone outside 1..=60.
    pub(crate) fn problem(&self) -> Option<String> {
        if self.id.is_empty() {
            return Some("empty tile id".into());
        }
        if self.id.contains('\n') {
            return Some(format!("tile id {:?} contains a newline", self.id));
        }
        for (name, v) in [("east", self.east), ("north", self.north), ("lat", self.lat), ("lon", self.lon)] {
            if !v.is_finite() {
                return Some(format!("tile {:?}: {name} is not finite", self.id));
            }
        }
        if !(-90.0..=90.0).contains(&self.lat) || !(-180.0..=180.0).contains(&self.lon) {
            return Some(format!("tile {:?}: lat/lon ({}, {}) out of range", self.id, self.lat, self.lon));
        }
        if !UTM_ZONES.contains(&self.zone.number) {
            return Some(format!("tile {:?}: UTM zone {} is outside 1..=60", self.id, self.zone.number));
        }
        None
    }
}

/// Formats a zone as "32N" / "19S".
pub fn zone_label(zone: &UtmZone) -> String {
    let h = match zone.hemisphere {
        magvlaq_geo::Hemisphere::North => 'N',
        magvlaq_geo::Hemisphere::South => 'S',
    };
    format!("{}{h}", zone.number)
}
