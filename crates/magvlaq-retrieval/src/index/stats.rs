//! `magvlaq index stats`: what an index holds, and how well its approximate search
//! agrees with the exact one on queries near its own rows.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::{Index, SearchMode};
use crate::error::{Result, RetrievalError};
use crate::hnsw::{recall_against, HnswParams};
use crate::rows::{l2_normalise_rows, Descriptors};

/// Default number of probe queries.
pub const DEFAULT_STATS_QUERIES: usize = 200;
/// The most probe queries `stats` draws (each is a descriptor; more would only cost time
/// and memory: recall@10 over 100,000 probes is exact to 0.3 points).
pub const MAX_STATS_QUERIES: usize = 100_000;
/// Default noise added to each sampled row (per-component standard deviation, before
/// re-normalising), so that a probe is near a row without being it.
pub const DEFAULT_STATS_NOISE: f32 = 0.02;
/// Recall is measured at this k.
pub const STATS_K: usize = 10;

/// How the approximate search is probed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatsOptions {
    pub queries: usize,
    pub noise: f32,
    pub seed: u64,
    /// HNSW search breadth (None: the graph's default).
    pub ef: Option<usize>,
}

impl Default for StatsOptions {
    fn default() -> Self {
        Self { queries: DEFAULT_STATS_QUERIES, noise: DEFAULT_STATS_NOISE, seed: 0, ef: None }
    }
}

/// The approximate search against the exact one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ApproxStats {
    pub params: HnswParams,
    pub ef: Option<usize>,
    pub queries: usize,
    /// Mean overlap of the top-10 sets, in [0, 1].
    pub recall_at_10: f64,
    pub exact_ms_per_query: f64,
    pub hnsw_ms_per_query: f64,
}

/// What `index stats` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexStats {
    pub rows: usize,
    pub dim: usize,
    pub dtype: super::Dtype,
    pub generation: u64,
    pub model_hash: String,
    pub map_types: Vec<String>,
    /// Bytes of the current generation's files.
    pub bytes_on_disk: u64,
    /// UTM extent of the tiles, `[min_east, min_north, max_east, max_north]` (first zone).
    pub extent: Option<[f64; 4]>,
    pub approx: Option<ApproxStats>,
}

/// splitmix64: the probe draws, seeded.
struct Draws(u64);

impl Draws {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box-Muller).
    fn normal(&mut self) -> f32 {
        let u = self.unit().max(f64::MIN_POSITIVE);
        let v = self.unit();
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }
}

impl Index {
    /// Probe queries: `n` rows drawn with replacement, each plus Gaussian noise, re-normalised.
    pub fn probe_queries(&self, n: usize, noise: f32, seed: u64) -> Vec<f32> {
        let dim = self.dim();
        let mut d = Draws(seed ^ 0x5EED_F1DE);
        if self.is_empty() {
            return Vec::new();
        }
        let mut out = Vec::with_capacity(n.saturating_mul(dim));
        for _ in 0..n {
            let r = (d.next() % self.len() as u64) as usize;
            let row = self.values().row_f32(r, dim);
            out.extend(row.iter().map(|&v| v + noise * d.normal()));
        }
        l2_normalise_rows(&mut out, dim);
        out
    }

    /// Counts, sizes, extent and (with a graph) the approximate search's recall@10
    /// against exact search on probe queries.
    pub fn stats(&self, opts: &StatsOptions) -> Result<IndexStats> {
        if opts.queries > MAX_STATS_QUERIES {
            return Err(RetrievalError::BadConfig {
                reason: format!("{} probe queries: at most {MAX_STATS_QUERIES}", opts.queries),
            });
        }
        let s = self.schema();
        let mut bytes = s.files.descriptors.bytes + s.files.tiles.bytes;
        if let Some(h) = &s.files.hnsw {
            bytes += h.file.bytes;
        }
        let extent = self.tiles().first().map(|first| {
            let mut e = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
            for t in self.tiles().iter().filter(|t| t.zone == first.zone) {
                e = [e[0].min(t.east), e[1].min(t.north), e[2].max(t.east), e[3].max(t.north)];
            }
            e
        });
        let approx = match (&s.files.hnsw, self.is_empty() || opts.queries == 0) {
            (Some(entry), false) => {
                let q = self.probe_queries(opts.queries, opts.noise, opts.seed);
                let queries = Descriptors::new(&q, self.dim())?;
                let t0 = Instant::now();
                let (exact, _) = self.search_with(queries, STATS_K, SearchMode::Exact, None)?;
                let exact_s = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let (approx, _) = self.search_with(queries, STATS_K, SearchMode::Approx, opts.ef)?;
                let hnsw_s = t1.elapsed().as_secs_f64();
                let n = opts.queries as f64;
                Some(ApproxStats {
                    params: entry.params.clone(),
                    ef: opts.ef,
                    queries: opts.queries,
                    recall_at_10: recall_against(&approx, &exact, STATS_K),
                    exact_ms_per_query: exact_s * 1e3 / n,
                    hnsw_ms_per_query: hnsw_s * 1e3 / n,
                })
            }
            _ => None,
        };
        Ok(IndexStats {
            rows: s.rows,
            dim: s.dim,
            dtype: s.dtype,
            generation: s.generation,
            model_hash: s.model.hash.clone(),
            map_types: s.map_types.clone(),
            bytes_on_disk: bytes,
            extent,
            approx,
        })
    }
}
