//! Reference k-NN by plain loops with f64 accumulation, for tests and spot checks.

use crate::error::Result;
use crate::knn::{check_search, KnnResult, Metric};
use crate::rows::{check_finite, Descriptors};
use crate::topk::compare_keys;

/// Exact k-NN of `queries` (`[q, D]`) in `database` (`[N, D]`) by computing every
/// distance directly (`sum (q_i - d_i)^2` or `sum q_i d_i` in f64) and sorting; ties go
/// to the lower row. Same contract as [`crate::exact_knn`], `O(N)` memory per query.
pub fn brute_force_knn(
    database: Descriptors<'_>,
    queries: Descriptors<'_>,
    k: usize,
    metric: Metric,
) -> Result<KnnResult> {
    check_search(&database, &queries, k)?;
    check_finite("database descriptors", database.data(), database.dim())?;
    let dim = database.dim();
    let mut out = KnnResult::default();
    for q in queries.data().chunks_exact(dim) {
        let mut all: Vec<(f64, usize)> = database
            .data()
            .chunks_exact(dim)
            .enumerate()
            .map(|(row, d)| {
                let v = match metric {
                    Metric::L2 => q.iter().zip(d).map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2)).sum(),
                    // Negated so that ascending order is best first.
                    Metric::InnerProduct => -q.iter().zip(d).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum::<f64>(),
                };
                (v, row)
            })
            .collect();
        all.sort_by(|a, b| compare_keys(a.0, b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        out.indices.push(all.iter().map(|p| p.1).collect());
        out.distances.push(
            all.iter()
                .map(|p| match metric {
                    Metric::L2 => p.0 as f32 + 0.0,
                    Metric::InnerProduct => -p.0 as f32 + 0.0,
                })
                .collect(),
        );
    }
    Ok(out)
}
