//! The voxel hash map of a stage and its 27 submanifold neighbour lists (spconv
//! `SubMConv3d` semantics: outputs only at active voxels, inputs only from active voxels).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use crate::error::{ModelError, Result};

/// Kernel side.
pub const KERNEL: usize = 3;
/// Kernel offsets.
pub const KERNEL_VOLUME: usize = KERNEL * KERNEL * KERNEL;
/// The centre offset (a = b = c = 1).
pub const CENTRE: usize = KERNEL_VOLUME / 2;
/// Bits per axis in a voxel key (the serialisation allows 16).
const AXIS_BITS: u32 = 16;
const AXIS_MASK: i64 = (1 << AXIS_BITS) - 1;
/// Fibonacci multiplier of the voxel-key hash.
const HASH_MULTIPLIER: u64 = 0x9E37_79B9_7F4A_7C15;

/// A multiplicative hash for packed voxel keys (keys are already well spread integers).
#[derive(Default)]
pub struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ u64::from(*b)).wrapping_mul(HASH_MULTIPLIER);
        }
    }
    fn write_u64(&mut self, k: u64) {
        let h = k.wrapping_mul(HASH_MULTIPLIER);
        self.0 = h ^ (h >> 29);
    }
}

/// Voxel key -> point index.
pub type VoxelMap = HashMap<u64, u32, BuildHasherDefault<VoxelHasher>>;

/// Packs (cloud, x, y, z) into one key, or None when a coordinate leaves the 16-bit range.
pub fn voxel_key(cloud: usize, g: [i64; 3]) -> Option<u64> {
    if g.iter().any(|&v| !(0..=AXIS_MASK).contains(&v)) {
        return None;
    }
    Some(
        (cloud as u64) << (3 * AXIS_BITS) | (g[0] as u64) << (2 * AXIS_BITS) | (g[1] as u64) << AXIS_BITS | g[2] as u64,
    )
}

/// Offset `(a - 1, b - 1, c - 1)` of flat kernel index `k = 9a + 3b + c`.
pub fn kernel_offset(k: usize) -> [i64; 3] {
    let a = k / (KERNEL * KERNEL);
    let b = (k / KERNEL) % KERNEL;
    let c = k % KERNEL;
    [a as i64 - 1, b as i64 - 1, c as i64 - 1]
}

/// The active (input, output) pairs of one kernel offset: `y[output] += W_k x[input]`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OffsetPairs {
    /// Input rows (the neighbour at `output + offset`).
    pub input: Vec<usize>,
    /// Output rows.
    pub output: Vec<usize>,
}

/// The 27 neighbour lists of a stage; the centre list is implicit (every point is its own
/// centre neighbour) and left empty.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NeighbourMap {
    /// Indexed by flat kernel offset.
    pub offsets: Vec<OffsetPairs>,
    /// Active voxels.
    pub points: usize,
}

impl NeighbourMap {
    /// Builds the map of voxels `grid` (cloud-contiguous, `offsets` cumulative ends; voxels
    /// unique within a cloud, coordinates in `0..65536`).
    pub fn build(grid: &[[u32; 3]], offsets: &[usize]) -> Result<Self> {
        let mut map = VoxelMap::with_capacity_and_hasher(grid.len(), Default::default());
        let mut cloud_of = Vec::with_capacity(grid.len());
        let mut start = 0;
        for (b, &end) in offsets.iter().enumerate() {
            for (i, g) in grid.iter().enumerate().take(end).skip(start) {
                let key = voxel_key(b, g.map(i64::from))
                    .ok_or_else(|| ModelError::Input(format!("voxel {g:?} of cloud {b} outside 0..65536")))?;
                if map.insert(key, i as u32).is_some() {
                    return Err(ModelError::Input(format!("cloud {b} has voxel {g:?} twice (grid-sample first)")));
                }
                cloud_of.push(b);
            }
            start = end;
        }
        let mut lists = vec![OffsetPairs::default(); KERNEL_VOLUME];
        for (k, list) in lists.iter_mut().enumerate() {
            if k == CENTRE {
                continue;
            }
            let d = kernel_offset(k);
            for (p, g) in grid.iter().enumerate() {
                let q = [i64::from(g[0]) + d[0], i64::from(g[1]) + d[1], i64::from(g[2]) + d[2]];
                if let Some(&j) = voxel_key(cloud_of[p], q).and_then(|key| map.get(&key)) {
                    list.input.push(j as usize);
                    list.output.push(p);
                }
            }
        }
        Ok(Self { offsets: lists, points: grid.len() })
    }

    /// Active (input, output) pairs over all offsets, the centre included.
    pub fn pairs(&self) -> usize {
        self.points + self.offsets.iter().map(|o| o.input.len()).sum::<usize>()
    }
}
