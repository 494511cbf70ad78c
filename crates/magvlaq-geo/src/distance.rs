//! Metric distances.

use crate::utm::{LatLon, Utm};

/// Mean Earth radius (IUGG) in metres, for haversine distances.
pub const EARTH_MEAN_RADIUS_M: f64 = 6_371_008.8;

/// Euclidean distance in the UTM plane, in metres: `[e, n]` pairs of one zone.
pub fn planar_distance_m(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Distance between two UTM positions; `None` when they lie in different zones, where a
/// planar distance means nothing (the caller decides: for retrieval such a pair is never
/// a positive).
pub fn utm_distance_m(a: &Utm, b: &Utm) -> Option<f64> {
    (a.zone == b.zone).then(|| planar_distance_m(a.en(), b.en()))
}

/// Great-circle distance on the mean sphere, in metres (0.5% accuracy: enough to sanity
/// check a pose, not to build ground truth, which uses UTM).
pub fn haversine_m(a: LatLon, b: LatLon) -> f64 {
    let (p1, p2) = (a.lat.to_radians(), b.lat.to_radians());
    let dp = p2 - p1;
    let dl = (b.lon - a.lon).to_radians();
    let h = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    2.0 * EARTH_MEAN_RADIUS_M * h.sqrt().min(1.0).asin()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::utm::latlon_to_utm;

    #[test]
    fn planar_is_pythagoras() {
        assert_eq!(planar_distance_m([0.0, 0.0], [3.0, 4.0]), 5.0);
    }

    #[test]
    fn haversine_agrees_with_utm_over_a_kilometre() {
        let a = LatLon { lat: 49.0, lon: 8.4 };
        let b = LatLon { lat: 49.006, lon: 8.409 };
        let ua = latlon_to_utm(a.lat, a.lon).unwrap();
        let ub = latlon_to_utm(b.lat, b.lon).unwrap();
        let d_utm = utm_distance_m(&ua, &ub).unwrap();
        let d_h = haversine_m(a, b);
        // UTM scale near the zone centre is ~0.9996..1.0; the sphere is within ~0.5%.
        assert!((d_utm - d_h).abs() / d_h < 5e-3, "{d_utm} vs {d_h}");
        // One degree of latitude is ~111.2 km on the mean sphere.
        let one_deg = haversine_m(LatLon { lat: 0.0, lon: 0.0 }, LatLon { lat: 1.0, lon: 0.0 });
        assert!((one_deg - 111_195.0).abs() < 10.0);
    }

    #[test]
    fn different_zones_have_no_planar_distance() {
        let a = latlon_to_utm(1.29, 103.78).unwrap();
        let b = latlon_to_utm(42.33, -71.05).unwrap();
        assert!(utm_distance_m(&a, &b).is_none());
    }
}
