//! Radius ground truth over a kd-tree: for each query, the database rows within R metres.
//!
//! Positions are UTM `[easting, northing]` in metres. A database may span several UTM
//! zones (nuScenes-AG mixes Singapore 48N and Boston 19T in one test index): each zone
//! gets its own tree, and a query only matches rows of its own zone.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::distance::planar_distance_m;
use crate::error::GeoError;
use crate::utm::UtmZone;

/// One zone's tree and the global row of each of its items.
struct ZoneTree {
    zone: Option<UtmZone>,
    tree: Option<ImmutableKdTree<f64, 2>>,
    rows: Vec<usize>,
    points: Vec<[f64; 2]>,
}

/// A neighbour found by a radius query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Row in the database the index was built from.
    pub row: usize,
    /// Planar distance in metres.
    pub distance_m: f64,
}

/// kd-tree index over database positions.
pub struct RadiusIndex {
    zones: Vec<ZoneTree>,
    len: usize,
}

impl std::fmt::Debug for RadiusIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RadiusIndex").field("len", &self.len).field("zones", &self.zones.len()).finish()
    }
}

fn check_radius(radius: f64) -> Result<(), GeoError> {
    if radius.is_finite() && radius > 0.0 {
        Ok(())
    } else {
        Err(GeoError::BadRadius { radius })
    }
}

fn build_tree(points: &[[f64; 2]]) -> Result<Option<ImmutableKdTree<f64, 2>>, GeoError> {
    if points.is_empty() {
        return Ok(None);
    }
    if let Some(p) = points.iter().find(|p| !p[0].is_finite() || !p[1].is_finite()) {
        return Err(GeoError::NotFinite { a: p[0], b: p[1] });
    }
    ImmutableKdTree::new_from_slice(points).map(Some).map_err(|e| GeoError::KdTree { reason: format!("{e:?}") })
}

impl RadiusIndex {
    /// Index positions that all lie in one UTM zone (KITTI360-AG, the synthetic world).
    pub fn new(points: &[[f64; 2]]) -> Result<Self, GeoError> {
        let tree = build_tree(points)?;
        Ok(Self {
            zones: vec![ZoneTree { zone: None, tree, rows: (0..points.len()).collect(), points: points.to_vec() }],
            len: points.len(),
        })
    }

    /// Index positions with their zones; rows of different zones never match.
    pub fn new_zoned(points: &[[f64; 2]], zones: &[UtmZone]) -> Result<Self, GeoError> {
        assert_eq!(points.len(), zones.len(), "one zone per point");
        let mut distinct: Vec<UtmZone> = Vec::new();
        for z in zones {
            if !distinct.contains(z) {
                distinct.push(*z);
            }
        }
        let mut out = Vec::with_capacity(distinct.len());
        for z in distinct {
            let rows: Vec<usize> = (0..points.len()).filter(|&i| zones[i] == z).collect();
            let pts: Vec<[f64; 2]> = rows.iter().map(|&i| points[i]).collect();
            out.push(ZoneTree { zone: Some(z), tree: build_tree(&pts)?, rows, points: pts });
        }
        Ok(Self { zones: out, len: points.len() })
    }

    /// Number of indexed rows.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index holds no rows.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn trees_for(&self, zone: Option<UtmZone>) -> impl Iterator<Item = &ZoneTree> {
        self.zones.iter().filter(move |t| match (t.zone, zone) {
            (None, _) | (_, None) => true,
            (Some(a), Some(b)) => a == b,
        })
    }

    /// Rows within `radius` metres (inclusive, as scikit-learn's `radius_neighbors`),
    /// sorted by distance, ties by row. `zone` restricts a zoned index to one zone.
    pub fn within(&self, point: [f64; 2], zone: Option<UtmZone>, radius: f64) -> Result<Vec<Neighbour>, GeoError> {
        check_radius(radius)?;
        if !point[0].is_finite() || !point[1].is_finite() {
            return Err(GeoError::NotFinite { a: point[0], b: point[1] });
        }
        let mut out = Vec::new();
        for t in self.trees_for(zone) {
            let Some(tree) = &t.tree else { continue };
            // Ask the tree for a slightly larger radius, then decide exactly in f64.
            let r2 = (radius * (1.0 + 1e-9)).powi(2);
            let found = tree.query(&point).within::<SquaredEuclidean<f64>>(r2).execute();
            for hit in found {
                let local = hit.item as usize;
                let d = planar_distance_m(point, t.points[local]);
                if d <= radius {
                    out.push(Neighbour { row: t.rows[local], distance_m: d });
                }
            }
        }
        out.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m).then(a.row.cmp(&b.row)));
        Ok(out)
    }

    /// The nearest row and its distance (`None` for an empty index or zone).
    pub fn nearest(&self, point: [f64; 2], zone: Option<UtmZone>) -> Option<Neighbour> {
        let mut best: Option<Neighbour> = None;
        for t in self.trees_for(zone) {
            let Some(tree) = &t.tree else { continue };
            let hit = tree.query(&point).nearest_one::<SquaredEuclidean<f64>>().execute();
            let local = hit.item as usize;
            let cand = Neighbour { row: t.rows[local], distance_m: planar_distance_m(point, t.points[local]) };
            if best.is_none_or(|b| (cand.distance_m, cand.row) < (b.distance_m, b.row)) {
                best = Some(cand);
            }
        }
        best
    }

    /// For every query, the rows within `radius` metres (sorted by distance), in parallel.
    /// `zones`, when given, holds one zone per query.
    pub fn radius_neighbours(
        &self,
        queries: &[[f64; 2]],
        zones: Option<&[UtmZone]>,
        radius: f64,
    ) -> Result<Vec<Vec<usize>>, GeoError> {
        check_radius(radius)?;
        if let Some(z) = zones {
            assert_eq!(z.len(), queries.len(), "one zone per query");
        }
        queries
            .par_iter()
            .enumerate()
            .map(|(i, q)| {
                let zone = zones.map(|z| z[i]);
                Ok(self.within(*q, zone, radius)?.into_iter().map(|n| n.row).collect())
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::utm::Hemisphere;

    /// Deterministic pseudo-random positions (xorshift), no dependency needed.
    fn points(n: usize, seed: u64, extent: f64) -> Vec<[f64; 2]> {
        let mut s = seed;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n).map(|_| [455_000.0 + next() * extent, 5_425_000.0 + next() * extent]).collect()
    }

    fn brute(db: &[[f64; 2]], q: [f64; 2], r: f64) -> Vec<usize> {
        let mut v: Vec<(f64, usize)> =
            db.iter().enumerate().map(|(i, p)| (planar_distance_m(q, *p), i)).filter(|(d, _)| *d <= r).collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        v.into_iter().map(|(_, i)| i).collect()
    }

    #[test]
    fn matches_brute_force() {
        let db = points(3000, 7, 2000.0);
        let qs = points(200, 99, 2000.0);
        let idx = RadiusIndex::new(&db).unwrap();
        for r in [10.0, 25.0, 80.0] {
            let got = idx.radius_neighbours(&qs, None, r).unwrap();
            for (q, g) in qs.iter().zip(&got) {
                assert_eq!(g, &brute(&db, *q, r));
            }
        }
    }

    #[test]
    fn boundary_is_inclusive_and_duplicates_are_kept() {
        let db = vec![[0.0, 0.0], [25.0, 0.0], [25.0, 0.0], [25.000001, 0.0]];
        let idx = RadiusIndex::new(&db).unwrap();
        let got: Vec<usize> = idx.within([0.0, 0.0], None, 25.0).unwrap().iter().map(|n| n.row).collect();
        assert_eq!(got, vec![0, 1, 2]);
    }

    #[test]
    fn zones_never_mix() {
        let z48 = UtmZone::new(48, Hemisphere::North).unwrap();
        let z19 = UtmZone::new(19, Hemisphere::North).unwrap();
        let db = vec![[1000.0, 1000.0], [1000.0, 1000.0], [1005.0, 1000.0]];
        let idx = RadiusIndex::new_zoned(&db, &[z48, z19, z48]).unwrap();
        let got = idx.radius_neighbours(&[[1000.0, 1000.0]], Some(&[z19]), 10.0).unwrap();
        assert_eq!(got, vec![vec![1]]);
        let got = idx.radius_neighbours(&[[1000.0, 1000.0]], Some(&[z48]), 10.0).unwrap();
        assert_eq!(got, vec![vec![0, 2]]);
        assert_eq!(idx.nearest([1004.0, 1000.0], Some(z19)).unwrap().row, 1);
    }

    #[test]
    fn empty_and_bad_inputs() {
        let idx = RadiusIndex::new(&[]).unwrap();
        assert!(idx.is_empty());
        assert_eq!(idx.radius_neighbours(&[[0.0, 0.0]], None, 5.0).unwrap(), vec![Vec::<usize>::new()]);
        assert!(idx.nearest([0.0, 0.0], None).is_none());
        assert!(matches!(idx.within([0.0, 0.0], None, -1.0), Err(GeoError::BadRadius { .. })));
        assert!(matches!(idx.within([0.0, 0.0], None, f64::NAN), Err(GeoError::BadRadius { .. })));
        assert!(matches!(RadiusIndex::new(&[[f64::NAN, 0.0]]), Err(GeoError::NotFinite { .. })));
    }

    #[test]
    fn nearest_matches_brute_force() {
        let db = points(500, 3, 500.0);
        let idx = RadiusIndex::new(&db).unwrap();
        for q in points(50, 11, 500.0) {
            let n = idx.nearest(q, None).unwrap();
            let best = db.iter().map(|p| planar_distance_m(q, *p)).fold(f64::INFINITY, f64::min);
            assert!((n.distance_m - best).abs() < 1e-9);
        }
    }
}
