//! Exact k nearest neighbours by blocked matrix products.
//!
//! For squared L2, `||q - d||^2 = ||q||^2 + ||d||^2 - 2 q . d`; the inner products of a
//! chunk of queries with a block of database rows come from one matrix product (`gemm`,
//! f32), and every query keeps a bounded candidate buffer (module `topk`) that is fed
//! block after block. The database is never scored as a whole: the memory used is
//! `O(query_chunk * block_rows)` score floats per worker plus `O(k)` candidates per
//! query, not `O(N * queries)`, so databases far larger than one block (millions of
//! rows) are searched in the same memory.
//!
//! Parallelism: the work is cut into (query chunk x database shard) tasks run by rayon,
//! each with a single-threaded product; with few queries the database is sharded so
//! that every thread still has work, and the shards' candidates are merged exactly.
//! [`ParallelStrategy::GemmThreads`] instead runs each block product with gemm's own
//! threads (measured slower here, kept for comparison).
//!
//! Small batches (at most [`KnnConfig::stream_max_queries`] queries, by default
//! [`DEFAULT_STREAM_MAX_QUERIES`]) take the streaming path instead (module `stream`): one
//! pass over the database, each row scored against all the batch's queries while it is
//! in registers, so that a single query runs at memory speed rather than at the speed of
//! a matrix product with one row.
//!
//! Rows may be stored as f32 or f16 ([`RowData`], [`exact_knn_rows`]); f16 rows are
//! widened block by block in both paths, never as a whole.
//!
//! Results are deterministic: ties in distance go to the lower database row. The two
//! paths sum products in different orders, so their distances may differ in the last
//! bits (the neighbours only where two distances are that close).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, RetrievalError};
use crate::rows::{check_finite, squared_norms, Descriptors};
pub use crate::rows::{squared_norms_rows, RowData};
use crate::topk::TopK;
use magvlaq_kernels::gemm::inner_products;

mod stream;

/// Default database rows per block.
pub const DEFAULT_BLOCK_ROWS: usize = 1024;
/// Default queries per task: a score block is `query_chunk * block_rows` f32, 2 MiB with
/// the defaults.
pub const DEFAULT_QUERY_CHUNK: usize = 512;
/// A database shard (used when queries are too few to keep every thread busy) has at
/// least this many rows.
const MIN_SHARD_ROWS: usize = 4096;
/// Default [`KnnConfig::stream_max_queries`]: batches up to this size stream the database
/// once; larger ones use the blocked matrix products. Measured with `benches/index.rs`
/// (`MAGVLAQ_BENCH_SWEEP=1`, 1M x 512, 2 AVX-512 cores): streaming is faster up to
/// about 128 queries; 64 keeps a margin.
pub const DEFAULT_STREAM_MAX_QUERIES: usize = 64;

fn default_stream_max_queries() -> usize {
    DEFAULT_STREAM_MAX_QUERIES
}

/// How neighbours are ranked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// Squared Euclidean distance, smallest first (the protocol's metric).
    #[default]
    L2,
    /// Inner product, largest first (equals L2 ranking on unit vectors).
    InnerProduct,
}

/// How the search uses threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParallelStrategy {
    /// rayon tasks over query chunks (and database shards), single-threaded products.
    #[default]
    Tasks,
    /// One query chunk at a time; each block product uses gemm's rayon threads and the
    /// top-k update runs in parallel over queries.
    GemmThreads,
}

/// Search settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct KnnConfig {
    /// Ranking.
    pub metric: Metric,
    /// Database rows scored per matrix product (> 0).
    pub block_rows: usize,
    /// Queries scored per matrix product (> 0).
    pub query_chunk: usize,
    /// Worker threads; `None` uses the current rayon pool.
    pub threads: Option<usize>,
    /// Thread use.
    pub strategy: ParallelStrategy,
    /// Batches of at most this many queries take the streaming path (one pass over the
    /// database, memory bound); `0` always uses the blocked products.
    #[serde(default = "default_stream_max_queries")]
    pub stream_max_queries: usize,
}

impl Default for KnnConfig {
    fn default() -> Self {
        Self {
            metric: Metric::L2,
            block_rows: DEFAULT_BLOCK_ROWS,
            query_chunk: DEFAULT_QUERY_CHUNK,
            threads: None,
            strategy: ParallelStrategy::Tasks,
            stream_max_queries: DEFAULT_STREAM_MAX_QUERIES,
        }
    }
}

impl KnnConfig {
    /// The default settings with another metric.
    pub fn with_metric(metric: Metric) -> Self {
        Self { metric, ..Self::default() }
    }

    fn validate(&self) -> Result<()> {
        let bad = |reason: &str| Err(RetrievalError::BadConfig { reason: reason.to_string() });
        if self.block_rows == 0 {
            return bad("block_rows must be at least 1");
        }
        if self.query_chunk == 0 {
            return bad("query_chunk must be at least 1");
        }
        if self.threads == Some(0) {
            return bad("threads must be at least 1");
        }
        Ok(())
    }
}

/// Neighbours of every query: `indices[q]` and `distances[q]` hold `min(k, N)` entries,
/// best first. For [`Metric::L2`] the distances are squared L2 (clamped at 0), ascending;
/// for [`Metric::InnerProduct`] they are the inner products, descending.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct KnnResult {
    /// Database rows, `[q][min(k, N)]`.
    pub indices: Vec<Vec<usize>>,
    /// Distances or scores, `[q][min(k, N)]`.
    pub distances: Vec<Vec<f32>>,
}

impl KnnResult {
    /// Number of queries.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// Whether there are no queries.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }
}

/// Checks shared by the exact and the brute-force search: `k >= 1`, equal dimensions,
/// finite values.
pub(crate) fn check_search(database: &Descriptors<'_>, queries: &Descriptors<'_>, k: usize) -> Result<()> {
    if k == 0 {
        return Err(RetrievalError::ZeroK);
    }
    if queries.dim() != database.dim() {
        return Err(RetrievalError::DimMismatch { what: "queries", expected: database.dim(), found: queries.dim() });
    }
    check_finite("queries", queries.data(), queries.dim())
}

/// Exact k-NN of `queries` (`[q, D]`) in `database` (`[N, D]`), see the module docs.
/// `k > N` returns N neighbours; an empty database gives empty lists; `k = 0`, differing
/// dimensions and non-finite values are errors.
pub fn exact_knn(
    database: Descriptors<'_>,
    queries: Descriptors<'_>,
    k: usize,
    config: &KnnConfig,
) -> Result<KnnResult> {
    check_search(&database, &queries, k)?;
    check_finite("database descriptors", database.data(), database.dim())?;
    let norms = match config.metric {
        Metric::L2 => squared_norms("database descriptors", database.data(), database.dim())?,
        Metric::InnerProduct => Vec::new(),
    };
    search_checked(RowData::F32(database.data()), database.dim(), &norms, queries, k, config)
}

/// Exact k-NN over rows stored as f32 or f16.
///
/// `data`: `[N, dim]` rows; `norms`: `[N]` squared norms of the stored (for f16, the
/// f16-rounded) rows, as [`squared_norms_rows`] computes them (ignored for
/// [`Metric::InnerProduct`]); `queries`: `[q, dim]` -> the `min(k, N)` best rows per query,
/// as [`exact_knn`]. The results equal a brute force on the stored values widened to f32.
///
/// The rows are not checked for finiteness here (that would be a second pass over the
/// data): check them once when storing them, as [`squared_norms_rows`] does. A
/// non-finite row is never returned as a neighbour (its key fails every comparison),
/// unless fewer than k rows are finite.
pub fn exact_knn_rows(
    data: RowData<'_>,
    dim: usize,
    norms: &[f32],
    queries: Descriptors<'_>,
    k: usize,
    config: &KnnConfig,
) -> Result<KnnResult> {
    data.rows(dim)?;
    if k == 0 {
        return Err(RetrievalError::ZeroK);
    }
    if queries.dim() != dim {
        return Err(RetrievalError::DimMismatch { what: "queries", expected: dim, found: queries.dim() });
    }
    check_finite("queries", queries.data(), queries.dim())?;
    search_checked(data, dim, norms, queries, k, config)
}

/// As [`exact_knn`] with the database's squared norms already known (`[N]`; ignored for
/// the inner product) and its values already checked, as a `DescriptorStore` has them.
pub(crate) fn knn_with_norms(
    database: Descriptors<'_>,
    norms: &[f32],
    queries: Descriptors<'_>,
    k: usize,
    config: &KnnConfig,
) -> Result<KnnResult> {
    check_search(&database, &queries, k)?;
    search_checked(RowData::F32(database.data()), database.dim(), norms, queries, k, config)
}

/// The search on checked inputs: `data` holds whole rows of `dim > 0`, `k >= 1`, the
/// queries are finite and of dimension `dim`.
fn search_checked(
    data: RowData<'_>,
    dim: usize,
    norms: &[f32],
    queries: Descriptors<'_>,
    k: usize,
    config: &KnnConfig,
) -> Result<KnnResult> {
    config.validate()?;
    let rows = data.len() / dim.max(1);
    if config.metric == Metric::L2 && norms.len() != rows {
        return Err(RetrievalError::CountMismatch { what: "database norms", expected: rows, found: norms.len() });
    }
    let query_norms = match config.metric {
        Metric::L2 => squared_norms("queries", queries.data(), queries.dim())?,
        Metric::InnerProduct => Vec::new(),
    };
    if queries.is_empty() || rows == 0 {
        return Ok(KnnResult {
            indices: vec![Vec::new(); queries.rows()],
            distances: vec![Vec::new(); queries.rows()],
        });
    }
    // No query can have more than N neighbours: bound the buffers by N, not by k.
    let job = Job { data, dim, rows, norms, queries, k: k.min(rows), config };
    let run = || finish(job.run(), &query_norms, config.metric);
    match config.threads {
        // A pool of its own (built per call, ~0.1 ms) when asked for another thread count.
        Some(t) if t != rayon::current_num_threads() => Ok(rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .map_err(|e| RetrievalError::BadConfig { reason: format!("cannot start {t} threads: {e}") })?
            .install(run)),
        _ => Ok(run()),
    }
}

/// Turns the per-query buffers into sorted distances.
fn finish(tops: Vec<TopK>, query_norms: &[f32], metric: Metric) -> KnnResult {
    let (indices, distances) = tops
        .into_par_iter()
        .enumerate()
        .map(|(q, top)| {
            let best = top.finish();
            let rows = best.iter().map(|c| c.row).collect();
            let dists = match metric {
                Metric::L2 => {
                    let qn = query_norms.get(q).copied().unwrap_or(0.0);
                    // `+ 0.0` turns a -0 into +0.
                    best.iter().map(|c| (qn + c.key).max(0.0) + 0.0).collect()
                }
                Metric::InnerProduct => best.iter().map(|c| -c.key + 0.0).collect(),
            };
            (rows, dists)
        })
        .unzip();
    KnnResult { indices, distances }
}

/// One search, inputs checked and non-empty: `data` is `[rows, dim]`.
struct Job<'a> {
    data: RowData<'a>,
    dim: usize,
    rows: usize,
    norms: &'a [f32],
    queries: Descriptors<'a>,
    k: usize,
    config: &'a KnnConfig,
}

impl Job<'_> {
    fn run(&self) -> Vec<TopK> {
        if self.queries.rows() <= self.config.stream_max_queries {
            let stream = stream::Stream {
                data: self.data,
                dim: self.dim,
                rows: self.rows,
                norms: self.norms,
                queries: self.queries.data(),
                k: self.k,
                metric: self.config.metric,
            };
            return stream.run();
        }
        match self.config.strategy {
            ParallelStrategy::Tasks => self.run_tasks(),
            ParallelStrategy::GemmThreads => self.run_gemm_threads(),
        }
    }

    /// Scores query rows `queries` against database rows `rows`, block by block, into
    /// `tops` (one buffer per query), with the given product parallelism.
    fn scan(&self, queries: std::ops::Range<usize>, rows: std::ops::Range<usize>, tops: &mut [TopK], threads: usize) {
        let dim = self.dim;
        let q = &self.queries.data()[queries.start * dim..queries.end * dim];
        let m = queries.len();
        let block = self.config.block_rows.min(rows.len());
        let mut scores = vec![0.0f32; m * block];
        // f16 and int8 rows are widened one block at a time.
        let mut wide = if self.data.widens() { vec![0.0f32; block * dim] } else { Vec::new() };
        let mut start = rows.start;
        while start < rows.end {
            let end = (start + block).min(rows.end);
            let n = end - start;
            let s = &mut scores[..m * n];
            inner_products(q, self.data.rows_f32(start..end, dim, &mut wide), dim, s, threads);
            let offer = |(top, row): (&mut TopK, &[f32])| match self.config.metric {
                Metric::L2 => top.offer_l2(row, &self.norms[start..end], start),
                Metric::InnerProduct => top.offer_inner_product(row, start),
            };
            if threads > 1 {
                tops.par_iter_mut().zip(s.par_chunks(n)).for_each(offer);
            } else {
                tops.iter_mut().zip(s.chunks(n)).for_each(offer);
            }
            start = end;
        }
    }

    fn run_tasks(&self) -> Vec<TopK> {
        let threads = rayon::current_num_threads().max(1);
        let (nq, nd) = (self.queries.rows(), self.rows);
        let chunk = self.config.query_chunk.min(nq.div_ceil(threads)).max(1);
        let query_chunks = nq.div_ceil(chunk);
        let shards = if query_chunks >= threads {
            1
        } else {
            threads.div_ceil(query_chunks).min(nd.div_ceil(MIN_SHARD_ROWS)).max(1)
        };
        let shard_rows = nd.div_ceil(shards);
        let tasks: Vec<(usize, usize)> = (0..query_chunks).flat_map(|c| (0..shards).map(move |s| (c, s))).collect();
        let partial: Vec<Vec<TopK>> = tasks
            .into_par_iter()
            .map(|(c, s)| {
                let queries = c * chunk..((c + 1) * chunk).min(nq);
                let rows = (s * shard_rows).min(nd)..((s + 1) * shard_rows).min(nd);
                let mut tops = vec![TopK::new(self.k); queries.len()];
                self.scan(queries, rows, &mut tops, 1);
                tops
            })
            .collect();
        // Tasks are ordered chunk-major: merge each chunk's shards into its first.
        let mut out = Vec::with_capacity(nq);
        let mut it = partial.into_iter();
        for _ in 0..query_chunks {
            let Some(mut first) = it.next() else { break };
            for _ in 1..shards {
                if let Some(other) = it.next() {
                    first.iter_mut().zip(other).for_each(|(a, b)| a.merge(b));
                }
            }
            out.extend(first);
        }
        out
    }

    fn run_gemm_threads(&self) -> Vec<TopK> {
        let threads = rayon::current_num_threads().max(1);
        let (nq, nd) = (self.queries.rows(), self.rows);
        let mut tops = vec![TopK::new(self.k); nq];
        let chunk = self.config.query_chunk.min(nq);
        for (c, t) in tops.chunks_mut(chunk).enumerate() {
            let queries = c * chunk..(c * chunk + t.len());
            self.scan(queries, 0..nd, t, threads);
        }
        tops
    }
}

#[cfg(test)]
mod tests;
