//! Serialisation of a batch of voxel grids along space-filling curves: Morton (z) and
//! Hilbert codes, their x/y-swapped ("trans") variants, with the adaptive depth and the
//! batch index in the high bits (REFERENCE section 4).

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Largest depth the reference accepts (16 bits per axis).
pub const MAX_DEPTH: u32 = 16;
/// Bits available for a code with its batch index.
const CODE_BITS: u32 = 63;
/// Dimensions of the grid.
const DIMS: usize = 3;

/// A space-filling curve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Curve {
    /// Morton order over (x, y, z).
    Z,
    /// Morton order over (y, x, z).
    ZTrans,
    /// Hilbert order over (x, y, z).
    Hilbert,
    /// Hilbert order over (y, x, z).
    HilbertTrans,
}

impl Curve {
    /// The reference's name (`"z"`, `"z-trans"`, `"hilbert"`, `"hilbert-trans"`).
    pub fn name(self) -> &'static str {
        match self {
            Curve::Z => "z",
            Curve::ZTrans => "z-trans",
            Curve::Hilbert => "hilbert",
            Curve::HilbertTrans => "hilbert-trans",
        }
    }

    /// The code of one grid cell (no batch bits), `depth` bits per axis.
    pub fn code(self, g: [u32; 3], depth: u32) -> u64 {
        let t = [g[1], g[0], g[2]];
        match self {
            Curve::Z => morton3(g, depth),
            Curve::ZTrans => morton3(t, depth),
            Curve::Hilbert => hilbert3(g, depth),
            Curve::HilbertTrans => hilbert3(t, depth),
        }
    }
}

/// Serialisation depth: the bit length of `max grid coordinate + 1`.
pub fn depth_for(max_coord: u32) -> u32 {
    u32::BITS - (max_coord + 1).leading_zeros()
}

/// Morton code: `OR_i x_i << (3i + 2) | y_i << (3i + 1) | z_i << 3i` over `depth` bits.
pub fn morton3(g: [u32; 3], depth: u32) -> u64 {
    let mut code = 0u64;
    for i in 0..depth {
        let bit = |v: u32| u64::from((v >> i) & 1);
        code |= bit(g[0]) << (3 * i + 2) | bit(g[1]) << (3 * i + 1) | bit(g[2]) << (3 * i);
    }
    code
}

/// Hilbert code (Skilling's transform, as numpy-hilbert-curve and the reference compute
/// it): per bit plane from the most significant, per axis d, where the bit is set the lower
/// bits of axis 0 are inverted, else the lower bits of axes 0 and d are exchanged; the
/// bits, interleaved MSB first as (x, y, z), are then Gray-decoded (prefix XOR).
pub fn hilbert3(g: [u32; 3], depth: u32) -> u64 {
    let mut axes = g;
    for bit in (0..depth).rev() {
        let lower = (1u32 << bit) - 1;
        for dim in 0..DIMS {
            if (axes[dim] >> bit) & 1 == 1 {
                axes[0] ^= lower;
            } else {
                let flip = (axes[0] ^ axes[dim]) & lower;
                axes[0] ^= flip;
                axes[dim] ^= flip;
            }
        }
    }
    let mut code = 0u64;
    let mut acc = 0u64;
    for bit in (0..depth).rev() {
        for axis in axes {
            acc ^= u64::from((axis >> bit) & 1);
            code = code << 1 | acc;
        }
    }
    code
}

/// The batched codes of a stage: `(batch << 3 depth) | curve(grid)` for each point, with
/// points grouped by cloud (`offsets` are cumulative ends, Pointcept's `offset`).
pub fn encode(curve: Curve, grid: &[[u32; 3]], offsets: &[usize], depth: u32) -> Result<Vec<u64>> {
    let batch_bits = usize::BITS - offsets.len().leading_zeros();
    if depth > MAX_DEPTH || 3 * depth + batch_bits > CODE_BITS {
        return Err(ModelError::Input(format!(
            "serialisation depth {depth} with {} clouds exceeds {CODE_BITS} bits (max depth {MAX_DEPTH})",
            offsets.len()
        )));
    }
    let mut codes = Vec::with_capacity(grid.len());
    let mut start = 0;
    for (b, &end) in offsets.iter().enumerate() {
        for g in &grid[start..end] {
            codes.push((b as u64) << (3 * depth) | curve.code(*g, depth));
        }
        start = end;
    }
    Ok(codes)
}

/// A serialisation: `order[j]` is the point at sorted position j, `inverse[p]` the sorted
/// position of point p.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Serialized {
    /// `[N]` point index of each sorted position.
    pub order: Vec<usize>,
    /// `[N]` sorted position of each point.
    pub inverse: Vec<usize>,
}

impl Serialized {
    /// Sorts points by code (codes are unique per voxel, so the order is total).
    pub fn from_codes(codes: &[u64]) -> Self {
        let mut order: Vec<usize> = (0..codes.len()).collect();
        order.sort_by_key(|&i| codes[i]);
        let mut inverse = vec![0; codes.len()];
        for (j, &p) in order.iter().enumerate() {
            inverse[p] = j;
        }
        Self { order, inverse }
    }
}
