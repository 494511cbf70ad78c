//! The streaming search for small query batches: one pass over the database.
//!
//! The rows are cut into contiguous shards run by rayon; inside a shard, blocks of
//! [`STREAM_BLOCK_ROWS`] rows are scored against all the batch's queries at once
//! (module `kernel`: each row is multiplied with every query while it is in registers),
//! and each query's scores go straight into its bounded candidate buffer, whose
//! threshold test skips nearly every row. The shards' buffers are merged exactly. With
//! few queries the work per row byte is small, so the search runs at memory speed.
//!
//! f16 rows are widened as they are loaded into registers (module `kernel`) when the batch
//! fits one register tile of queries; otherwise (or on CPUs without the instructions) one
//! block at a time into a per-shard f32 buffer, so that each row is widened once.

use rayon::prelude::*;

use super::Metric;
use crate::rows::RowData;
use crate::topk::TopK;
use magvlaq_kernels::knn::{dot_block, dot_block_f16, dot_block_i8, Kernel};

/// Rows scored per kernel call (128 KiB of f32 at D = 512: in L2, the tile in L1).
pub(crate) const STREAM_BLOCK_ROWS: usize = 64;
/// Shards per thread, so that uneven thread speeds even out.
const SHARDS_PER_THREAD: usize = 4;
/// A shard has at least this many rows (below it, the per-shard buffers cost more than
/// the parallelism gains).
const MIN_STREAM_SHARD_ROWS: usize = 2048;

/// Inputs of one streaming search, checked by the caller: `data` `[n, dim]`, `norms`
/// `[n]` (L2 only), `queries` `[q, dim]`, `1 <= k <= n`.
pub(crate) struct Stream<'a> {
    pub data: RowData<'a>,
    pub dim: usize,
    pub rows: usize,
    pub norms: &'a [f32],
    pub queries: &'a [f32],
    pub k: usize,
    pub metric: Metric,
}

impl Stream<'_> {
    /// One candidate buffer per query over all rows.
    pub(crate) fn run(&self) -> Vec<TopK> {
        let kernel = Kernel::detect();
        let threads = rayon::current_num_threads().max(1);
        let shards = (threads * SHARDS_PER_THREAD).min(self.rows.div_ceil(MIN_STREAM_SHARD_ROWS)).max(1);
        // Whole blocks per shard, so that no shard ends in a short block but the last.
        let shard_rows = self.rows.div_ceil(shards).div_ceil(STREAM_BLOCK_ROWS) * STREAM_BLOCK_ROWS;
        let partial: Vec<Vec<TopK>> = (0..shards)
            .into_par_iter()
            .map(|s| {
                let start = (s * shard_rows).min(self.rows);
                let end = ((s + 1) * shard_rows).min(self.rows);
                self.scan(kernel, start..end)
            })
            .collect();
        let mut it = partial.into_iter();
        let mut first = it.next().unwrap_or_default();
        for other in it {
            first.iter_mut().zip(other).for_each(|(a, b)| a.merge(b));
        }
        first
    }

    /// Candidate buffers of all queries over rows `rows`.
    fn scan(&self, kernel: Kernel, rows: std::ops::Range<usize>) -> Vec<TopK> {
        let (dim, nq) = (self.dim, self.queries.len() / self.dim.max(1));
        let mut tops = vec![TopK::new(self.k); nq];
        if rows.is_empty() {
            return tops;
        }
        let block = STREAM_BLOCK_ROWS.min(rows.len());
        let mut scores = vec![0.0f32; nq * block];
        // f16 and int8 rows are widened in registers when each is loaded once (one query
        // group), else once per block into `wide` (every group then reads f32 from cache).
        let in_registers = kernel.reads_f16() && nq <= kernel.tile_queries();
        let widen = self.data.widens() && !in_registers;
        let mut wide = if widen { vec![0.0f32; block * dim] } else { Vec::new() };
        let mut start = rows.start;
        while start < rows.end {
            let end = (start + block).min(rows.end);
            let n = end - start;
            let s = &mut scores[..nq * n];
            match self.data {
                RowData::F16(h) if in_registers => {
                    dot_block_f16(kernel, self.queries, &h[start * dim..end * dim], dim, s);
                }
                RowData::I8 { q, scales } if in_registers => {
                    dot_block_i8(kernel, self.queries, &q[start * dim..end * dim], &scales[start..end], dim, s);
                }
                _ => dot_block(kernel, self.queries, self.data.rows_f32(start..end, dim, &mut wide), dim, s),
            }
            match self.metric {
                Metric::L2 => {
                    let norms = &self.norms[start..end];
                    tops.iter_mut().zip(s.chunks_exact(n)).for_each(|(t, row)| t.offer_l2(row, norms, start));
                }
                Metric::InnerProduct => {
                    tops.iter_mut().zip(s.chunks_exact(n)).for_each(|(t, row)| t.offer_inner_product(row, start));
                }
            }
            start = end;
        }
        tops
    }
}
