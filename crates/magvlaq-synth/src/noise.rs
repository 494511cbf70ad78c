//! Deterministic 2D value noise for procedural textures.

use crate::rng::hash_keys;

fn lattice(seed: u64, ix: i64, iy: i64) -> f32 {
    (hash_keys(&[seed, ix as u64, iy as u64]) >> 40) as f32 / (1u64 << 24) as f32
}

fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in [0, 1) with unit lattice spacing.
pub fn value(seed: u64, x: f32, y: f32) -> f32 {
    let fx = x.floor();
    let fy = y.floor();
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (smooth(x - fx), smooth(y - fy));
    let a = lattice(seed, ix, iy);
    let b = lattice(seed, ix + 1, iy);
    let c = lattice(seed, ix, iy + 1);
    let d = lattice(seed, ix + 1, iy + 1);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Fractal value noise in [0, 1) (octaves halve in amplitude, double in frequency).
pub fn fbm(seed: u64, x: f32, y: f32, octaves: u32) -> f32 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut norm = 0.0;
    let mut f = 1.0;
    for o in 0..octaves {
        sum += amp * value(seed.wrapping_add(u64::from(o)), x * f, y * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// White noise in [0, 1) for an integer cell.
pub fn cell(seed: u64, ix: i64, iy: i64) -> f32 {
    lattice(seed, ix, iy)
}
