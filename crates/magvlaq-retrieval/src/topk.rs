//! Bounded per-query candidate buffers for top-k selection merged across blocks.
//!
//! A buffer keeps candidates `(key, row)` where a smaller key is better. Rows stream in
//! increasing order within one buffer, so a strict `key < threshold` test, with the
//! threshold being the current k-th best key, never drops a candidate that the
//! deterministic order (key, then lower row) would keep. When the buffer reaches its
//! capacity it is compacted to the k best with `select_nth_unstable`; the final answer is
//! sorted. Buffers built over different row ranges are merged exactly.

use std::cmp::Ordering;

/// Capacity of a buffer as a multiple of k ...
const CAPACITY_FACTOR: usize = 2;
/// ... and at least this many slots beyond k, so small k compacts rarely.
const MIN_SLACK: usize = 32;
/// Width of the chunks tested at once (branch-free "any key below the threshold").
const SCAN_CHUNK: usize = 32;

/// One candidate neighbour: ordering key (smaller is better) and database row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Candidate {
    pub key: f32,
    pub row: usize,
}

/// The deterministic order: key ascending (-0 and +0 equal), ties by lower row.
pub(crate) fn order(a: &Candidate, b: &Candidate) -> Ordering {
    compare_keys(f64::from(a.key), f64::from(b.key)).then(a.row.cmp(&b.row))
}

/// Numeric order with -0 = +0 (a zero product's sign is an accident of summation order);
/// otherwise IEEE total order (NaN, which checked inputs cannot produce, sorts last).
pub(crate) fn compare_keys(a: f64, b: f64) -> Ordering {
    if a == b {
        Ordering::Equal
    } else {
        a.total_cmp(&b)
    }
}

/// The best `k` candidates seen so far (plus not yet compacted extras).
#[derive(Debug, Clone)]
pub(crate) struct TopK {
    k: usize,
    cap: usize,
    buf: Vec<Candidate>,
    threshold: f32,
}

impl TopK {
    /// An empty buffer for `k >= 1` neighbours.
    pub fn new(k: usize) -> Self {
        let cap = k.saturating_mul(CAPACITY_FACTOR).max(k.saturating_add(MIN_SLACK));
        Self { k, cap, buf: Vec::new(), threshold: f32::INFINITY }
    }

    /// Keeps the k best and updates the threshold.
    fn compact(&mut self) {
        if self.buf.len() > self.k {
            self.buf.select_nth_unstable_by(self.k - 1, order);
            self.buf.truncate(self.k);
        }
        if self.buf.len() == self.k {
            // After select_nth the k-th element is at k-1 and the others are not worse.
            self.threshold = self.buf.iter().map(|c| c.key).fold(f32::NEG_INFINITY, f32::max);
        }
    }

    #[inline]
    fn take(&mut self, key: f32, row: usize) {
        self.buf.push(Candidate { key, row });
        if self.buf.len() >= self.cap {
            self.compact();
        }
    }

    /// Offers one block for the squared L2 metric: `scores[j] = q . d_j`, `norms[j] =
    /// ||d_j||^2`, rows `base + j`. The key is `||d_j||^2 - 2 q . d_j` (the query norm is
    /// constant per query and added at the end).
    pub fn offer_l2(&mut self, scores: &[f32], norms: &[f32], base: usize) {
        self.offer_with(scores, norms, base, |s, n| n - 2.0 * s);
    }

    /// Offers one block for the inner-product metric: the key is `-q . d_j` (`norms` is
    /// not read).
    pub fn offer_inner_product(&mut self, scores: &[f32], base: usize) {
        self.offer_with(scores, scores, base, |s, _| -s);
    }

    /// Scans chunks of [`SCAN_CHUNK`] keys with a branch-free "any below threshold" test
    /// (a boolean OR reduction, which vectorises; a float min reduction would not), and
    /// only looks at single keys in the rare chunks that pass.
    #[inline(always)]
    fn offer_with(&mut self, scores: &[f32], norms: &[f32], base: usize, key: impl Fn(f32, f32) -> f32) {
        let len = scores.len().min(norms.len());
        let (scores, norms) = (&scores[..len], &norms[..len]);
        let whole = len - len % SCAN_CHUNK;
        for (c, (s, n)) in
            scores[..whole].chunks_exact(SCAN_CHUNK).zip(norms[..whole].chunks_exact(SCAN_CHUNK)).enumerate()
        {
            let threshold = self.threshold;
            let mut any = false;
            for l in 0..SCAN_CHUNK {
                any |= key(s[l], n[l]) < threshold;
            }
            if any {
                for l in 0..SCAN_CHUNK {
                    let k = key(s[l], n[l]);
                    if k < self.threshold {
                        self.take(k, base + c * SCAN_CHUNK + l);
                    }
                }
            }
        }
        for j in whole..len {
            let k = key(scores[j], norms[j]);
            if k < self.threshold {
                self.take(k, base + j);
            }
        }
    }

    /// Merges a buffer built over other rows (exact, whatever the row ranges).
    pub fn merge(&mut self, other: TopK) {
        self.buf.extend(other.buf);
        self.compact();
    }

    /// The at most k best candidates, sorted by (key, row).
    pub fn finish(mut self) -> Vec<Candidate> {
        self.compact();
        self.buf.sort_unstable_by(order);
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::XorShift;

    fn reference(keys: &[f32], k: usize) -> Vec<Candidate> {
        let mut all: Vec<Candidate> = keys.iter().enumerate().map(|(row, &key)| Candidate { key, row }).collect();
        all.sort_by(order);
        all.truncate(k);
        all
    }

    #[test]
    fn streaming_and_merging_equal_full_sort() {
        let mut rng = XorShift::new(5);
        // Few distinct values so that ties are everywhere.
        let keys: Vec<f32> = (0..1000).map(|_| (rng.next_u64() % 7) as f32).collect();
        for k in [1, 3, 10, 64, 999, 1000, 1500] {
            let mut whole = TopK::new(k);
            for (b, chunk) in keys.chunks(37).enumerate() {
                whole.offer_inner_product(&chunk.iter().map(|v| -v).collect::<Vec<_>>(), b * 37);
            }
            assert_eq!(whole.finish(), reference(&keys, k), "k = {k}");

            // Two shards, merged in either order.
            let (lo, hi) = keys.split_at(400);
            let zeros = vec![0.0f32; 1000];
            let mut a = TopK::new(k);
            a.offer_l2(&lo.iter().map(|v| -v / 2.0).collect::<Vec<_>>(), &zeros[..400], 0);
            let mut b = TopK::new(k);
            b.offer_l2(&hi.iter().map(|v| -v / 2.0).collect::<Vec<_>>(), &zeros[400..], 400);
            let mut ab = b.clone();
            ab.merge(a.clone());
            a.merge(b);
            assert_eq!(a.finish(), reference(&keys, k));
            assert_eq!(ab.finish(), reference(&keys, k));
        }
    }
}
