//! Collapse and hubness diagnostics of one retrieval: does the model tell places apart?
//!
//! A model whose descriptors collapse (every query maps near one point, every tile near
//! another) can still score near chance on Recall@K and hide it. These numbers show it:
//! - **distinct top-1 tiles**: how many database rows are some query's first hit (a
//!   collapsed model sends every query to the same few "hub" tiles);
//! - **k-occurrence** `N_k(x)`: in how many queries' top-k tile `x` appears. Its skewness
//!   (Radovanovic et al., "Hubs in space", JMLR 2010) is ~0 for a healthy ranking and
//!   large and positive when a few hubs take most of the lists; also the largest
//!   `N_k` and the share of tiles that never appear (anti-hubs);
//! - per side, the **mean pairwise cosine** of the descriptors (1 = all identical) and their
//!   **effective rank** (Roy and Vetterli 2007: `exp(H(p))`, `p_i = s_i / sum s` over the
//!   singular values of the uncentred `[N, D]` matrix; 1 = every row on one line, D = spread
//!   evenly over all directions).

use serde::{Deserialize, Serialize};

use crate::error::{Result, RetrievalError};

/// The k of the k-occurrence (the hubness literature's usual choice).
pub const HUBNESS_K: usize = 10;
/// Jacobi sweeps of the eigen solver (converges in well under 20 for D <= 1024).
const JACOBI_MAX_SWEEPS: usize = 60;
/// Off-diagonal mass (relative to the trace squared) at which Jacobi stops.
const JACOBI_TOL: f64 = 1e-22;

/// Spread of one side's descriptors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DescriptorSpread {
    pub rows: usize,
    /// Mean cosine over all pairs `i != j` (rows are normalised first).
    pub mean_pairwise_cosine: f64,
    /// `exp(entropy)` of the normalised singular values, in `[1, min(N, D)]`.
    pub effective_rank: f64,
}

/// k-occurrence statistics of the database over the queries' top-k lists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hubness {
    /// The k used (the smaller of [`HUBNESS_K`] and the ranked list length).
    pub k: usize,
    /// Skewness of `N_k` over the database rows (0 when every row appears equally often).
    pub skewness: f64,
    /// The largest `N_k` (queries whose top-k holds the most frequent tile).
    pub max_occurrence: usize,
    /// Share of database rows in no query's top-k.
    pub never_retrieved: f64,
}

/// Everything [`collapse_report`] measures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollapseReport {
    /// Distinct database rows ranked first by some query.
    pub distinct_top1: usize,
    /// `distinct_top1 / min(queries, database)`: 1 when every query has its own first hit.
    pub distinct_top1_share: f64,
    pub hubness: Hubness,
    pub queries: DescriptorSpread,
    pub database: DescriptorSpread,
}

fn check(rows: &[f32], dim: usize, what: &'static str) -> Result<usize> {
    if dim == 0 {
        return Err(RetrievalError::ZeroDimension);
    }
    if !rows.len().is_multiple_of(dim) {
        return Err(RetrievalError::RaggedBuffer { what, len: rows.len(), dim });
    }
    let n = rows.len() / dim;
    if n == 0 {
        return Err(RetrievalError::NothingToEvaluate { queries: 0, excluded: 0 });
    }
    if let Some(i) = rows.iter().position(|v| !v.is_finite()) {
        return Err(RetrievalError::NotFinite { what, row: i / dim, col: i % dim, value: f64::from(rows[i]) });
    }
    Ok(n)
}

/// Mean cosine over all ordered pairs `i != j`: `(|sum_i u_i|^2 - N) / (N (N - 1))` with
/// `u_i` the normalised rows (a zero row counts as a zero vector). 1.0 for a single row.
/// rows: [N, D] row-major
pub fn mean_pairwise_cosine(rows: &[f32], dim: usize) -> Result<f64> {
    let n = check(rows, dim, "descriptors")?;
    if n == 1 {
        return Ok(1.0);
    }
    let mut sum = vec![0f64; dim];
    let mut self_dots = 0.0;
    for r in rows.chunks_exact(dim) {
        let norm = r.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>().sqrt();
        if norm > 0.0 {
            self_dots += 1.0;
            for (s, &v) in sum.iter_mut().zip(r) {
                *s += f64::from(v) / norm;
            }
        }
    }
    let total = sum.iter().map(|s| s * s).sum::<f64>();
    Ok((total - self_dots) / (n as f64 * (n as f64 - 1.0)))
}

/// Eigenvalues of a symmetric `m x m` matrix (cyclic Jacobi rotations), unsorted.
fn symmetric_eigenvalues(mut a: Vec<f64>, m: usize) -> Vec<f64> {
    let scale: f64 = (0..m).map(|i| a[i * m + i].abs()).sum::<f64>().max(f64::MIN_POSITIVE);
    for _ in 0..JACOBI_MAX_SWEEPS {
        let off: f64 = (0..m)
            .flat_map(|i| (0..m).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * m + j].powi(2))
            .sum();
        if off <= JACOBI_TOL * scale * scale {
            break;
        }
        for p in 0..m {
            for q in p + 1..m {
                let apq = a[p * m + q];
                if apq.abs() <= f64::MIN_POSITIVE {
                    continue;
                }
                let theta = (a[q * m + q] - a[p * m + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..m {
                    let (akp, akq) = (a[k * m + p], a[k * m + q]);
                    a[k * m + p] = c * akp - s * akq;
                    a[k * m + q] = s * akp + c * akq;
                }
                for k in 0..m {
                    let (apk, aqk) = (a[p * m + k], a[q * m + k]);
                    a[p * m + k] = c * apk - s * aqk;
                    a[q * m + k] = s * apk + c * aqk;
                }
            }
        }
    }
    (0..m).map(|i| a[i * m + i]).collect()
}

/// Singular values of `[N, D]` rows (from the eigenvalues of the smaller Gram matrix),
/// largest first.
pub fn singular_values(rows: &[f32], dim: usize) -> Result<Vec<f64>> {
    let n = check(rows, dim, "descriptors")?;
    let x = |i: usize, j: usize| f64::from(rows[i * dim + j]);
    let (m, gram) = if dim <= n {
        let mut g = vec![0f64; dim * dim];
        for i in 0..n {
            let r = &rows[i * dim..(i + 1) * dim];
            for a in 0..dim {
                let va = f64::from(r[a]);
                if va == 0.0 {
                    continue;
                }
                for b in a..dim {
                    g[a * dim + b] += va * f64::from(r[b]);
                }
            }
        }
        for a in 0..dim {
            for b in 0..a {
                g[a * dim + b] = g[b * dim + a];
            }
        }
        (dim, g)
    } else {
        let mut g = vec![0f64; n * n];
        for a in 0..n {
            for b in a..n {
                let v: f64 = (0..dim).map(|j| x(a, j) * x(b, j)).sum();
                g[a * n + b] = v;
                g[b * n + a] = v;
            }
        }
        (n, g)
    };
    let mut s: Vec<f64> = symmetric_eigenvalues(gram, m).into_iter().map(|l| l.max(0.0).sqrt()).collect();
    s.sort_by(|a, b| b.total_cmp(a));
    Ok(s)
}

/// Effective rank `exp(-sum p_i ln p_i)`, `p_i = s_i / sum_j s_j` over the singular values.
/// rows: [N, D] row-major
pub fn effective_rank(rows: &[f32], dim: usize) -> Result<f64> {
    let s = singular_values(rows, dim)?;
    let total: f64 = s.iter().sum();
    if total <= 0.0 {
        return Ok(0.0);
    }
    let h: f64 = s.iter().filter(|&&v| v > 0.0).map(|&v| v / total).map(|p| -p * p.ln()).sum();
    Ok(h.exp())
}

/// Both spread measures of one side.
pub fn descriptor_spread(rows: &[f32], dim: usize) -> Result<DescriptorSpread> {
    let n = check(rows, dim, "descriptors")?;
    Ok(DescriptorSpread {
        rows: n,
        mean_pairwise_cosine: mean_pairwise_cosine(rows, dim)?,
        effective_rank: effective_rank(rows, dim)?,
    })
}

/// k-occurrence statistics of `database` rows over ranked lists `[q][>= k]` (best first).
pub fn hubness(ranked: &[Vec<usize>], database: usize, k: usize) -> Result<Hubness> {
    if database == 0 {
        return Err(RetrievalError::NothingToEvaluate { queries: ranked.len(), excluded: 0 });
    }
    let k = ranked.iter().map(Vec::len).min().unwrap_or(0).min(k);
    let mut occ = vec![0usize; database];
    for (query, list) in ranked.iter().enumerate() {
        for &index in list.iter().take(k) {
            let slot = occ.get_mut(index).ok_or(RetrievalError::IndexOutOfRange {
                what: "ranked list",
                query,
                index,
                database,
            })?;
            *slot += 1;
        }
    }
    let m = database as f64;
    let mean = occ.iter().sum::<usize>() as f64 / m;
    let var = occ.iter().map(|&o| (o as f64 - mean).powi(2)).sum::<f64>() / m;
    let third = occ.iter().map(|&o| (o as f64 - mean).powi(3)).sum::<f64>() / m;
    let skewness = if var > 0.0 { third / var.powf(1.5) } else { 0.0 };
    Ok(Hubness {
        k,
        skewness,
        max_occurrence: occ.iter().copied().max().unwrap_or(0),
        never_retrieved: occ.iter().filter(|&&o| o == 0).count() as f64 / m,
    })
}

/// The full report of one retrieval: `ranked` `[q][k]` database rows best first,
/// query descriptors `[Q, D]`, database descriptors `[M, D]`.
pub fn collapse_report(ranked: &[Vec<usize>], queries: &[f32], database: &[f32], dim: usize) -> Result<CollapseReport> {
    let nq = check(queries, dim, "query descriptors")?;
    let nd = check(database, dim, "database descriptors")?;
    if ranked.len() != nq {
        return Err(RetrievalError::CountMismatch { what: "ranked lists", expected: nq, found: ranked.len() });
    }
    let mut firsts: Vec<usize> = ranked.iter().filter_map(|l| l.first().copied()).collect();
    firsts.sort_unstable();
    firsts.dedup();
    Ok(CollapseReport {
        distinct_top1: firsts.len(),
        distinct_top1_share: firsts.len() as f64 / nq.min(nd) as f64,
        hubness: hubness(ranked, nd, HUBNESS_K)?,
        queries: descriptor_spread(queries, dim)?,
        database: descriptor_spread(database, dim)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_cosine_matches_brute_force() {
        let rows = [1.0f32, 0.0, 0.0, 2.0, 1.0, 1.0, -3.0, 0.5];
        let (n, d) = (4, 2);
        let mut sum = 0.0;
        for i in 0..n {
            for j in 0..n {
                if i != j {
                    let row = |k: usize| rows[k * d..k * d + d].iter().map(|&v| f64::from(v)).collect::<Vec<f64>>();
                    let (a, b) = (row(i), row(j));
                    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                    let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
                    let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
                    sum += dot / (na * nb);
                }
            }
        }
        let want = sum / 12.0;
        assert!((mean_pairwise_cosine(&rows, d).unwrap() - want).abs() < 1e-9);
        // Identical rows: exactly 1.
        assert!((mean_pairwise_cosine(&[0.6, 0.8, 0.6, 0.8, 0.6, 0.8], 2).unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn singular_values_of_known_matrices() {
        // diag(3, 2) padded with a zero row: singular values 3, 2 (Gram path D <= N).
        let s = singular_values(&[3.0, 0.0, 0.0, 2.0, 0.0, 0.0], 2).unwrap();
        assert!((s[0] - 3.0).abs() < 1e-9 && (s[1] - 2.0).abs() < 1e-9, "{s:?}");
        // [[1, 1], [1, -1]] / sqrt 2 ... scaled: rows (1, 1, 0), (1, -1, 0): sv sqrt2, sqrt2
        // (N < D path).
        let s = singular_values(&[1.0, 1.0, 0.0, 1.0, -1.0, 0.0], 3).unwrap();
        assert!(s.iter().all(|v| (v - 2f64.sqrt()).abs() < 1e-9), "{s:?}");
        // A 2 x 2 with known singular values: [[2, 0], [1, 1]]: sigma^2 = 3 +- sqrt 5.
        let s = singular_values(&[2.0, 0.0, 1.0, 1.0], 2).unwrap();
        let want = [(3.0 + 5f64.sqrt()).sqrt(), (3.0 - 5f64.sqrt()).sqrt()];
        assert!((s[0] - want[0]).abs() < 1e-9 && (s[1] - want[1]).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn effective_rank_bounds() {
        // Every row on one line: rank 1.
        let line: Vec<f32> = (0..10).flat_map(|i| [i as f32 + 1.0, 2.0 * (i as f32 + 1.0), 0.0]).collect();
        assert!((effective_rank(&line, 3).unwrap() - 1.0).abs() < 1e-6);
        // Orthonormal rows of equal weight: rank D.
        let eye = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert!((effective_rank(&eye, 3).unwrap() - 3.0).abs() < 1e-9);
        // A larger random matrix: the Jacobi eigenvalues square-sum to the Frobenius norm.
        let mut state = 12345u64;
        let rows: Vec<f32> = (0..40 * 16)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 33) as f32 / (1u64 << 31) as f32) - 0.5
            })
            .collect();
        let s = singular_values(&rows, 16).unwrap();
        let fro: f64 = rows.iter().map(|&v| f64::from(v).powi(2)).sum();
        assert!((s.iter().map(|v| v * v).sum::<f64>() - fro).abs() < 1e-9 * fro);
        let r = effective_rank(&rows, 16).unwrap();
        assert!(r > 10.0 && r <= 16.0, "{r}");
    }

    #[test]
    fn hubness_of_known_lists() {
        // Every query ranks tile 0 first: one distinct top-1, tile 3 never retrieved.
        let ranked = vec![vec![0, 1], vec![0, 2], vec![0, 1], vec![0, 2]];
        let h = hubness(&ranked, 4, 10).unwrap();
        assert_eq!(h.k, 2);
        assert_eq!(h.max_occurrence, 4);
        assert!((h.never_retrieved - 0.25).abs() < 1e-12);
        // N_k = [4, 2, 2, 0]: mean 2, var 2, third moment (8 + 0 + 0 - 8) / 4 = 0.
        assert!(h.skewness.abs() < 1e-12);
        let ranked = vec![vec![0], vec![0], vec![0], vec![1]];
        // N_k = [3, 1, 0, 0]: mean 1, var (4 + 0 + 1 + 1) / 4 = 1.5, third (8 + 0 - 1 - 1) / 4 = 1.5.
        let h = hubness(&ranked, 4, 1).unwrap();
        assert!((h.skewness - 1.5 / 1.5f64.powf(1.5)).abs() < 1e-12);
        // Uniform use: skew 0.
        let ranked = vec![vec![0], vec![1], vec![2], vec![3]];
        assert!(hubness(&ranked, 4, 1).unwrap().skewness.abs() < 1e-12);
        assert!(hubness(&[vec![7]], 4, 1).is_err());
    }

    #[test]
    fn report_counts_distinct_first_hits() {
        let q = [1.0f32, 0.0, 0.0, 1.0, 1.0, 0.0];
        let d = [1.0f32, 0.0, 0.0, 1.0];
        let r = collapse_report(&[vec![0, 1], vec![1, 0], vec![0, 1]], &q, &d, 2).unwrap();
        assert_eq!(r.distinct_top1, 2);
        assert!((r.distinct_top1_share - 1.0).abs() < 1e-12);
        assert_eq!(r.queries.rows, 3);
        assert!(collapse_report(&[vec![0]], &q, &d, 2).is_err());
        assert!(collapse_report(&[vec![0]], &[f32::NAN, 0.0], &d, 2).is_err());
    }
}
