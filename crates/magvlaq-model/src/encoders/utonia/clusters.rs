//! Grid pooling clusters: the voxels of a stage merged by `grid // stride` within each
//! cloud, ordered by (cloud, x, y, z) as the reference's `torch.unique` orders them.

/// Parent -> child assignment of one pooling step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Clusters {
    /// `[N]` child (cluster) of each parent point.
    pub cluster_of: Vec<usize>,
    /// Parent points sorted by cluster (CSR values).
    pub members: Vec<usize>,
    /// `[M + 1]` CSR row pointers into `members`.
    pub ptr: Vec<usize>,
    /// `[M]` child grid coordinates.
    pub grid: Vec<[u32; 3]>,
    /// Child clouds' cumulative ends.
    pub offsets: Vec<usize>,
}

impl Clusters {
    /// Pools parents `grid` (cloud-contiguous, `offsets` cumulative ends) by `stride`.
    pub fn build(grid: &[[u32; 3]], offsets: &[usize], stride: u32) -> Self {
        let mut cloud_of = Vec::with_capacity(grid.len());
        let mut start = 0;
        for (b, &end) in offsets.iter().enumerate() {
            cloud_of.extend(std::iter::repeat_n(b, end - start));
            start = end;
        }
        let child = |p: usize| {
            let g = grid[p].map(|v| v / stride);
            (cloud_of[p], g[0], g[1], g[2])
        };
        let mut members: Vec<usize> = (0..grid.len()).collect();
        members.sort_by_key(|&p| child(p));
        let mut cluster_of = vec![0; grid.len()];
        let mut ptr = Vec::new();
        let mut child_grid = Vec::new();
        let mut child_offsets = vec![0; offsets.len()];
        let mut last = None;
        for (j, &p) in members.iter().enumerate() {
            let key = child(p);
            if last != Some(key) {
                ptr.push(j);
                child_grid.push([key.1, key.2, key.3]);
                last = Some(key);
            }
            cluster_of[p] = ptr.len() - 1;
            child_offsets[key.0] = ptr.len();
        }
        ptr.push(members.len());
        // Clouds are contiguous and non-empty, so every cloud end was written.
        Self { cluster_of, members, ptr, grid: child_grid, offsets: child_offsets }
    }

    /// Child count M.
    pub fn len(&self) -> usize {
        self.grid.len()
    }

    /// Whether there are no children.
    pub fn is_empty(&self) -> bool {
        self.grid.is_empty()
    }

    /// Mean of parent values per cluster (the child coordinate), accumulated in f64.
    pub fn mean(&self, values: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.ptr
            .windows(2)
            .map(|w| {
                let mut acc = [0f64; 3];
                for &p in &self.members[w[0]..w[1]] {
                    for a in 0..3 {
                        acc[a] += f64::from(values[p][a]);
                    }
                }
                let n = (w[1] - w[0]) as f64;
                acc.map(|v| (v / n) as f32)
            })
            .collect()
    }

    /// Per cluster and channel, the parent row holding the maximum of `values` (`[N, C]`
    /// row-major): `[M, C]` row-major, the index map of a differentiable segment max.
    pub fn argmax(&self, values: &[f32], channels: usize) -> Vec<i64> {
        let mut out = Vec::with_capacity(self.len() * channels);
        let mut best = vec![0f32; channels];
        let mut arg = vec![0usize; channels];
        for w in self.ptr.windows(2) {
            let first = self.members[w[0]];
            best.copy_from_slice(&values[first * channels..(first + 1) * channels]);
            arg.fill(first);
            for &p in &self.members[w[0] + 1..w[1]] {
                let row = &values[p * channels..(p + 1) * channels];
                for c in 0..channels {
                    if row[c] > best[c] {
                        best[c] = row[c];
                        arg[c] = p;
                    }
                }
            }
            out.extend(arg.iter().map(|&p| p as i64));
        }
        out
    }
}
