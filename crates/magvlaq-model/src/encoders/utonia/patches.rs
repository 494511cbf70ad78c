//! Patch layout of serialised points for patch attention: which sorted point fills each
//! padded slot, which slot each point reads its output from, and the groups of equal-size
//! patches the attention runs on.

use serde::{Deserialize, Serialize};

/// How the patch size of a stage follows the clouds of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PatchRule {
    /// The reference without flash attention (its CPU path): the patch size of the whole
    /// batch is `min(smallest cloud's point count, patch size)`.
    #[default]
    BatchMin,
    /// The reference with flash attention (variable-length patches): each cloud keeps the
    /// configured patch size and a cloud with `n <= K` points is one patch of n, so a cloud's
    /// output does not depend on the clouds batched with it.
    PerCloud,
}

/// `count` consecutive patches of `len` slots (the attention kernels' grouping, defined
/// where they are).
pub use magvlaq_kernels::PatchGroup;

/// The padded sequence of one serialisation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatchLayout {
    /// `[P]` point index filling each padded slot.
    pub gather: Vec<usize>,
    /// `[N]` slot whose output each point takes (its real, unpadded slot).
    pub scatter: Vec<usize>,
    /// Consecutive groups partitioning the P slots.
    pub groups: Vec<PatchGroup>,
}

/// Sorted positions `0..n` of one cloud padded to whole patches of `k`: a cloud with
/// `n <= k` points is one patch of n; otherwise it is padded to `ceil(n / k) * k` slots and
/// padded slot j takes sorted position `j - k` (a copy from the previous patch).
pub fn padded_positions(n: usize, k: usize) -> Vec<usize> {
    if n <= k {
        return (0..n).collect();
    }
    let padded = n.div_ceil(k) * k;
    (0..padded).map(|j| if j < n { j } else { j - k }).collect()
}

impl PatchLayout {
    /// The layout of sorted `order` (points grouped by cloud, `offsets` cumulative ends)
    /// with maximum patch size `patch`.
    pub fn new(order: &[usize], offsets: &[usize], patch: usize, rule: PatchRule) -> Self {
        let n = order.len();
        let counts: Vec<(usize, usize)> = offsets
            .iter()
            .scan(0, |start, &end| {
                let r = (*start, end - *start);
                *start = end;
                Some(r)
            })
            .collect();
        let min_count = counts.iter().map(|c| c.1).min().unwrap_or(0);
        let mut layout = Self { gather: Vec::with_capacity(n), scatter: vec![0; n], groups: Vec::new() };
        match rule {
            PatchRule::BatchMin => {
                let k = patch.min(min_count).max(1);
                for &(start, count) in &counts {
                    layout.push_cloud(order, start, count, k);
                }
                layout.groups.push(PatchGroup { len: k, count: layout.gather.len() / k });
            }
            PatchRule::PerCloud => {
                let (big, mut small): (Vec<_>, Vec<_>) = counts.iter().partition(|c| c.1 > patch);
                for &(start, count) in &big {
                    layout.push_cloud(order, start, count, patch);
                }
                if !big.is_empty() {
                    layout.groups.push(PatchGroup { len: patch, count: layout.gather.len() / patch });
                }
                small.sort_by_key(|c| c.1);
                let first_small = layout.groups.len();
                for &(start, count) in &small {
                    layout.push_cloud(order, start, count, patch);
                    let in_small_phase = layout.groups.len() > first_small;
                    match layout.groups.last_mut() {
                        Some(g) if in_small_phase && g.len == count => g.count += 1,
                        _ => layout.groups.push(PatchGroup { len: count, count: 1 }),
                    }
                }
            }
        }
        layout
    }

    fn push_cloud(&mut self, order: &[usize], start: usize, count: usize, k: usize) {
        let base = self.gather.len();
        for (slot, pos) in padded_positions(count, k).into_iter().enumerate() {
            let point = order[start + pos];
            self.gather.push(point);
            if slot < count {
                self.scatter[point] = base + slot;
            }
        }
    }

    /// Padded slots P.
    pub fn slots(&self) -> usize {
        self.gather.len()
    }
}
