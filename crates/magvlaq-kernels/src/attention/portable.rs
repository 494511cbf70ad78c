//! The portable attention kernel (any CPU; compiled for AVX2 + FMA too): per patch and
//! head, `softmax(q k^T / sqrt(d)) v` in blocks of 8 query rows with K transposed and V
//! padded so the inner loops run over whole 16-lane chunks, written for the
//! auto-vectoriser. The AVX-512 kernel ([`super::avx512`]) replaces it where available.

/// Lanes of the hand-unrolled accumulators (one AVX-512 register, two AVX2 ones).
const LANES: usize = 16;
/// ln 2 split in a high and a low part (Cephes `expf`).
use super::Job;

pub(super) const LN2_HI: f32 = 0.693_359_4;
pub(super) const LN2_LO: f32 = -2.121_944_4e-4;
pub(super) const LOG2E: f32 = std::f32::consts::LOG2_E;
/// Below this, exp underflows to 0 in f32.
pub(super) const EXP_MIN: f32 = -87.0;
/// Cephes `expf` polynomial for e^r - 1 - r on [-ln2/2, ln2/2] (highest degree first).
pub(super) const EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5];
/// f32 exponent bias.
pub(super) const EXP_BIAS: u32 = 127;
/// 1.5 * 2^23: adding it rounds an f32 of magnitude < 2^22 to an integer held in the
/// low mantissa bits.
pub(super) const ROUND_MAGIC: f32 = 12_582_912.0;
pub(super) const MANTISSA_BITS: u32 = 23;

/// e^x for x <= 0 (relative error ~1e-7), branch-free and cast-free (round-to-nearest by
/// the 1.5 * 2^23 trick, 2^n by integer bit arithmetic) so that loops over it vectorise.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    exp_in_range(x.max(EXP_MIN))
}

/// Above this, e^x overflows f32 (e^88 = 1.65e38).
pub(super) const EXP_MAX: f32 = 88.0;

/// e^x for any x, clamped to [e^-87, e^88] (relative error ~1e-7 in between), as
/// [`exp_neg`] vectorisable.
#[inline(always)]
pub fn exp_clamped(x: f32) -> f32 {
    exp_in_range(x.clamp(EXP_MIN, EXP_MAX))
}

/// Cephes `expf` for x in [EXP_MIN, EXP_MAX].
#[inline(always)]
fn exp_in_range(x: f32) -> f32 {
    let t = x.mul_add(LOG2E, ROUND_MAGIC);
    let n = t - ROUND_MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = EXP_POLY[0];
    for c in &EXP_POLY[1..] {
        p = p.mul_add(r, *c);
    }
    let e = (p * r * r + r) + 1.0;
    let n_bits = t.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    e * f32::from_bits(n_bits.wrapping_add(EXP_BIAS) << MANTISSA_BITS)
}

/// Cephes `logf` polynomial for ln(1 + f) - f + f^2 / 2 = f^3 P(f), f in
/// [sqrt(1/2) - 1, sqrt(2) - 1] (highest degree first).
const LN_POLY: [f32; 9] = [
    7.037_683_6e-2,
    -1.151_461e-1,
    1.167_699_9e-1,
    -1.242_014_1e-1,
    1.424_932_3e-1,
    -1.666_805_8e-1,
    2.000_071_4e-1,
    -2.499_999_4e-1,
    3.333_333e-1,
];
const MANTISSA_MASK: u32 = (1 << MANTISSA_BITS) - 1;

/// ln x for a normal positive f32 (relative error ~1e-7; subnormals, 0, infinities and
/// NaN are the caller's to avoid), branch-free so that loops over it vectorise: x = m 2^e
/// with m in [sqrt(1/2), sqrt(2)), then Cephes' polynomial in m - 1.
#[inline(always)]
pub fn ln_normal(x: f32) -> f32 {
    let bits = x.to_bits();
    let m = f32::from_bits((bits & MANTISSA_MASK) | (EXP_BIAS << MANTISSA_BITS)); // [1, 2)
    let big = m > std::f32::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = (bits >> MANTISSA_BITS) as i32 - EXP_BIAS as i32 + i32::from(big);
    let e = e as f32;
    let f = m - 1.0;
    let z = f * f;
    let mut p = LN_POLY[0];
    for c in &LN_POLY[1..] {
        p = p.mul_add(f, *c);
    }
    let y = f * z * p + e * LN2_LO - 0.5 * z;
    f + y + e * LN2_HI
}

/// Query rows processed together (their accumulators stay in registers).
const ROWS: usize = 8;

/// Scratch of one (patch, head) job.
pub(super) struct Scratch {
    /// `[d, padded]` keys, transposed.
    kt: Vec<f32>,
    /// `[padded, dp]` values, rows padded to whole lanes.
    vp: Vec<f32>,
    /// `[ROWS, padded]` scores, then probabilities.
    scores: Vec<f32>,
    /// `[ROWS, d]` scaled queries.
    qs: Vec<f32>,
}

impl Scratch {
    pub(super) fn new() -> Self {
        Self { kt: Vec::new(), vp: Vec::new(), scores: Vec::new(), qs: Vec::new() }
    }
}

fn reset(v: &mut Vec<f32>, n: usize, value: f32) {
    v.clear();
    v.resize(n, value);
}

impl Job<'_> {
    /// Row of q (part 0), k (1) or v (2) of slot `slot` of the patch.
    #[inline(always)]
    fn row(&self, slot: usize, part: usize) -> &[f32] {
        let c = self.heads * self.d;
        let base = (self.start + slot) * 3 * c + part * c + self.head * self.d;
        &self.qkv[base..base + self.d]
    }
}

/// Scores of `ROWS` query rows (scaled, `[ROWS, d]`) against every key (`[d, padded]`).
#[inline(always)]
fn scores_block(qs: &[f32], kt: &[f32], scores: &mut [f32], d: usize, padded: usize) {
    for jc in (0..padded).step_by(LANES) {
        let mut acc = [[0f32; LANES]; ROWS];
        for t in 0..d {
            let k = &kt[t * padded + jc..t * padded + jc + LANES];
            for (r, a) in acc.iter_mut().enumerate() {
                let q = qs[r * d + t];
                for l in 0..LANES {
                    a[l] = k[l].mul_add(q, a[l]);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            scores[r * padded + jc..r * padded + jc + LANES].copy_from_slice(a);
        }
    }
}

/// Softmax numerators in place over the first `len` columns of each row (the padded tail
/// becomes 0); returns 1 / row sum.
#[inline(always)]
fn softmax_rows(scores: &mut [f32], len: usize, padded: usize) -> [f32; ROWS] {
    let mut inv = [0f32; ROWS];
    for (r, row) in scores.chunks_exact_mut(padded).enumerate() {
        row[len..].fill(f32::NEG_INFINITY);
        let max = row[..len].iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut sum = [0f32; LANES];
        for chunk in row.chunks_exact_mut(LANES) {
            for (l, v) in chunk.iter_mut().enumerate() {
                *v = exp_neg(*v - max);
                sum[l] += *v;
            }
        }
        row[len..].fill(0.0);
        inv[r] = 1.0 / sum.iter().sum::<f32>();
    }
    inv
}

/// Attention of one job, written into `out` `[len, d]`.
#[inline(always)]
pub(super) fn head_job(job: Job<'_>, out: &mut [f32], s: &mut Scratch) {
    let (len, d) = (job.len, job.d);
    let padded = len.div_ceil(LANES) * LANES;
    let dp = d.div_ceil(LANES) * LANES;
    reset(&mut s.kt, d * padded, 0.0);
    reset(&mut s.vp, padded * dp, 0.0);
    reset(&mut s.scores, ROWS * padded, 0.0);
    reset(&mut s.qs, ROWS * d, 0.0);
    for j in 0..len {
        let (k, v) = (job.row(j, 1), job.row(j, 2));
        for (t, &kv) in k.iter().enumerate() {
            s.kt[t * padded + j] = kv;
        }
        s.vp[j * dp..j * dp + d].copy_from_slice(v);
    }
    let scale = 1.0 / (d as f32).sqrt();
    for i0 in (0..len).step_by(ROWS) {
        let rows = ROWS.min(len - i0);
        s.qs.fill(0.0);
        for r in 0..rows {
            for (dst, &q) in s.qs[r * d..(r + 1) * d].iter_mut().zip(job.row(i0 + r, 0)) {
                *dst = q * scale;
            }
        }
        scores_block(&s.qs, &s.kt, &mut s.scores, d, padded);
        let inv = softmax_rows(&mut s.scores, len, padded);
        for c0 in (0..dp).step_by(LANES) {
            let mut acc = [[0f32; LANES]; ROWS];
            for j in 0..len {
                let v = &s.vp[j * dp + c0..j * dp + c0 + LANES];
                for (r, a) in acc.iter_mut().enumerate() {
                    let p = s.scores[r * padded + j];
                    for l in 0..LANES {
                        a[l] = v[l].mul_add(p, a[l]);
                    }
                }
            }
            let width = LANES.min(d - c0);
            for r in 0..rows {
                let o = &mut out[(i0 + r) * d + c0..(i0 + r) * d + c0 + width];
                for (dst, &a) in o.iter_mut().zip(&acc[r][..width]) {
                    *dst = a * inv[r];
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) fn head_job_avx2(job: Job<'_>, out: &mut [f32], s: &mut Scratch) {
    head_job(job, out, s);
}
