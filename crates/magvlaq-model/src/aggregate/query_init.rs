//! Data-driven initialisation of the VLAQ queries: k-means centroids of projected tokens.
//!
//! With the reference's orthogonal unit queries and default-initialised projections, the
//! logits `z . q / sqrt(D)` are about 0.1, every softmax over the tokens is near uniform
//! and each residual is `mean(z) - q_s`: the same `-q_s` for every input plus a small
//! input-dependent mean (smaller the more tokens are averaged: thousands of LiDAR tokens).
//! Every descriptor is then nearly one constant vector, the database has a hub tile that
//! tops every ranking, and the triplet gradient that should spread the descriptors is
//! tiny. Centroids of the tokens the aggregator will see (NetVLAD's cluster
//! initialisation) put each query inside the token distribution: residuals are centred
//! and depend on the input, and the assignments are sharper. This is a deviation from the
//! reference's orthogonal init, chosen per config (`head.vlaq.query_init = "kmeans"`).
//! Measured on the demo world (README, training finding 7): on its own it did not stop
//! the collapse (ground cosine 0.9988 vs 0.9992 after 100 steps); the consistency-loss
//! weight did (finding 10). The demo keeps it on; its separate effect is not isolated.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::init::SeededRng;

/// Lloyd iterations of [`kmeans`].
pub const KMEANS_ITERS: usize = 25;

/// How the VLAQ queries start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryInit {
    /// Orthonormal rows (the reference).
    #[default]
    Orthogonal,
    /// k-means centroids of projected training tokens, set by the trainer before the first
    /// step (see the module doc).
    Kmeans,
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// k-means (k-means++ seeding, then `iters` Lloyd steps; a cluster left empty takes the
/// point farthest from its centroid). rows: `[M, dim]` row-major -> centroids `[k, dim]`.
/// Deterministic for a seed.
pub fn kmeans(rows: &[f32], dim: usize, k: usize, iters: usize, seed: u64) -> Result<Vec<f32>> {
    if dim == 0 || k == 0 || !rows.len().is_multiple_of(dim) {
        return Err(ModelError::Input(format!("k-means: {} values are not rows of {dim}, k = {k}", rows.len())));
    }
    let m = rows.len() / dim;
    if m < k {
        return Err(ModelError::Input(format!("k-means: {m} rows cannot make {k} clusters")));
    }
    if rows.iter().any(|v| !v.is_finite()) {
        return Err(ModelError::Input("k-means: non-finite token values".into()));
    }
    let row = |i: usize| &rows[i * dim..(i + 1) * dim];
    let mut rng = SeededRng::new(seed);
    // k-means++: each next centre drawn with probability proportional to D^2.
    let mut centres: Vec<f32> = Vec::with_capacity(k * dim);
    centres.extend_from_slice(row((rng.next_u64() % m as u64) as usize));
    let mut d2: Vec<f32> = (0..m).map(|i| sq_dist(row(i), &centres[..dim])).collect();
    for _ in 1..k {
        let total: f64 = d2.iter().map(|&v| f64::from(v)).sum();
        let pick = if total <= 0.0 {
            (rng.next_u64() % m as u64) as usize
        } else {
            let mut target = rng.uniform() * total;
            let mut chosen = m - 1;
            for (i, &v) in d2.iter().enumerate() {
                target -= f64::from(v);
                if target < 0.0 {
                    chosen = i;
                    break;
                }
            }
            chosen
        };
        let start = centres.len();
        centres.extend_from_slice(row(pick));
        for (i, d) in d2.iter_mut().enumerate() {
            *d = d.min(sq_dist(row(i), &centres[start..start + dim]));
        }
    }
    let mut assign = vec![0usize; m];
    for _ in 0..iters {
        for (i, a) in assign.iter_mut().enumerate() {
            let r = row(i);
            *a = (0..k)
                .min_by(|&x, &y| {
                    sq_dist(r, &centres[x * dim..(x + 1) * dim])
                        .total_cmp(&sq_dist(r, &centres[y * dim..(y + 1) * dim]))
                })
                .unwrap_or(0);
        }
        let mut sums = vec![0f64; k * dim];
        let mut counts = vec![0usize; k];
        for (i, &a) in assign.iter().enumerate() {
            counts[a] += 1;
            for (s, v) in sums[a * dim..(a + 1) * dim].iter_mut().zip(row(i)) {
                *s += f64::from(*v);
            }
        }
        for c in 0..k {
            if counts[c] > 0 {
                for j in 0..dim {
                    centres[c * dim + j] = (sums[c * dim + j] / counts[c] as f64) as f32;
                }
            } else {
                // The point worst served by its centroid founds the empty cluster.
                let far = (0..m)
                    .max_by(|&x, &y| {
                        let dx = sq_dist(row(x), &centres[assign[x] * dim..(assign[x] + 1) * dim]);
                        let dy = sq_dist(row(y), &centres[assign[y] * dim..(assign[y] + 1) * dim]);
                        dx.total_cmp(&dy)
                    })
                    .unwrap_or(0);
                centres[c * dim..(c + 1) * dim].copy_from_slice(row(far));
                assign[far] = c;
            }
        }
    }
    Ok(centres)
}

/// Up to `n` rows of `[M, dim]` evenly spaced (all when M <= n).
pub fn spread_rows(rows: &[f32], dim: usize, n: usize) -> Vec<f32> {
    let m = rows.len() / dim.max(1);
    if m <= n {
        return rows.to_vec();
    }
    (0..n).flat_map(|i| rows[(i * m / n) * dim..(i * m / n + 1) * dim].iter().copied()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three tight blobs around known centres.
    fn blobs() -> (Vec<f32>, [[f32; 2]; 3]) {
        let centres = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        let offsets = [[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]];
        let mut rows = Vec::new();
        for c in &centres {
            for o in &offsets {
                rows.extend([c[0] + o[0], c[1] + o[1]]);
            }
        }
        (rows, centres)
    }

    #[test]
    fn recovers_separated_centres() {
        let (rows, truth) = blobs();
        let c = kmeans(&rows, 2, 3, KMEANS_ITERS, 7).unwrap();
        for t in &truth {
            let best = (0..3).map(|j| sq_dist(&c[j * 2..j * 2 + 2], t)).fold(f32::INFINITY, f32::min);
            assert!(best < 1e-10, "centre {t:?} not found in {c:?}");
        }
        assert_eq!(c, kmeans(&rows, 2, 3, KMEANS_ITERS, 7).unwrap(), "same seed, same centres");
    }

    #[test]
    fn k_equal_to_rows_gives_the_rows() {
        let rows = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let c = kmeans(&rows, 2, 3, 5, 1).unwrap();
        let mut got: Vec<[f32; 2]> = c.chunks(2).map(|p| [p[0], p[1]]).collect();
        got.sort_by(|a, b| a[0].total_cmp(&b[0]));
        assert_eq!(got, vec![[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(kmeans(&[1.0, 2.0, 3.0], 2, 1, 5, 0).is_err(), "ragged rows");
        assert!(kmeans(&[1.0, 2.0], 2, 2, 5, 0).is_err(), "fewer rows than clusters");
        assert!(kmeans(&[f32::NAN, 2.0], 2, 1, 5, 0).is_err(), "NaN");
    }

    #[test]
    fn spread_rows_picks_evenly() {
        let rows: Vec<f32> = (0..10).map(|i| i as f32).collect();
        assert_eq!(spread_rows(&rows, 1, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0]);
        assert_eq!(spread_rows(&rows, 2, 10), rows);
    }
}
