//! Utonia's input sampling: coordinates scaled by 0.2, then one point per 0.01 grid cell
//! (5 cm in metres): `grid = floor(c / 0.01) - min(grid)`, computed in f32 as the
//! reference does with numpy float32 arrays. Another voxel size in metres (a model whose
//! encoder is meant to pool coarser scans, see `UtoniaInputConfig::voxel_m`) scales the
//! cell; the coordinates keep the 0.2 scale.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

/// Global coordinate scale applied before sampling.
pub const UTONIA_GLOBAL_SCALE: f32 = 0.2;
/// Grid cell in scaled units (0.05 m in metres).
pub const UTONIA_GRID_SIZE: f32 = 0.01;
/// The reference voxel size in metres (`UTONIA_GRID_SIZE / UTONIA_GLOBAL_SCALE`).
pub const UTONIA_VOXEL_M: f32 = 0.05;

/// FNV-1a-style 64-bit hash parameters of Pointcept's `fnv_hash_vec`.
const FNV_OFFSET: u64 = 14_695_981_039_346_656_037;
const FNV_PRIME: u64 = 1_099_511_628_211;

/// Which point of a cell is kept, and in which order the kept points come out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "mode")]
pub enum GridSampleMode {
    /// The first point of each cell, in input order (MAG-VLAQ's `_dedup_grid`, the
    /// deterministic default).
    FirstInOrder,
    /// Pointcept's `GridSample` order (points sorted by the FNV hash of their grid
    /// coordinate), keeping the first point of each cell.
    HashFirst,
    /// Pointcept's training mode: sorted by hash, one seeded random point per cell.
    HashRandom { seed: u64 },
}

/// The result of sampling: which input points survive, their scaled coordinates and
/// their non-negative grid coordinates.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GridSampled {
    /// Index into the input of each kept point, `[M]`.
    pub indices: Vec<usize>,
    /// Scaled coordinates `[M][3]` (xyz * 0.2).
    pub coord: Vec<[f32; 3]>,
    /// Grid coordinates `[M][3]`, minimum subtracted (all >= 0).
    pub grid: Vec<[i32; 3]>,
}

impl GridSampled {
    pub fn len(&self) -> usize {
        self.indices.len()
    }
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }
}

/// Pointcept's `fnv_hash_vec` of one grid coordinate (cast to u64 as numpy does).
pub fn fnv_hash(g: [i32; 3]) -> u64 {
    let mut h = FNV_OFFSET;
    for v in g {
        h = h.wrapping_mul(FNV_PRIME);
        h ^= v as i64 as u64;
    }
    h
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Scales and grid-samples points `[N][3]` (metres, sensor frame) at the reference 5 cm.
pub fn grid_sample(points: &[[f32; 3]], mode: GridSampleMode) -> GridSampled {
    grid_sample_at(points, mode, UTONIA_GRID_SIZE)
}

/// [`grid_sample`] with a voxel of `voxel_m` metres (`voxel_m * 0.2` scaled units).
pub fn grid_sample_voxel(points: &[[f32; 3]], mode: GridSampleMode, voxel_m: f32) -> GridSampled {
    // The reference size goes through the constant itself, so its f32 cell is bit-exact.
    let cell = if voxel_m == UTONIA_VOXEL_M { UTONIA_GRID_SIZE } else { voxel_m * UTONIA_GLOBAL_SCALE };
    grid_sample_at(points, mode, cell)
}

fn grid_sample_at(points: &[[f32; 3]], mode: GridSampleMode, cell: f32) -> GridSampled {
    if points.is_empty() {
        return GridSampled::default();
    }
    let scaled: Vec<[f32; 3]> = points.iter().map(|p| p.map(|v| v * UTONIA_GLOBAL_SCALE)).collect();
    let raw: Vec<[i32; 3]> = scaled.iter().map(|c| c.map(|v| (v / cell).floor() as i32)).collect();
    let mut min = [i32::MAX; 3];
    for g in &raw {
        for a in 0..3 {
            min[a] = min[a].min(g[a]);
        }
    }
    let grid: Vec<[i32; 3]> = raw.iter().map(|g| [g[0] - min[0], g[1] - min[1], g[2] - min[2]]).collect();
    let indices: Vec<usize> = match mode {
        GridSampleMode::FirstInOrder => {
            let mut seen: HashMap<[i32; 3], ()> = HashMap::with_capacity(points.len());
            (0..points.len()).filter(|&i| seen.insert(grid[i], ()).is_none()).collect()
        }
        GridSampleMode::HashFirst | GridSampleMode::HashRandom { .. } => {
            let mut order: Vec<usize> = (0..points.len()).collect();
            // Stable: within a cell, input order decides (numpy's sort leaves it open).
            order.sort_by_key(|&i| (fnv_hash(grid[i]), grid[i]));
            let mut state = match mode {
                GridSampleMode::HashRandom { seed } => seed,
                _ => 0,
            };
            let mut out = Vec::new();
            let mut start = 0;
            while start < order.len() {
                let mut end = start + 1;
                while end < order.len() && grid[order[end]] == grid[order[start]] {
                    end += 1;
                }
                let pick = match mode {
                    GridSampleMode::HashRandom { .. } => start + (splitmix(&mut state) % (end - start) as u64) as usize,
                    _ => start,
                };
                out.push(order[pick]);
                start = end;
            }
            out
        }
    };
    GridSampled {
        coord: indices.iter().map(|&i| scaled[i]).collect(),
        grid: indices.iter().map(|&i| grid[i]).collect(),
        indices,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_coarser_voxel_merges_by_hand() {
        // 0.5 m voxels: x = 0.1, 0.4 share cell 0; 0.6 is cell 1; 1.2 cell 2; -0.2 cell -1.
        let pts = [[0.1, 0.0, 0.0], [0.4, 0.0, 0.0], [0.6, 0.0, 0.0], [1.2, 0.0, 0.0], [-0.2, 0.0, 0.0]];
        let s = grid_sample_voxel(&pts, GridSampleMode::FirstInOrder, 0.5);
        assert_eq!(s.indices, vec![0, 2, 3, 4]);
        assert_eq!(s.grid.iter().map(|g| g[0]).collect::<Vec<_>>(), vec![1, 2, 3, 0]);
        assert!((s.coord[1][0] - 0.12).abs() < 1e-6, "coordinates keep the 0.2 scale");
        // The reference size is the same computation as grid_sample.
        assert_eq!(
            grid_sample_voxel(&pts, GridSampleMode::HashFirst, UTONIA_VOXEL_M),
            grid_sample(&pts, GridSampleMode::HashFirst)
        );
    }

    #[test]
    fn hand_computed_cells() {
        // Scaled by 0.2 then /0.01 = x * 20 cells per metre: 0.00 -> 0, 0.04 -> 0 (0.8),
        // 0.06 -> 1 (1.2), -0.03 -> -1 (-0.6).
        let pts = [[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.06, 0.0, 0.0], [-0.03, 0.0, 0.0], [0.041, 0.0, 0.0]];
        let s = grid_sample(&pts, GridSampleMode::FirstInOrder);
        assert_eq!(s.indices, vec![0, 2, 3]);
        assert_eq!(s.grid, vec![[1, 0, 0], [2, 0, 0], [0, 0, 0]]);
        assert!((s.coord[1][0] - 0.012).abs() < 1e-7);
    }

    #[test]
    fn every_mode_keeps_one_point_per_cell() {
        let pts: Vec<[f32; 3]> = (0..2000)
            .map(|i| [((i * 37) % 101) as f32 * 0.013, ((i * 11) % 53) as f32 * 0.02, (i % 7) as f32 * 0.05])
            .collect();
        let first = grid_sample(&pts, GridSampleMode::FirstInOrder);
        let mut cells: Vec<[i32; 3]> = first.grid.clone();
        cells.sort();
        cells.dedup();
        assert_eq!(cells.len(), first.len(), "one point per cell");
        for mode in [GridSampleMode::HashFirst, GridSampleMode::HashRandom { seed: 9 }] {
            let s = grid_sample(&pts, mode);
            let mut c = s.grid.clone();
            c.sort();
            assert_eq!(c, cells, "{mode:?} covers the same cells");
            // Sorted by hash.
            assert!(s.grid.windows(2).all(|w| fnv_hash(w[0]) <= fnv_hash(w[1])));
            for (k, &i) in s.indices.iter().enumerate() {
                assert_eq!(s.coord[k], pts[i].map(|v| v * UTONIA_GLOBAL_SCALE));
            }
        }
        // Seeds decide the random pick, deterministically.
        let a = grid_sample(&pts, GridSampleMode::HashRandom { seed: 1 });
        let b = grid_sample(&pts, GridSampleMode::HashRandom { seed: 1 });
        let c = grid_sample(&pts, GridSampleMode::HashRandom { seed: 2 });
        assert_eq!(a, b);
        assert_ne!(a.indices, c.indices);
        assert!(grid_sample(&[], GridSampleMode::FirstInOrder).is_empty());
    }

    #[test]
    fn fnv_matches_numpy() {
        // Pointcept's fnv_hash_vec on np.array([[3, 0, 7]], dtype=np.uint64), run with numpy.
        assert_eq!(fnv_hash([3, 0, 7]), 15_655_321_650_189_469_243);
    }
}
