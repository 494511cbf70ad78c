//! Approximate k-NN: an HNSW graph from the `usearch` crate (squared L2, f32 scalars).
//!
//! Keys are row numbers: [`Hnsw::build`] gives rows `0..N` keys `0..N` and [`Hnsw::add`]
//! appends the next ones, so results index the same rows as the exact search.
//!
//! Threads: building and batch searches run on the rayon pool. usearch serves a fixed
//! number of concurrent operations (one "thread context" each, reserved up front), and
//! its search breadth is one setting of the whole index. [`Hnsw`] is therefore `Send +
//! Sync` with two guards of its own, both held only for the span of one call into
//! usearch (never across rayon work, so nested use cannot deadlock):
//! - a counting semaphore with one permit per reserved context, so that any number of
//!   callers (an HTTP server's threads, several rayon pools) can search concurrently
//!   without running out of contexts;
//! - a read-write lock on the search breadth: searches at the index's current `ef`
//!   share it; one with another `ef` takes it exclusively to change the setting.
//!
//! Determinism: a graph built on a 1-thread pool is reproducible (usearch seeds its level
//! generators per context); with more threads the insertion order, hence the graph,
//! varies between runs (the recall does not, measurably). Searches of a given graph are
//! deterministic; ties in distance are ordered by row.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, PoisonError, RwLock};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use usearch::{Index, IndexOptions, MetricKind, ScalarKind};

use crate::error::{Result, RetrievalError};
use crate::knn::KnnResult;
use crate::rows::{check_finite, Descriptors, RowData};
use crate::topk::compare_keys;

/// Default HNSW connectivity M (neighbours per node and layer).
pub const DEFAULT_CONNECTIVITY: usize = 32;
/// Default search breadth when inserting (efConstruction).
pub const DEFAULT_EXPANSION_ADD: usize = 200;
/// Default search breadth when querying (efSearch); `benches/index.rs` measures recall@10
/// for a sweep of values.
pub const DEFAULT_EXPANSION_SEARCH: usize = 128;
/// Progress is reported every this many inserted rows (and once at the end).
const PROGRESS_EVERY: usize = 1024;
/// Attempts to search at a shared `ef` before doing it under the exclusive lock.
const EF_RETRIES: usize = 4;
/// Smallest buffer `from_bytes` hands to usearch (its header is 64 bytes).
const MIN_SERIALISED_BYTES: usize = 64;
/// What a graph usearch refuses to read is called (usearch's own message is not used: for
/// some damaged graphs it is not safe to read).
const USEARCH_REFUSED: &str = "usearch cannot read the graph";

/// HNSW build and search settings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct HnswParams {
    /// Connectivity M: graph neighbours per node and layer (> 0).
    pub connectivity: usize,
    /// Search breadth while inserting, efConstruction (> 0).
    pub expansion_add: usize,
    /// Default search breadth of queries, efSearch (> 0).
    pub expansion_search: usize,
}

impl Default for HnswParams {
    fn default() -> Self {
        Self {
            connectivity: DEFAULT_CONNECTIVITY,
            expansion_add: DEFAULT_EXPANSION_ADD,
            expansion_search: DEFAULT_EXPANSION_SEARCH,
        }
    }
}

impl HnswParams {
    fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("connectivity", self.connectivity),
            ("expansion_add", self.expansion_add),
            ("expansion_search", self.expansion_search),
        ] {
            if v == 0 {
                return Err(RetrievalError::BadConfig { reason: format!("HNSW {name} must be at least 1") });
            }
        }
        Ok(())
    }
}

/// A counting semaphore (std has none): at most `permits` holders at a time.
#[derive(Debug)]
struct Permits {
    free: Mutex<usize>,
    freed: Condvar,
}

impl Permits {
    fn new(permits: usize) -> Self {
        Self { free: Mutex::new(permits), freed: Condvar::new() }
    }

    /// Runs `f` holding one permit. A poisoned lock is recovered: the count it guards is
    /// only ever changed by the two lines below, which cannot panic.
    fn with<T>(&self, f: impl FnOnce() -> T) -> T {
        {
            let mut free = self.free.lock().unwrap_or_else(PoisonError::into_inner);
            while *free == 0 {
                free = self.freed.wait(free).unwrap_or_else(PoisonError::into_inner);
            }
            *free -= 1;
        }
        // Released on unwind too, so that a panicking caller does not leak its permit.
        struct Release<'a>(&'a Permits);
        impl Drop for Release<'_> {
            fn drop(&mut self) {
                *self.0.free.lock().unwrap_or_else(PoisonError::into_inner) += 1;
                self.0.freed.notify_one();
            }
        }
        let _release = Release(self);
        f()
    }
}

/// An HNSW graph over rows of `dim` floats, keys = row numbers. See the module docs for
/// the thread-safety design.
pub struct Hnsw {
    index: Index,
    dim: usize,
    params: HnswParams,
    /// One permit per reserved usearch thread context.
    permits: Permits,
    /// Guards the index-wide search breadth (see the module docs).
    ef: RwLock<()>,
}

impl std::fmt::Debug for Hnsw {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Hnsw").field("len", &self.len()).field("dim", &self.dim).field("params", &self.params).finish()
    }
}

/// usearch errors, with the operation that failed.
fn usearch_error<E: std::fmt::Display>(op: &'static str) -> impl FnOnce(E) -> RetrievalError {
    move |e| RetrievalError::Hnsw { op, reason: e.to_string() }
}

/// Thread contexts to reserve: enough for the rayon pool and for every hardware thread.
fn context_count() -> usize {
    let hw = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    rayon::current_num_threads().max(hw).max(1)
}

impl Hnsw {
    /// An empty graph.
    fn empty(dim: usize, params: &HnswParams) -> Result<Self> {
        if dim == 0 {
            return Err(RetrievalError::ZeroDimension);
        }
        params.validate()?;
        let options = IndexOptions {
            dimensions: dim,
            metric: MetricKind::L2sq,
            quantization: ScalarKind::F32,
            connectivity: params.connectivity,
            expansion_add: params.expansion_add,
            expansion_search: params.expansion_search,
            multi: false,
        };
        let index = Index::new(&options).map_err(usearch_error("create"))?;
        Ok(Self::wrap(index, dim, params.clone()))
    }

    fn wrap(index: Index, dim: usize, params: HnswParams) -> Self {
        Self { index, dim, params, permits: Permits::new(context_count()), ef: RwLock::new(()) }
    }

    /// Builds a graph over `data` (`[N, dim]`, finite values): row `i` gets key `i`. Rows
    /// are inserted in parallel on the rayon pool; `progress(done, N)` is called every
    /// [`PROGRESS_EVERY`] rows and at the end, from any thread.
    pub fn build(
        data: RowData<'_>,
        dim: usize,
        params: &HnswParams,
        progress: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<Self> {
        let mut graph = Self::empty(dim, params)?;
        graph.add(data, dim, progress)?;
        Ok(graph)
    }

    /// Appends `data` (`[n, dim]`, finite values) with keys `len..len + n`; `progress(done,
    /// n)` as for [`Hnsw::build`]. On an error the graph may hold part of the rows: drop
    /// it and rebuild.
    pub fn add(&mut self, data: RowData<'_>, dim: usize, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<()> {
        if dim != self.dim {
            return Err(RetrievalError::DimMismatch { what: "HNSW rows", expected: self.dim, found: dim });
        }
        let n = data.rows(dim)?;
        if let RowData::F32(d) = data {
            check_finite("HNSW rows", d, dim)?;
        }
        let base = self.len();
        let contexts = context_count();
        self.index.reserve_capacity_and_threads(base + n, contexts).map_err(usearch_error("reserve"))?;
        self.permits = Permits::new(contexts);
        let done = AtomicUsize::new(0);
        let this = &*self;
        (0..n).into_par_iter().try_for_each_init(
            || vec![0.0f32; if data.widens() { dim } else { 0 }],
            |wide, i| -> Result<()> {
                let row = data.rows_f32(i..i + 1, dim, wide);
                if data.widens() {
                    check_finite("HNSW rows", row, dim).map_err(|e| match e {
                        RetrievalError::NotFinite { what, col, value, .. } => {
                            RetrievalError::NotFinite { what, row: i, col, value }
                        }
                        other => other,
                    })?;
                }
                let key = (base + i) as u64;
                this.permits.with(|| this.index.add(key, row)).map_err(usearch_error("add"))?;
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                if d.is_multiple_of(PROGRESS_EVERY) && d < n {
                    progress(d, n);
                }
                Ok(())
            },
        )?;
        progress(n, n);
        Ok(())
    }

    /// Number of rows in the graph.
    pub fn len(&self) -> usize {
        self.index.size()
    }

    /// Whether the graph holds no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Row dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The build and default search settings.
    pub fn params(&self) -> &HnswParams {
        &self.params
    }

    /// Approximate k-NN: queries `[q, dim]` -> `min(k, len)` rows per query (fewer when
    /// the graph search finds fewer), squared-L2 distances ascending, ties by row, at
    /// search breadth `ef` (`None`: [`HnswParams::expansion_search`]; raised to `k` when
    /// smaller). Queries run in parallel on the rayon pool.
    pub fn search(&self, queries: Descriptors<'_>, k: usize, ef: Option<usize>) -> Result<KnnResult> {
        if k == 0 {
            return Err(RetrievalError::ZeroK);
        }
        if queries.dim() != self.dim {
            return Err(RetrievalError::DimMismatch { what: "queries", expected: self.dim, found: queries.dim() });
        }
        check_finite("queries", queries.data(), queries.dim())?;
        let ef = ef.unwrap_or(self.params.expansion_search);
        if ef == 0 {
            return Err(RetrievalError::BadConfig { reason: "HNSW search breadth ef must be at least 1".into() });
        }
        let ef = ef.max(k);
        let len = self.len();
        let one = |q: &[f32]| -> Result<(Vec<usize>, Vec<f32>)> {
            let m = self.search_one(q, k.min(len), ef)?;
            let mut pairs = Vec::with_capacity(m.keys.len());
            for (&key, &dist) in m.keys.iter().zip(&m.distances) {
                let row = usize::try_from(key).ok().filter(|&r| r < len).ok_or_else(|| RetrievalError::Hnsw {
                    op: "search",
                    reason: format!("key {key} is not a row of the {len}-row graph"),
                })?;
                // `+ 0.0` turns a -0 into +0, as the exact search does.
                pairs.push((row, dist.max(0.0) + 0.0));
            }
            pairs.sort_by(|a, b| compare_keys(f64::from(a.1), f64::from(b.1)).then(a.0.cmp(&b.0)));
            Ok(pairs.into_iter().unzip())
        };
        // One query runs on the calling thread: no hand-over to the pool and back.
        let lists: Vec<(Vec<usize>, Vec<f32>)> = if queries.rows() <= 1 {
            queries.data().chunks_exact(self.dim).map(one).collect::<Result<_>>()?
        } else {
            queries.data().par_chunks_exact(self.dim).map(one).collect::<Result<_>>()?
        };
        let (indices, distances) = lists.into_iter().unzip();
        Ok(KnnResult { indices, distances })
    }

    /// One usearch query at breadth `ef`, holding a context permit and the breadth lock
    /// for this call only.
    fn search_one(&self, q: &[f32], k: usize, ef: usize) -> Result<usearch::ffi::Matches> {
        if k == 0 {
            return Ok(usearch::ffi::Matches { keys: Vec::new(), distances: Vec::new() });
        }
        self.permits.with(|| {
            for _ in 0..EF_RETRIES {
                {
                    let _shared = self.ef.read().unwrap_or_else(PoisonError::into_inner);
                    if self.index.expansion_search() == ef {
                        return self.index.search(q, k).map_err(usearch_error("search"));
                    }
                }
                let _exclusive = self.ef.write().unwrap_or_else(PoisonError::into_inner);
                self.index.change_expansion_search(ef);
            }
            // Other callers keep changing the breadth: search exclusively.
            let _exclusive = self.ef.write().unwrap_or_else(PoisonError::into_inner);
            self.index.change_expansion_search(ef);
            self.index.search(q, k).map_err(usearch_error("search"))
        })
    }

    /// usearch's serialisation of the graph (vectors included).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut buf = vec![0u8; self.index.serialized_length()];
        self.index.save_to_buffer(&mut buf).map_err(usearch_error("save"))?;
        Ok(buf)
    }

    /// Restores a graph written by [`Hnsw::to_bytes`], expecting rows of `dim` floats and
    /// the connectivity of `params` (whose search breadths are applied). Cheap checks
    /// reject short, garbage or mismatched buffers with [`RetrievalError::HnswBytes`]:
    /// the header (metric squared L2, f32, one vector per key, `dim`), the length, and
    /// that the keys are exactly `0..len`, and the whole layout of the graph
    /// ([`layout::check_layout`]: every neighbour list within its capacity, every
    /// neighbour slot a node), so that damaged links are refused before usearch reads them.
    pub fn from_bytes(bytes: &[u8], dim: usize, params: &HnswParams) -> Result<Self> {
        let bad = |reason: String| RetrievalError::HnswBytes { reason };
        if dim == 0 {
            return Err(RetrievalError::ZeroDimension);
        }
        params.validate()?;
        if bytes.len() < MIN_SERIALISED_BYTES {
            return Err(bad(format!("{} bytes is shorter than a usearch header", bytes.len())));
        }
        // The whole layout first: usearch's own readers trust the links, and some of their
        // error messages for damaged graphs are not safe to read (formatting one crashed).
        let rows = bytes.get(..4).map_or(0, |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
        layout::check_layout(bytes, rows, dim * std::mem::size_of::<f32>())
            .map_err(|reason| bad(format!("damaged graph: {reason}")))?;
        let meta = Index::metadata_from_buffer(bytes).map_err(|_| bad(USEARCH_REFUSED.into()))?;
        if meta.dimensions != dim as u64 {
            return Err(bad(format!("graph of dimension {}, expected {dim}", meta.dimensions)));
        }
        if meta.metric != MetricKind::L2sq || meta.quantization != ScalarKind::F32 || meta.multi {
            return Err(bad(format!(
                "graph is {:?} / {:?} / multi = {}, expected L2sq / F32 / single",
                meta.metric, meta.quantization, meta.multi
            )));
        }
        if meta.count_deleted != 0 {
            return Err(bad(format!("graph has {} deleted entries", meta.count_deleted)));
        }
        let count = usize::try_from(meta.count_present).map_err(|_| bad("row count overflows usize".into()))?;
        // The vectors alone take count * dim * 4 bytes.
        let min_len = count.checked_mul(dim).and_then(|v| v.checked_mul(4));
        if min_len.is_none_or(|m| bytes.len() < m) {
            return Err(bad(format!("{} bytes cannot hold {count} rows of {dim} floats", bytes.len())));
        }
        if count != rows {
            return Err(bad(format!("header of {count} rows, matrix of {rows}")));
        }
        let mut graph = Self::empty(dim, params)?;
        graph.index.load_from_buffer(bytes).map_err(|_| bad(USEARCH_REFUSED.into()))?;
        let index = &graph.index;
        if index.size() != count || index.dimensions() != dim {
            return Err(bad(format!("loaded {} rows of dimension {}", index.size(), index.dimensions())));
        }
        if index.serialized_length() != bytes.len() {
            return Err(bad(format!(
                "{} bytes for a graph that serialises to {}",
                bytes.len(),
                index.serialized_length()
            )));
        }
        if index.connectivity() != params.connectivity {
            return Err(bad(format!("connectivity {}, expected {}", index.connectivity(), params.connectivity)));
        }
        if let Some(missing) = (0..count).into_par_iter().find_any(|&k| !index.contains(k as u64)) {
            return Err(bad(format!("key {missing} is missing: keys are not the rows 0..{count}")));
        }
        index.change_expansion_add(params.expansion_add);
        index.change_expansion_search(params.expansion_search);
        let contexts = context_count();
        index.reserve_capacity_and_threads(count, contexts).map_err(usearch_error("reserve"))?;
        graph.permits = Permits::new(contexts);
        Ok(graph)
    }
}

/// Mean over queries of `|top-k approx ∩ top-k exact| / min(k, |exact|)`, as a fraction:
/// `approx` and `exact` are `[q][..]` results of the same queries. A query whose exact
/// list is empty counts as 1; no queries (or `k = 0`) give 1.
pub fn recall_against(approx: &KnnResult, exact: &KnnResult, k: usize) -> f64 {
    let n = approx.indices.len().min(exact.indices.len());
    if n == 0 || k == 0 {
        return 1.0;
    }
    let total: f64 = approx
        .indices
        .iter()
        .zip(&exact.indices)
        .map(|(a, e)| {
            let e = &e[..e.len().min(k)];
            if e.is_empty() {
                return 1.0;
            }
            let hits = a.iter().take(k).filter(|r| e.contains(r)).count();
            hits as f64 / e.len() as f64
        })
        .sum();
    total / n as f64
}

mod layout;

#[cfg(test)]
mod tests;
