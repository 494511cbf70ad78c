//! Train positives and negatives by position (the reference's "partial" mining uses these
//! lists; the descriptor-space choice among them lives in magvlaq-train).
//!
//! Positives: database rows within `positive_m` (10 m). Negatives: rows beyond
//! `negative_m` (25 m). Rows in between are neither.

use serde::{Deserialize, Serialize};

use crate::error::GeoError;
use crate::radius::RadiusIndex;
use crate::utm::UtmZone;

/// Default train positive radius in metres (REFERENCE section 1).
pub const DEFAULT_POSITIVE_M: f64 = 10.0;
/// Default train negative radius in metres.
pub const DEFAULT_NEGATIVE_M: f64 = 25.0;

/// Mining radii.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MiningRadii {
    pub positive_m: f64,
    pub negative_m: f64,
}

impl Default for MiningRadii {
    fn default() -> Self {
        Self { positive_m: DEFAULT_POSITIVE_M, negative_m: DEFAULT_NEGATIVE_M }
    }
}

impl MiningRadii {
    /// Checked radii: both positive, positive <= negative.
    pub fn new(positive_m: f64, negative_m: f64) -> Result<Self, GeoError> {
        for r in [positive_m, negative_m] {
            if !(r.is_finite() && r > 0.0) {
                return Err(GeoError::BadRadius { radius: r });
            }
        }
        if positive_m > negative_m {
            return Err(GeoError::BadMiningRadii { positive: positive_m, negative: negative_m });
        }
        Ok(Self { positive_m, negative_m })
    }
}

/// Queries with their positives, after dropping queries that have none (aligned lists).
#[derive(Debug, Clone, PartialEq)]
pub struct MinedQueries {
    /// Original indices of the queries kept.
    pub kept: Vec<usize>,
    /// Positives of each kept query (sorted by distance).
    pub positives: Vec<Vec<usize>>,
    /// Original indices of the queries dropped for having no positive.
    pub dropped: Vec<usize>,
}

/// Position-based miner over a database.
#[derive(Debug)]
pub struct PositionMiner {
    radii: MiningRadii,
    index: RadiusIndex,
}

impl PositionMiner {
    /// A miner over database positions in one zone.
    pub fn new(database: &[[f64; 2]], radii: MiningRadii) -> Result<Self, GeoError> {
        let radii = MiningRadii::new(radii.positive_m, radii.negative_m)?;
        Ok(Self { radii, index: RadiusIndex::new(database)? })
    }

    /// A miner over an existing index.
    pub fn with_index(index: RadiusIndex, radii: MiningRadii) -> Result<Self, GeoError> {
        let radii = MiningRadii::new(radii.positive_m, radii.negative_m)?;
        Ok(Self { radii, index })
    }

    /// The radii in use.
    pub fn radii(&self) -> MiningRadii {
        self.radii
    }

    /// Rows within the positive radius of each query.
    pub fn positives(&self, queries: &[[f64; 2]], zones: Option<&[UtmZone]>) -> Result<Vec<Vec<usize>>, GeoError> {
        self.index.radius_neighbours(queries, zones, self.radii.positive_m)
    }

    /// Rows within the negative radius of each query: everything else is a negative.
    pub fn non_negatives(&self, queries: &[[f64; 2]], zones: Option<&[UtmZone]>) -> Result<Vec<Vec<usize>>, GeoError> {
        self.index.radius_neighbours(queries, zones, self.radii.negative_m)
    }

    /// The candidates that are negatives of a query (beyond the negative radius), in the
    /// order given. `non_negatives` is that query's entry of [`Self::non_negatives`].
    pub fn filter_negatives(candidates: &[usize], non_negatives: &[usize]) -> Vec<usize> {
        let mut sorted = non_negatives.to_vec();
        sorted.sort_unstable();
        candidates.iter().copied().filter(|c| sorted.binary_search(c).is_err()).collect()
    }

    /// Positives of every query, with queries that have none dropped and both lists kept
    /// aligned (the reference drops them the same way).
    pub fn mine(&self, queries: &[[f64; 2]], zones: Option<&[UtmZone]>) -> Result<MinedQueries, GeoError> {
        let all = self.positives(queries, zones)?;
        let mut out = MinedQueries { kept: Vec::new(), positives: Vec::new(), dropped: Vec::new() };
        for (i, p) in all.into_iter().enumerate() {
            if p.is_empty() {
                out.dropped.push(i);
            } else {
                out.kept.push(i);
                out.positives.push(p);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positives_negatives_and_the_gap() {
        // Tiles every 5 m along a line; a query at 0.
        let db: Vec<[f64; 2]> = (0..20).map(|i| [i as f64 * 5.0, 0.0]).collect();
        let miner = PositionMiner::new(&db, MiningRadii::default()).unwrap();
        let q = [[0.0, 0.0]];
        assert_eq!(miner.positives(&q, None).unwrap(), vec![vec![0, 1, 2]]);
        let nn = miner.non_negatives(&q, None).unwrap();
        assert_eq!(nn, vec![vec![0, 1, 2, 3, 4, 5]]);
        let negs = PositionMiner::filter_negatives(&(0..20).collect::<Vec<_>>(), &nn[0]);
        assert_eq!(negs, (6..20).collect::<Vec<_>>());
    }

    #[test]
    fn queries_without_positives_are_dropped_aligned() {
        let db = vec![[0.0, 0.0], [100.0, 0.0]];
        let miner = PositionMiner::new(&db, MiningRadii::new(10.0, 25.0).unwrap()).unwrap();
        let qs = [[1.0, 0.0], [50.0, 0.0], [99.0, 0.0], [500.0, 0.0]];
        let m = miner.mine(&qs, None).unwrap();
        assert_eq!(m.kept, vec![0, 2]);
        assert_eq!(m.positives, vec![vec![0], vec![1]]);
        assert_eq!(m.dropped, vec![1, 3]);
    }

    #[test]
    fn radii_are_checked() {
        assert!(matches!(MiningRadii::new(30.0, 25.0), Err(GeoError::BadMiningRadii { .. })));
        assert!(matches!(MiningRadii::new(0.0, 25.0), Err(GeoError::BadRadius { .. })));
        let custom = MiningRadii::new(5.0, 50.0).unwrap();
        let miner = PositionMiner::new(&[[0.0, 0.0], [7.0, 0.0]], custom).unwrap();
        assert_eq!(miner.positives(&[[0.0, 0.0]], None).unwrap(), vec![vec![0]]);
    }
}
