//! A fused patch-attention kernel for the inference path (no gradient): per patch and
//! head, `softmax(q k^T / sqrt(d)) v` row by row with K and V transposed so every inner
//! loop runs over the patch length, a vectorisable exp, and (patch, head) jobs spread
//! over the rayon pool. Head dims of 18 make general GEMM kernels inefficient here.

use rayon::prelude::*;

use super::patches::PatchGroup;

/// Lanes of the hand-unrolled accumulators (one AVX-512 register, two AVX2 ones).
const LANES: usize = 16;
/// ln 2 split in a high and a low part (Cephes `expf`).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const LOG2E: f32 = std::f32::consts::LOG2_E;
/// Below this, exp underflows to 0 in f32.
const EXP_MIN: f32 = -87.0;
/// Cephes `expf` polynomial for e^r - 1 - r on [-ln2/2, ln2/2] (highest degree first).
const EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5.000_000_1e-1];
/// f32 exponent bias.
const EXP_BIAS: i32 = 127;
const MANTISSA_BITS: u32 = 23;

/// e^x for x <= 0 (relative error ~1e-7), written branch-free so loops over it vectorise.
#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    let x = x.max(EXP_MIN);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = EXP_POLY[0];
    for c in &EXP_POLY[1..] {
        p = p.mul_add(r, *c);
    }
    let e = (p * r * r + r) + 1.0;
    e * f32::from_bits(((n as i32 + EXP_BIAS) as u32) << MANTISSA_BITS)
}

/// Scratch of one (patch, head) job.
struct Scratch {
    kt: Vec<f32>,
    vt: Vec<f32>,
    scores: Vec<f32>,
}

/// One head of one patch: q, k, v rows of `len` slots read from `qkv` `[P, 3, H, d]`
/// starting at slot `start`; writes `[len, d]` into `out`.
#[inline(always)]
fn head_job(qkv: &[f32], start: usize, len: usize, head: usize, heads: usize, d: usize, out: &mut [f32], s: &mut Scratch) {
    let c = heads * d;
    let row = |slot: usize, part: usize| {
        let base = (start + slot) * 3 * c + part * c + head * d;
        &qkv[base..base + d]
    };
    let padded = len.div_ceil(LANES) * LANES;
    s.kt.clear();
    s.kt.resize(d * padded, 0.0);
    s.vt.clear();
    s.vt.resize(d * padded, 0.0);
    s.scores.clear();
    s.scores.resize(padded, 0.0);
    for j in 0..len {
        let (k, v) = (row(j, 1), row(j, 2));
        for t in 0..d {
            s.kt[t * padded + j] = k[t];
            s.vt[t * padded + j] = v[t];
        }
    }
    let scale = 1.0 / (d as f32).sqrt();
    for i in 0..len {
        let q = row(i, 0);
        let scores = &mut s.scores[..padded];
        scores.fill(0.0);
        for (t, &qt) in q.iter().enumerate() {
            let qt = qt * scale;
            let kt = &s.kt[t * padded..(t + 1) * padded];
            for (sc, &kv) in scores.iter_mut().zip(kt) {
                *sc = kv.mul_add(qt, *sc);
            }
        }
        // Padded tail columns are not keys: their weight underflows to ~0.
        scores[len..].fill(f32::NEG_INFINITY);
        let max = scores[..len].iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut sum = [0f32; LANES];
        for chunk in scores.chunks_exact_mut(LANES) {
            for (l, v) in chunk.iter_mut().enumerate() {
                *v = exp_neg(*v - max);
                sum[l] += *v;
            }
        }
        scores[len..].fill(0.0);
        let inv = 1.0 / sum.iter().sum::<f32>();
        let o = &mut out[i * d..(i + 1) * d];
        for (t, ot) in o.iter_mut().enumerate() {
            let vt = &s.vt[t * padded..(t + 1) * padded];
            let mut acc = [0f32; LANES];
            for (pc, vc) in scores.chunks_exact(LANES).zip(vt.chunks_exact(LANES)) {
                for l in 0..LANES {
                    acc[l] = pc[l].mul_add(vc[l], acc[l]);
                }
            }
            *ot = acc.iter().sum::<f32>() * inv;
        }
    }
}

/// The job loop, compiled once per instruction set.
#[inline(always)]
fn run_jobs(qkv: &[f32], heads: usize, d: usize, jobs: &[(usize, usize, usize)], outs: &mut [Vec<f32>]) {
    outs.par_iter_mut().zip(jobs.par_iter()).for_each_init(
        || Scratch { kt: Vec::new(), vt: Vec::new(), scores: Vec::new() },
        |scratch, (out, &(start, len, head))| {
            out.resize(len * d, 0.0);
            head_job(qkv, start, len, head, heads, d, out, scratch);
        },
    );
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_jobs_avx2(qkv: &[f32], heads: usize, d: usize, jobs: &[(usize, usize, usize)], outs: &mut [Vec<f32>]) {
    run_jobs(qkv, heads, d, jobs, outs);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn run_jobs_avx512(qkv: &[f32], heads: usize, d: usize, jobs: &[(usize, usize, usize)], outs: &mut [Vec<f32>]) {
    run_jobs(qkv, heads, d, jobs, outs);
}

/// Patch attention of a padded sequence: `qkv` is `[P, 3, H, d]` row-major (q and k
/// already rotated), `groups` partition the P slots into equal-length patches; returns
/// `[P, H * d]`.
pub fn patch_attention(qkv: &[f32], heads: usize, d: usize, groups: &[PatchGroup]) -> Vec<f32> {
    let c = heads * d;
    let mut jobs = Vec::new();
    let mut start = 0;
    for g in groups {
        for _ in 0..g.count {
            for h in 0..heads {
                jobs.push((start, g.len, h));
            }
            start += g.len;
        }
    }
    let mut outs = vec![Vec::new(); jobs.len()];
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports every feature the function is compiled with.
            unsafe { run_jobs_avx512(qkv, heads, d, &jobs, &mut outs) };
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            unsafe { run_jobs_avx2(qkv, heads, d, &jobs, &mut outs) };
        } else {
            run_jobs(qkv, heads, d, &jobs, &mut outs);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    run_jobs(qkv, heads, d, &jobs, &mut outs);
    let mut out = vec![0f32; start * c];
    for (&(slot, len, h), o) in jobs.iter().zip(&outs) {
        for i in 0..len {
            let dst = (slot + i) * c + h * d;
            out[dst..dst + d].copy_from_slice(&o[i * d..(i + 1) * d]);
        }
    }
    out
}
