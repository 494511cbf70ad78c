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

/// Farthest a pose of one drive may lie from the drive's median position, metres: a
/// KITTI-360 sequence spans a few kilometres; a pose beyond this is corrupt, and would
/// otherwise pick the wrong UTM zone and make every tile name look wrong.
pub const MAX_DRIVE_SPAN_M: f64 = 100_000.0;
/// Metres per degree of latitude (and of longitude at the equator), for distance checks.
const METRES_PER_DEGREE: f64 = 111_320.0;

/// Refuses a pose that lies more than [`MAX_DRIVE_SPAN_M`] from the median latitude and
/// longitude of its drive's `poses`, naming its file.
pub fn check_drive_span(poses: &[(std::path::PathBuf, OxtsPose)]) -> Result<()> {
    if poses.is_empty() {
        return Ok(());
    }
    let median = |f: fn(&OxtsPose) -> f64| {
        let mut v: Vec<f64> = poses.iter().map(|(_, p)| f(p)).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (lat0, lon0) = (median(|p| p.lat), median(|p| p.lon));
    for (path, p) in poses {
        let dn = (p.lat - lat0) * METRES_PER_DEGREE;
        let mut dlon = (p.lon - lon0).abs();
        if dlon > 180.0 {
            dlon = 360.0 - dlon;
        }
        let de = dlon * METRES_PER_DEGREE * lat0.to_radians().cos();
        let d = dn.hypot(de);
        if d > MAX_DRIVE_SPAN_M {
            return Err(DataError::BadPose {
                path: path.clone(),
                reason: format!(
                    "lat/lon ({}, {}) lies {:.0} km from the drive's median position ({lat0}, {lon0}); \
                     a drive spans at most {:.0} km (a corrupt pose?)",
                    p.lat,
                    p.lon,
                    d / 1e3,
                    MAX_DRIVE_SPAN_M / 1e3
                ),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn a_pose_far_from_its_drive_is_named() {
        let pose = |lat: f64, lon: f64| OxtsPose { lat, lon, alt: 0.0, yaw: None };
        let mut poses: Vec<(PathBuf, OxtsPose)> =
            (0..5).map(|i| (PathBuf::from(format!("{i:010}.txt")), pose(48.98 + 1e-4 * i as f64, 8.39))).collect();
        assert!(check_drive_span(&poses).is_ok());
        // The first pose of the drive is the corrupt one (it used to pick the UTM zone, and
        // the tiles were blamed): it is named, the others pass.
        poses[0].1 = pose(30.0, 8.39);
        let e = check_drive_span(&poses).unwrap_err().to_string();
        assert!(e.contains("0000000000.txt") && e.contains("km from the drive's median"), "{e}");
        // About 80 km east: still one drive.
        poses[0].1 = pose(48.98, 9.48);
        assert!(check_drive_span(&poses).is_ok());
        assert!(check_drive_span(&[]).is_ok());
    }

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
