//! Recall@K, cumulative and in percent, as the place-recognition field reports it.
//!
//! A query counts as recalled at K when any of its first K predictions is a positive
//! (a database row within the test radius). R@1% uses K = max(1, ceil(N_db / 100)).

use std::fmt;

use magvlaq_geo::UtmZone;
use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{Result, RetrievalError};
use crate::positives::positives_in_store;
use crate::store::DescriptorStore;

/// The customary K list.
pub const DEFAULT_KS: [usize; 4] = [1, 5, 10, 20];
/// Label of the R@1% entry.
pub const ONE_PERCENT_LABEL: &str = "1%";
/// R@1% looks at this fraction of the database.
const ONE_PERCENT: f64 = 0.01;
/// Recall is reported in percent.
const PERCENT: f64 = 100.0;

/// What to do with queries that have no database row within the radius.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoPositivePolicy {
    /// Keep them in the denominator; they can never be recalled (honest default).
    #[default]
    CountAsMiss,
    /// Leave them out of the denominator (what many evaluation scripts do silently).
    Exclude,
}

/// Which recalls to compute.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecallOptions {
    /// K values (>= 1, any order, duplicates ignored); reported ascending.
    pub ks: Vec<usize>,
    /// Also report R@1%.
    pub one_percent: bool,
    /// Queries without a positive.
    pub no_positive: NoPositivePolicy,
}

impl Default for RecallOptions {
    fn default() -> Self {
        Self { ks: DEFAULT_KS.to_vec(), one_percent: true, no_positive: NoPositivePolicy::CountAsMiss }
    }
}

/// K of R@1% for a database of `database` rows: `max(1, ceil(0.01 * database))`.
pub fn one_percent_k(database: usize) -> usize {
    ((database as f64 * ONE_PERCENT).ceil() as usize).max(1)
}

/// Recall in percent per label ("1", "5", "10", "20", "1%"), in K order. Serialises as a
/// JSON object whose keys keep that order (a `BTreeMap` would sort "10" before "5").
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecallAt(Vec<(String, f64)>);

impl RecallAt {
    /// The recall for a label, e.g. `get("5")` or `get("1%")`.
    pub fn get(&self, label: &str) -> Option<f64> {
        self.0.iter().find(|(l, _)| l == label).map(|(_, v)| *v)
    }

    /// (label, percent) pairs in K order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, f64)> {
        self.0.iter().map(|(l, v)| (l.as_str(), *v))
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are no entries.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Adds an entry at the end (a label already present is replaced in place).
    pub fn insert(&mut self, label: impl Into<String>, value: f64) {
        let label = label.into();
        match self.0.iter_mut().find(|(l, _)| *l == label) {
            Some(entry) => entry.1 = value,
            None => self.0.push((label, value)),
        }
    }
}

impl Serialize for RecallAt {
    fn serialize<S: Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (label, value) in &self.0 {
            map.serialize_entry(label, value)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for RecallAt {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        struct OrderedMap;
        impl<'de> Visitor<'de> for OrderedMap {
            type Value = RecallAt;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a map from K label to recall in percent")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut access: A) -> std::result::Result<RecallAt, A::Error> {
                let mut out = RecallAt::default();
                while let Some((label, value)) = access.next_entry::<String, f64>()? {
                    out.insert(label, value);
                }
                Ok(out)
            }
        }
        deserializer.deserialize_map(OrderedMap)
    }
}

/// Recall of one evaluation. JSON: `{"recall_at": {"1": 61.1, "5": ..., "10": ...,
/// "20": ..., "1%": ...}, "queries": N, "database": M, ...}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecallReport {
    /// Recall in percent per K label.
    pub recall_at: RecallAt,
    /// Queries given.
    pub queries: usize,
    /// Queries in the denominator (`queries` minus the excluded ones).
    pub evaluated: usize,
    /// Database rows.
    pub database: usize,
    /// Queries with no positive at all (counted as misses or excluded, see the policy).
    pub queries_without_positive: usize,
    /// The policy applied to them.
    pub no_positive_policy: NoPositivePolicy,
    /// Test radius in metres, when the positives came from positions.
    pub radius_m: Option<f64>,
    /// The K that R@1% resolved to, when computed.
    pub one_percent_k: Option<usize>,
}

/// Sorted, deduplicated K list of the options, checked.
fn k_list(options: &RecallOptions) -> Result<Vec<usize>> {
    if options.ks.contains(&0) {
        return Err(RetrievalError::BadKList { reason: "K = 0 is meaningless".into() });
    }
    if options.ks.is_empty() && !options.one_percent {
        return Err(RetrievalError::BadKList { reason: "no K and no R@1% requested".into() });
    }
    let mut ks = options.ks.clone();
    ks.sort_unstable();
    ks.dedup();
    Ok(ks)
}

fn check_rows(what: &'static str, lists: &[Vec<usize>], database: usize) -> Result<()> {
    for (query, list) in lists.iter().enumerate() {
        if let Some(&index) = list.iter().find(|&&i| i >= database) {
            return Err(RetrievalError::IndexOutOfRange { what, query, index, database });
        }
    }
    Ok(())
}

/// Recall@K from ranked `predictions` (`[q][<= k]`, database rows, best first) and the
/// `positives` of every query (`[q][any]`) over a database of `database` rows.
/// Predictions shorter than K (a search with k > N) simply have fewer chances.
pub fn compute_recall(
    predictions: &[Vec<usize>],
    positives: &[Vec<usize>],
    database: usize,
    options: &RecallOptions,
) -> Result<RecallReport> {
    let ks = k_list(options)?;
    if predictions.len() != positives.len() {
        return Err(RetrievalError::CountMismatch {
            what: "positive lists (one per query)",
            expected: predictions.len(),
            found: positives.len(),
        });
    }
    check_rows("predictions", predictions, database)?;
    check_rows("positives", positives, database)?;
    let k_pct = options.one_percent.then(|| one_percent_k(database));
    let without = positives.iter().filter(|p| p.is_empty()).count();
    let evaluated = match options.no_positive {
        NoPositivePolicy::CountAsMiss => predictions.len(),
        NoPositivePolicy::Exclude => predictions.len() - without,
    };
    if evaluated == 0 {
        return Err(RetrievalError::NothingToEvaluate {
            queries: predictions.len(),
            excluded: predictions.len() - evaluated,
        });
    }
    // Rank (0-based) of the first positive of every query that has one.
    let first_hits: Vec<usize> = predictions
        .iter()
        .zip(positives)
        .filter_map(|(pred, pos)| {
            let mut sorted = pos.clone();
            sorted.sort_unstable();
            pred.iter().position(|p| sorted.binary_search(p).is_ok())
        })
        .collect();
    let percent = |k: usize| PERCENT * first_hits.iter().filter(|&&r| r < k).count() as f64 / evaluated as f64;
    let mut recall_at = RecallAt::default();
    for &k in &ks {
        recall_at.insert(k.to_string(), percent(k));
    }
    if let Some(k) = k_pct {
        recall_at.insert(ONE_PERCENT_LABEL, percent(k));
    }
    Ok(RecallReport {
        recall_at,
        queries: predictions.len(),
        evaluated,
        database,
        queries_without_positive: without,
        no_positive_policy: options.no_positive,
        radius_m: None,
        one_percent_k: k_pct,
    })
}

/// Recall@K with positives from positions: rows of `store` within `radius_m` of each
/// query position (`query_utm`, `[q]`; `query_zones` exactly when the store is zoned).
pub fn recall_from_positions(
    predictions: &[Vec<usize>],
    query_utm: &[[f64; 2]],
    query_zones: Option<&[UtmZone]>,
    store: &DescriptorStore,
    radius_m: f64,
    options: &RecallOptions,
) -> Result<RecallReport> {
    let positives = positives_in_store(query_utm, query_zones, store, radius_m)?;
    let mut report = compute_recall(predictions, &positives, store.len(), options)?;
    report.radius_m = Some(radius_m);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(ks: &[usize], one_percent: bool, no_positive: NoPositivePolicy) -> RecallOptions {
        RecallOptions { ks: ks.to_vec(), one_percent, no_positive }
    }

    /// Four queries over a database of 250 rows (so R@1% has K = 3).
    fn tiny() -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
        let predictions = vec![
            vec![7, 3, 9, 1, 2],  // positive at rank 0
            vec![4, 8, 6, 11, 5], // positive at rank 2
            vec![0, 1],           // short list, positive at rank 1
            vec![1, 2, 3, 4, 5],  // no positive at all
        ];
        let positives = vec![vec![7], vec![100, 6], vec![1, 200], vec![]];
        (predictions, positives)
    }

    #[test]
    fn hand_computed_counting_misses() {
        let (pred, pos) = tiny();
        let r = compute_recall(&pred, &pos, 250, &opts(&[5, 1, 2, 5, 3], true, NoPositivePolicy::CountAsMiss)).unwrap();
        let labels: Vec<&str> = r.recall_at.iter().map(|(l, _)| l).collect();
        assert_eq!(labels, vec!["1", "2", "3", "5", "1%"], "sorted, deduplicated, 1% last");
        assert_eq!(r.recall_at.get("1"), Some(25.0));
        assert_eq!(r.recall_at.get("2"), Some(50.0));
        assert_eq!(r.recall_at.get("3"), Some(75.0));
        assert_eq!(r.recall_at.get("5"), Some(75.0));
        assert_eq!((r.one_percent_k, r.recall_at.get("1%")), (Some(3), Some(75.0)));
        assert_eq!((r.queries, r.evaluated, r.database, r.queries_without_positive), (4, 4, 250, 1));
        assert_eq!(r.radius_m, None);
    }

    #[test]
    fn excluding_no_positive_queries() {
        let (pred, pos) = tiny();
        let r = compute_recall(&pred, &pos, 250, &opts(&[1, 3], false, NoPositivePolicy::Exclude)).unwrap();
        assert!((r.recall_at.get("1").unwrap() - 100.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.recall_at.get("3"), Some(100.0));
        assert_eq!(r.recall_at.get("1%"), None);
        assert_eq!((r.queries, r.evaluated, r.queries_without_positive), (4, 3, 1));
        let none = vec![vec![]; 2];
        let e =
            compute_recall(&[vec![0], vec![1]], &none, 5, &opts(&[1], false, NoPositivePolicy::Exclude)).unwrap_err();
        assert!(matches!(e, RetrievalError::NothingToEvaluate { queries: 2, excluded: 2 }));
        let r = compute_recall(&[vec![0], vec![1]], &none, 5, &RecallOptions::default()).unwrap();
        assert!(r.recall_at.iter().all(|(_, v)| v == 0.0));
    }

    #[test]
    fn one_percent_k_rule() {
        assert_eq!(one_percent_k(0), 1);
        assert_eq!(one_percent_k(99), 1);
        assert_eq!(one_percent_k(100), 1);
        assert_eq!(one_percent_k(101), 2);
        assert_eq!(one_percent_k(2500), 25);
    }

    #[test]
    fn recall_is_cumulative_and_monotone() {
        let mut rng = crate::testutil::XorShift::new(17);
        let db = 300;
        let pred: Vec<Vec<usize>> =
            (0..200).map(|_| (0..30).map(|_| (rng.next_u64() % db as u64) as usize).collect()).collect();
        let pos: Vec<Vec<usize>> = (0..200)
            .map(|_| (0..(rng.next_u64() % 4)).map(|_| (rng.next_u64() % db as u64) as usize).collect())
            .collect();
        let ks: Vec<usize> = (1..=30).collect();
        let r = compute_recall(&pred, &pos, db, &opts(&ks, false, NoPositivePolicy::CountAsMiss)).unwrap();
        let values: Vec<f64> = r.recall_at.iter().map(|(_, v)| v).collect();
        assert!(values.windows(2).all(|w| w[0] <= w[1]));
        // At K = 30 a query is recalled iff any prediction is a positive.
        let any = pred.iter().zip(&pos).filter(|(p, q)| p.iter().any(|x| q.contains(x))).count();
        assert_eq!(values[29], 100.0 * any as f64 / 200.0);
    }

    #[test]
    fn bad_inputs() {
        let o = RecallOptions::default();
        assert!(matches!(compute_recall(&[vec![0]], &[], 5, &o), Err(RetrievalError::CountMismatch { .. })));
        let e = compute_recall(&[vec![9]], &[vec![0]], 5, &o).unwrap_err();
        assert!(matches!(e, RetrievalError::IndexOutOfRange { what: "predictions", query: 0, index: 9, database: 5 }));
        let e = compute_recall(&[vec![0]], &[vec![5]], 5, &o).unwrap_err();
        assert!(matches!(e, RetrievalError::IndexOutOfRange { what: "positives", .. }));
        assert!(matches!(compute_recall(&[], &[], 5, &o), Err(RetrievalError::NothingToEvaluate { .. })));
        let bad = opts(&[0, 1], true, NoPositivePolicy::CountAsMiss);
        assert!(matches!(compute_recall(&[vec![0]], &[vec![0]], 5, &bad), Err(RetrievalError::BadKList { .. })));
        let empty = opts(&[], false, NoPositivePolicy::CountAsMiss);
        assert!(matches!(compute_recall(&[vec![0]], &[vec![0]], 5, &empty), Err(RetrievalError::BadKList { .. })));
    }

    #[test]
    fn from_positions_uses_the_radius() {
        let utm: Vec<[f64; 2]> = (0..4).map(|i| [500_000.0 + 30.0 * i as f64, 4_000_000.0]).collect();
        let ids = (0..4).map(|i| format!("t{i}")).collect();
        let store = DescriptorStore::new(1, vec![0.0; 4], ids, utm).unwrap();
        let q = [[500_000.0 + 61.0, 4_000_000.0], [500_000.0, 4_100_000.0]];
        // Query 0 is 1 m from row 2 (and 29 m from row 3); query 1 is far from everything.
        let pred = vec![vec![3, 2], vec![0, 1]];
        let r =
            recall_from_positions(&pred, &q, None, &store, DEFAULT_TEST_RADIUS_M, &RecallOptions::default()).unwrap();
        assert_eq!((r.recall_at.get("1"), r.recall_at.get("5")), (Some(0.0), Some(50.0)));
        assert_eq!((r.queries_without_positive, r.radius_m), (1, Some(25.0)));
    }

    use crate::positives::DEFAULT_TEST_RADIUS_M;
}
