//! Test-time ground truth: the database rows within a radius of each query's position.

use magvlaq_geo::{RadiusIndex, UtmZone};

use crate::error::{Result, RetrievalError};
use crate::store::DescriptorStore;

/// The protocol's test radius: a retrieved tile is correct within 25 m of the query.
pub const DEFAULT_TEST_RADIUS_M: f64 = 25.0;

fn check_radius(radius_m: f64) -> Result<()> {
    if radius_m.is_finite() && radius_m > 0.0 {
        Ok(())
    } else {
        Err(RetrievalError::BadRadius { radius: radius_m })
    }
}

fn check_len(what: &'static str, expected: usize, found: usize) -> Result<()> {
    if expected == found {
        Ok(())
    } else {
        Err(RetrievalError::CountMismatch { what, expected, found })
    }
}

/// For every query position (`[q]`, UTM metres) the database rows (`db_utm`, `[N]`)
/// within `radius_m` (inclusive), nearest first; `[q][variable]`. All positions must lie
/// in one UTM zone.
pub fn positives_within_radius(query_utm: &[[f64; 2]], db_utm: &[[f64; 2]], radius_m: f64) -> Result<Vec<Vec<usize>>> {
    check_radius(radius_m)?;
    let index = RadiusIndex::new(db_utm)?;
    Ok(index.radius_neighbours(query_utm, None, radius_m)?)
}

/// As [`positives_within_radius`] for mixed-zone data: one zone per query and per
/// database row; rows of another zone never match.
pub fn positives_within_radius_zoned(
    query_utm: &[[f64; 2]],
    query_zones: &[UtmZone],
    db_utm: &[[f64; 2]],
    db_zones: &[UtmZone],
    radius_m: f64,
) -> Result<Vec<Vec<usize>>> {
    check_radius(radius_m)?;
    check_len("query zones", query_utm.len(), query_zones.len())?;
    check_len("database zones", db_utm.len(), db_zones.len())?;
    let index = RadiusIndex::new_zoned(db_utm, db_zones)?;
    Ok(index.radius_neighbours(query_utm, Some(query_zones), radius_m)?)
}

/// Positives of the queries among the rows of `store`. `query_zones` must be given
/// exactly when the store is zoned.
pub fn positives_in_store(
    query_utm: &[[f64; 2]],
    query_zones: Option<&[UtmZone]>,
    store: &DescriptorStore,
    radius_m: f64,
) -> Result<Vec<Vec<usize>>> {
    match (query_zones, store.zones()) {
        (None, None) => positives_within_radius(query_utm, store.utm(), radius_m),
        (Some(qz), Some(dz)) => positives_within_radius_zoned(query_utm, qz, store.utm(), dz, radius_m),
        (Some(_), None) => Err(RetrievalError::ZoneMismatch { store: "has no", row: "queries have" }),
        (None, Some(_)) => Err(RetrievalError::ZoneMismatch { store: "has", row: "queries have none" }),
    }
}

#[cfg(test)]
mod tests {
    use magvlaq_geo::Hemisphere;

    use super::*;

    const E0: f64 = 455_000.0;
    const N0: f64 = 5_425_000.0;

    #[test]
    fn hand_picked_positions() {
        // Database tiles along a street, 10 m apart; the query sits at 12 m.
        let db: Vec<[f64; 2]> = (0..6).map(|i| [E0 + 10.0 * i as f64, N0]).collect();
        let q = vec![[E0 + 12.0, N0], [E0 + 12.0, N0 + 24.0], [E0 + 500.0, N0]];
        let got = positives_within_radius(&q, &db, DEFAULT_TEST_RADIUS_M).unwrap();
        // Distances 2, 8, 12, 18, 22, 28 m: nearest first, 28 m excluded.
        assert_eq!(got[0], vec![1, 2, 0, 3]);
        // 24 m north of the 12 m point: row 1 at hypot(2, 24) = 24.08 m; row 2 at
        // hypot(8, 24) = 25.30 m is out.
        assert_eq!(got[1], vec![1]);
        assert!(got[2].is_empty());
        let boundary = positives_within_radius(&[[E0 + 25.0, N0]], &[[E0, N0]], 25.0).unwrap();
        assert_eq!(boundary, vec![vec![0]], "radius is inclusive");
    }

    #[test]
    fn zones_and_errors() {
        let z48 = UtmZone::new(48, Hemisphere::North).unwrap();
        let z19 = UtmZone::new(19, Hemisphere::North).unwrap();
        let db = vec![[E0, N0], [E0, N0]];
        let got = positives_within_radius_zoned(&[[E0, N0]], &[z19], &db, &[z48, z19], 25.0).unwrap();
        assert_eq!(got, vec![vec![1]]);
        let e = positives_within_radius_zoned(&[[E0, N0]], &[], &db, &[z48, z19], 25.0).unwrap_err();
        assert!(matches!(e, RetrievalError::CountMismatch { what: "query zones", .. }));
        assert!(matches!(positives_within_radius(&[[E0, N0]], &db, 0.0), Err(RetrievalError::BadRadius { .. })));
        assert!(matches!(positives_within_radius(&[[f64::NAN, N0]], &db, 5.0), Err(RetrievalError::Geo(_))));

        let store =
            DescriptorStore::with_zones(1, vec![1.0, 1.0], vec!["a".into(), "b".into()], db, vec![z48, z19]).unwrap();
        assert_eq!(positives_in_store(&[[E0, N0]], Some(&[z48]), &store, 25.0).unwrap(), vec![vec![0]]);
        assert!(matches!(
            positives_in_store(&[[E0, N0]], None, &store, 25.0),
            Err(RetrievalError::ZoneMismatch { .. })
        ));
    }
}
