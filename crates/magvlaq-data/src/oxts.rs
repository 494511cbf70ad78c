//! KITTI oxts pose files: the first line holds `lat lon alt roll pitch yaw ...`.

use std::path::Path;

use crate::error::{DataError, Result};

/// The fields a query needs from an oxts line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OxtsPose {
    pub lat: f64,
    pub lon: f64,
    pub alt: f64,
    /// Heading in radians (0 = east, counter-clockwise), when present.
    pub yaw: Option<f64>,
}

/// Parses the first line of an oxts file's text.
pub fn parse_oxts(path: &Path, text: &str) -> Result<OxtsPose> {
    let bad = |reason: String| DataError::BadPose { path: path.to_path_buf(), reason };
    let line = text.lines().next().ok_or_else(|| bad("file is empty".into()))?;
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.len() < 2 {
        return Err(bad(format!("first line has {} fields, need at least lat and lon", fields.len())));
    }
    let num = |i: usize, name: &str| -> Result<f64> {
        let v: f64 = fields[i].parse().map_err(|_| bad(format!("{name} {:?} is not a number", fields[i])))?;
        v.is_finite().then_some(v).ok_or_else(|| bad(format!("{name} is not finite")))
    };
    let lat = num(0, "lat")?;
    let lon = num(1, "lon")?;
    if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
        return Err(bad(format!("lat/lon ({lat}, {lon}) out of range")));
    }
    let alt = if fields.len() > 2 { num(2, "alt")? } else { 0.0 };
    let yaw = if fields.len() > 5 { Some(num(5, "yaw")?) } else { None };
    Ok(OxtsPose { lat, lon, alt, yaw })
}

/// Reads and parses an oxts file.
pub fn read_oxts(path: &Path) -> Result<OxtsPose> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_oxts(path, &text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn parses_a_kitti_line() {
        let p = PathBuf::from("0000000000.txt");
        let line =
            "48.985236962176 8.3933799002071 116.39 0.02 -0.01 1.25 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 4 10 5 5 5\n";
        let o = parse_oxts(&p, line).unwrap();
        assert_eq!((o.lat, o.lon, o.alt), (48.985236962176, 8.3933799002071, 116.39));
        assert_eq!(o.yaw, Some(1.25));
    }

    #[test]
    fn bad_lines_name_the_file() {
        let p = PathBuf::from("/seq/oxts/data/0000000007.txt");
        for (text, needle) in
            [("", "empty"), ("48.9", "at least lat"), ("x 8.3", "lat \"x\""), ("95 8", "out of range")]
        {
            let e = parse_oxts(&p, text).unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("0000000007.txt"), "{e}");
        }
    }
}
