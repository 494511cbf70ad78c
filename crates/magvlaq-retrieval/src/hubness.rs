//! Hubness correction for cross-view retrieval: CSLS (cross-domain similarity local
//! scaling, Conneau et al. 2018, "Word translation without parallel data").
//!
//! A hub is a database row near the bulk of the queries, so it lands in almost every
//! top-k list. CSLS scores a pair by `2 cos(q, a) - r_Q(a) - r_A(q)`, where `r_Q(a)` is the
//! mean cosine of tile `a` to its `k` nearest queries of a *reference* set and `r_A(q)`
//! the same for the query; `r_A(q)` is constant per query and drops out of its ranking.
//! For L2-normalised descriptors `2 cos = 2 - ||q - a||^2`, so ranking by CSLS is ranking
//! by `||q - a||^2 + r_Q(a)`: a per-tile penalty added to the squared distance.
//!
//! The reference set must not be the queries being evaluated (that would use the test
//! queries' statistics): callers pass held-out queries, e.g. a validation split. Not part
//! of MAG-VLAQ, which ranks by L2 distance alone.

use crate::error::{Result, RetrievalError};
use crate::knn::{exact_knn, KnnConfig, KnnResult, Metric};
use crate::rows::Descriptors;
use crate::topk::compare_keys;

/// `r_Q(a)` per database row: the mean inner product of each row of `database` with its
/// `k` nearest rows of `reference` (k is capped at the reference size).
/// database: [N, D], reference: [R, D] -> [N]
pub fn csls_penalty(database: Descriptors<'_>, reference: Descriptors<'_>, k: usize) -> Result<Vec<f32>> {
    let k = k.min(reference.rows());
    if k == 0 {
        return Err(RetrievalError::ZeroK);
    }
    let cfg = KnnConfig { metric: Metric::InnerProduct, ..KnnConfig::default() };
    let nearest = exact_knn(reference, database, k, &cfg)?;
    Ok(nearest.distances.iter().map(|s| s.iter().map(|&v| f64::from(v)).sum::<f64>() as f32 / k as f32).collect())
}

/// The top `k` rows of `database` per query by `||q - a||^2 + penalty[a]` (ascending;
/// ties to the lower row), distances reported with the penalty added. A zero penalty gives
/// the exact L2 search.
/// database: [N, D], queries: [Q, D], penalty: [N] -> [Q][min(k, N)]
pub fn search_penalised(
    database: Descriptors<'_>,
    queries: Descriptors<'_>,
    penalty: &[f32],
    k: usize,
) -> Result<KnnResult> {
    let n = database.rows();
    if penalty.len() != n {
        return Err(RetrievalError::CountMismatch { what: "CSLS penalty", expected: n, found: penalty.len() });
    }
    if let Some((row, &v)) = penalty.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(RetrievalError::NotFinite { what: "CSLS penalty", row, col: 0, value: f64::from(v) });
    }
    // Every distance of every query, then the penalty, then the top k.
    let all = exact_knn(database, queries, n, &KnnConfig::default())?;
    let mut out = KnnResult::default();
    for (rows, dists) in all.indices.into_iter().zip(all.distances) {
        let mut scored: Vec<(f32, usize)> = rows.into_iter().zip(dists).map(|(r, d)| (d + penalty[r], r)).collect();
        scored.sort_by(|a, b| compare_keys(f64::from(a.0), f64::from(b.0)).then(a.1.cmp(&b.1)));
        scored.truncate(k);
        out.distances.push(scored.iter().map(|s| s.0).collect());
        out.indices.push(scored.into_iter().map(|s| s.1).collect());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brute_force_knn;

    fn unit(v: &[[f32; 2]]) -> Vec<f32> {
        v.iter()
            .flat_map(|p| {
                let n = (p[0] * p[0] + p[1] * p[1]).sqrt();
                [p[0] / n, p[1] / n]
            })
            .collect()
    }

    #[test]
    fn the_penalty_is_the_mean_of_the_k_best_reference_scores() {
        // Tile (1, 0); reference queries at 0, 60 and 90 degrees: cosines 1, 0.5, 0.
        let tiles = [1.0f32, 0.0];
        let s3 = 3f32.sqrt() / 2.0;
        let reference = [1.0f32, 0.0, 0.5, s3, 0.0, 1.0];
        let pen = |k| csls_penalty(Descriptors::new(&tiles, 2).unwrap(), Descriptors::new(&reference, 2).unwrap(), k);
        assert!((pen(1).unwrap()[0] - 1.0).abs() < 1e-6);
        assert!((pen(2).unwrap()[0] - 0.75).abs() < 1e-6);
        assert!((pen(10).unwrap()[0] - 0.5).abs() < 1e-6, "k is capped at the reference size");
        assert!(pen(0).is_err());
    }

    #[test]
    fn a_zero_penalty_is_the_plain_search_and_a_hub_is_demoted() {
        // Tile 0 sits between every query (a hub); tiles 1 and 2 are each near one query.
        let tiles = unit(&[[1.0, 1.0], [1.0, 0.1], [0.1, 1.0]]);
        let queries = unit(&[[1.0, 0.5], [0.5, 1.0]]);
        let (t, q) = (Descriptors::new(&tiles, 2).unwrap(), Descriptors::new(&queries, 2).unwrap());
        let plain = search_penalised(t, q, &[0.0; 3], 3).unwrap();
        let brute = brute_force_knn(t, q, 3, Metric::L2).unwrap();
        assert_eq!(plain.indices, brute.indices);
        for (a, b) in plain.distances.iter().flatten().zip(brute.distances.iter().flatten()) {
            assert!((a - b).abs() < 1e-5);
        }
        assert_eq!(plain.indices[0][0], 0, "the hub is first for both queries");
        assert_eq!(plain.indices[1][0], 0);
        // Reference queries spread like the queries: the hub's penalty is the largest.
        let reference = unit(&[[1.0, 0.6], [0.6, 1.0], [1.0, 0.4], [0.4, 1.0]]);
        let pen = csls_penalty(t, Descriptors::new(&reference, 2).unwrap(), 2).unwrap();
        assert!(pen[0] > pen[1] && pen[0] > pen[2], "{pen:?}");
        let corrected = search_penalised(t, q, &pen, 1).unwrap();
        assert_eq!(corrected.indices, vec![vec![1], vec![2]], "each query gets its own tile");
        // Distances carry the penalty.
        let d = plain.distances[0][plain.indices[0].iter().position(|&r| r == 1).unwrap()] + pen[1];
        assert!((corrected.distances[0][0] - d).abs() < 1e-5);
    }

    #[test]
    fn a_penalty_of_the_wrong_length_or_not_finite_is_refused() {
        let tiles = [1.0f32, 0.0, 0.0, 1.0];
        let t = Descriptors::new(&tiles, 2).unwrap();
        assert!(search_penalised(t, t, &[0.0], 1).is_err());
        assert!(search_penalised(t, t, &[0.0, f32::NAN], 1).is_err());
    }
}
