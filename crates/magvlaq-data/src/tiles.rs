//! Aerial tile names: `<id>@<east>@<north>@<lat>@<lon>.png` (fields [1:3] are UTM east,
//! north; [3:5] lat, lon; as the AGPlace / MAG-VLAQ loaders split them).

use std::path::Path;

use magvlaq_geo::{latlon_to_utm_in_zone, UtmZone};

use crate::error::{DataError, Result};

/// The separator of tile-name fields.
pub const TILE_FIELD_SEPARATOR: char = '@';
/// Largest accepted disagreement between a name's east/north and its lat/lon, in metres.
/// Beyond the 25 m test radius the ground truth would be meaningless.
pub const MAX_NAME_DISAGREEMENT_M: f64 = 25.0;

/// A parsed tile name.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileName {
    pub east: f64,
    pub north: f64,
    pub lat: f64,
    pub lon: f64,
}

/// Parses a tile file name (with or without the `.png` extension). `zone`, when given,
/// is the zone east/north are expressed in; they must agree with lat/lon.
pub fn parse_tile_name(path: &Path, zone: Option<UtmZone>) -> Result<TileName> {
    let bad = |reason: String| DataError::BadTileName { path: path.to_path_buf(), reason };
    let stem = path.file_stem().and_then(|s| s.to_str()).ok_or_else(|| bad("file name is not UTF-8".into()))?;
    let fields: Vec<&str> = stem.split(TILE_FIELD_SEPARATOR).collect();
    if fields.len() < 5 {
        return Err(bad(format!("{} '@'-separated fields, need at least 5", fields.len())));
    }
    let num = |i: usize, what: &str| -> Result<f64> {
        let v: f64 =
            fields[i].parse().map_err(|_| bad(format!("field {i} ({what}) {:?} is not a number", fields[i])))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(bad(format!("field {i} ({what}) is not finite")))
        }
    };
    let t = TileName { east: num(1, "east")?, north: num(2, "north")?, lat: num(3, "lat")?, lon: num(4, "lon")? };
    if let Some(zone) = zone {
        let u = latlon_to_utm_in_zone(t.lat, t.lon, zone).map_err(|e| bad(format!("lat/lon: {e}")))?;
        let d = (u.easting - t.east).hypot(u.northing - t.north);
        if d > MAX_NAME_DISAGREEMENT_M {
            return Err(bad(format!(
                "east/north ({}, {}) and lat/lon ({}, {}) disagree by {d:.1} m in UTM zone {}",
                t.east, t.north, t.lat, t.lon, zone.number
            )));
        }
    }
    Ok(t)
}

/// Digits of the zero-padded running index that names of written tiles start with.
pub const TILE_INDEX_DIGITS: usize = 7;

/// Formats a tile name as the datasets do (used by writers and tests): east/north in mm,
/// lat/lon to 1e-10 degrees (about 10 micrometres).
pub fn format_tile_name(id: &str, east: f64, north: f64, lat: f64, lon: f64) -> String {
    format!("{id}@{east:.3}@{north:.3}@{lat:.10}@{lon:.10}.png")
}

/// The id field of the `index`-th tile a writer names ([`TILE_INDEX_DIGITS`] digits).
pub fn tile_id(index: usize) -> String {
    format!("{index:0width$}", width = TILE_INDEX_DIGITS)
}

/// The running index in a tile name's id field (None when the field is not a number).
pub fn tile_index(path: &Path) -> Option<usize> {
    path.file_stem()?.to_str()?.split(TILE_FIELD_SEPARATOR).next()?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use magvlaq_geo::{latlon_to_utm, Hemisphere};
    use std::path::PathBuf;

    #[test]
    fn round_trip_and_checks() {
        let u = latlon_to_utm(48.98, 8.39).unwrap();
        let name = format_tile_name(&tile_id(12), u.easting, u.northing, 48.98, 8.39);
        assert!(name.starts_with("0000012@") && name.ends_with("@48.9800000000@8.3900000000.png"), "{name}");
        let t = parse_tile_name(&PathBuf::from(&name), Some(u.zone)).unwrap();
        assert_eq!(tile_index(&PathBuf::from(&name)), Some(12));
        assert!((t.east - u.easting).abs() < 1e-3 && (t.lat - 48.98).abs() < 1e-9);
        // An empty id field, as in `@e@n@lat@lon.png`, is fine.
        let name = format!("@{}@{}@48.98@8.39.png", u.easting, u.northing);
        assert!(parse_tile_name(&PathBuf::from(name), Some(u.zone)).is_ok());
    }

    #[test]
    fn malformed_names_are_errors_naming_the_file() {
        let z = UtmZone::new(32, Hemisphere::North).unwrap();
        for (name, needle) in [
            ("tile.png", "need at least 5"),
            ("0@abc@5425000@48.98@8.39.png", "field 1 (east)"),
            ("0@455000@5425000@48.98@nan.png", "not finite"),
            ("0@455000@5425000@49.98@8.39.png", "disagree"),
        ] {
            let err = parse_tile_name(&PathBuf::from(format!("/d/{name}")), Some(z)).unwrap_err().to_string();
            assert!(err.contains(needle) && err.contains(name), "{err}");
        }
    }
}
