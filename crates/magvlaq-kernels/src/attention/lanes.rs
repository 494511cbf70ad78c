//! The lane attention kernels, written once for any x86-64 vector width: `tiled_kernel!`
//! expands to the AVX2 + FMA kernel ([`super::avx2`], 8-lane vectors, tiles of 6) and the
//! AVX-512 one ([`super::avx512`], 16 lanes, tiles of 8). One query row per vector lane,
//! two vectors of rows per block, and both products in register tiles of 2 vectors x TILE,
//! as a matrix-product micro-kernel:
//!
//! 1. scores: `S^T[j] = sum_t Q^T[t] * k_j[t]` for TILE keys at once, over all head dims
//!    in one pass (2 x TILE accumulators, 2 query loads and TILE key broadcasts per dim),
//!    with `Q^T` the block's `[d][LANES]` queries scaled by `1/sqrt(d)`;
//! 2. the softmax over keys, vertically (max, exp, sum per lane over the `S^T` rows);
//! 3. outputs: `O^T[t] = sum_j P^T[j] * v_j[t]` for TILE output dims at once (2
//!    probability loads and TILE value broadcasts per key); then `O^T / sum` is
//!    transposed into the output.
//!
//! Until 2026-12-24 the AVX-512 kernel held chunks of query dims in registers and 8 key
//! accumulators instead (18 dims for a Utonia head); the tiled scheme, written first for
//! AVX2's 16 registers (where that scheme left 4 FMA chains where the latency needs about
//! 10), took 0.85-0.9 of its time on AVX-512 too (README, Attention kernels).

use super::Job;

/// Scratch of one worker of a lane kernel.
pub(in crate::attention) struct LaneScratch {
    /// `[d][lanes]` scaled queries of the block, transposed.
    pub(in crate::attention) qt: Vec<f32>,
    /// `[len][lanes]` scores, then probabilities, transposed.
    pub(in crate::attention) st: Vec<f32>,
    /// `[d][lanes]` outputs of the block, transposed.
    pub(in crate::attention) ot: Vec<f32>,
}

impl LaneScratch {
    pub(in crate::attention) fn new() -> Self {
        Self { qt: Vec::new(), st: Vec::new(), ot: Vec::new() }
    }

    /// Sizes the buffers for a job of `len` rows of `d` dims, `lanes` query rows per block.
    pub(in crate::attention) fn reset(&mut self, d: usize, len: usize, lanes: usize) {
        for (buf, n) in [(&mut self.qt, d * lanes), (&mut self.st, len * lanes), (&mut self.ot, d * lanes)] {
            buf.clear();
            buf.resize(n, 0.0);
        }
    }

    /// Loads the job's query rows `r0..r0 + rows`, scaled, into `qt` (`[d][lanes]`); the
    /// lanes past `rows` keep zero queries (finite scores, outputs unused).
    pub(in crate::attention) fn load_queries(
        &mut self,
        job: &Job<'_>,
        r0: usize,
        rows: usize,
        lanes: usize,
        scale: f32,
    ) {
        let (d, rs) = (job.d, 3 * job.heads * job.d);
        self.qt.fill(0.0);
        for lane in 0..rows {
            let q = &job.qkv[(job.start + r0 + lane) * rs + job.head * d..][..d];
            for (t, &x) in q.iter().enumerate() {
                self.qt[t * lanes + lane] = x * scale;
            }
        }
    }
}

/// Expands to `fn exp_neg(x: $v) -> $v`: e^x for x <= 0 on every lane, the Cephes
/// polynomial of the portable kernel on one vector width.
macro_rules! vector_exp_neg {
    (
        feature: $feature:literal, vector: $v:ty,
        ops: {
            set1: $set1:ident, add: $add:ident, sub: $sub:ident, mul: $mul:ident, max: $max:ident,
            fmadd: $fmadd:ident, fnmadd: $fnmadd:ident,
            add_i32: $add_i32:ident, sub_i32: $sub_i32:ident, set1_i32: $set1_i32:ident,
            slli_i32: $slli_i32:ident, shift: $shift:ty, as_bits: $as_bits:ident, from_bits: $from_bits:ident
        }
    ) => {
        /// e^x for x <= 0 on every lane.
        #[inline]
        #[target_feature(enable = $feature)]
        fn exp_neg(x: $v) -> $v {
            use super::portable::{EXP_BIAS, EXP_MIN, EXP_POLY, LN2_HI, LN2_LO, LOG2E, MANTISSA_BITS, ROUND_MAGIC};
            let x = $max(x, $set1(EXP_MIN));
            let magic = $set1(ROUND_MAGIC);
            let t = $fmadd(x, $set1(LOG2E), magic);
            let n = $sub(t, magic);
            let r = $fnmadd(n, $set1(LN2_HI), x);
            let r = $fnmadd(n, $set1(LN2_LO), r);
            let mut p = $set1(EXP_POLY[0]);
            for c in &EXP_POLY[1..] {
                p = $fmadd(p, r, $set1(*c));
            }
            let e = $add($fmadd($mul(p, r), r, r), $set1(1.0));
            let bits = $sub_i32($as_bits(t), $set1_i32(ROUND_MAGIC.to_bits() as i32));
            let scale = $slli_i32::<{ MANTISSA_BITS as $shift }>($add_i32(bits, $set1_i32(EXP_BIAS as i32)));
            $mul(e, $from_bits(scale))
        }
    };
}

/// Calls `$f::<N>($args)` for a tile width `$n` in 1..=8.
macro_rules! by_tile {
    ($n:expr, $f:ident, $($arg:expr),*) => {
        match $n {
            8 => $f::<8>($($arg),*),
            7 => $f::<7>($($arg),*),
            6 => $f::<6>($($arg),*),
            5 => $f::<5>($($arg),*),
            4 => $f::<4>($($arg),*),
            3 => $f::<3>($($arg),*),
            2 => $f::<2>($($arg),*),
            _ => $f::<1>($($arg),*),
        }
    };
}

/// Expands to a kernel module body (`LANES`, `Scratch`, `head_job`) for one vector type:
/// `$width` f32 lanes per vector, two vectors of query rows per block, register tiles of
/// 2 vectors x `$tile` (<= 8) keys or output dims. `$feature` is the `target_feature`
/// string; the rest name the intrinsics of that width (`shift`: the integer type of the
/// shift intrinsic's immediate).
macro_rules! tiled_kernel {
    (
        feature: $feature:literal,
        vector: $v:ty,
        width: $width:literal,
        tile: $tile:literal,
        ops: {
            load: $load:ident, store: $store:ident, set1: $set1:ident, zero: $zero:ident,
            add: $add:ident, sub: $sub:ident, mul: $mul:ident, div: $div:ident, max: $max:ident,
            fmadd: $fmadd:ident, fnmadd: $fnmadd:ident,
            add_i32: $add_i32:ident, sub_i32: $sub_i32:ident, set1_i32: $set1_i32:ident,
            slli_i32: $slli_i32:ident, shift: $shift:ty, as_bits: $as_bits:ident, from_bits: $from_bits:ident
        }
    ) => {
        use super::Job;

        /// f32 lanes of one vector.
        const WIDTH: usize = $width;
        /// Vectors of query rows per block.
        const VECS: usize = 2;
        /// Query rows per block.
        pub(in crate::attention) const LANES: usize = WIDTH * VECS;
        /// Keys (scores) or output dims (values) per register tile.
        const TILE: usize = $tile;

        /// Scratch of one worker.
        pub(in crate::attention) type Scratch = super::lanes::LaneScratch;

        vector_exp_neg! {
            feature: $feature, vector: $v,
            ops: {
                set1: $set1, add: $add, sub: $sub, mul: $mul, max: $max, fmadd: $fmadd, fnmadd: $fnmadd,
                add_i32: $add_i32, sub_i32: $sub_i32, set1_i32: $set1_i32, slli_i32: $slli_i32, shift: $shift,
                as_bits: $as_bits, from_bits: $from_bits
            }
        }

        /// Phase 1 for `NK` keys: `st[i] = sum_t qt[t] * k_i[t]` (rows of `LANES`), `t < d`.
        ///
        /// # Safety
        /// The CPU has the kernel's features; `qt` holds `d * LANES` floats, `st`
        /// `NK * LANES`; key `i < NK` starts at `k + i * rs` with `d` readable floats.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn score_tile<const NK: usize>(qt: *const f32, d: usize, k: *const f32, rs: usize, st: *mut f32) {
            let mut acc = [[$zero(); VECS]; NK];
            for t in 0..d {
                // SAFETY: t < d rows of LANES floats in qt.
                let (q0, q1) = unsafe { ($load(qt.add(t * LANES)), $load(qt.add(t * LANES + WIDTH))) };
                for (i, a) in acc.iter_mut().enumerate() {
                    // SAFETY: key i < NK, dim t < d.
                    let kv = $set1(unsafe { *k.add(i * rs + t) });
                    a[0] = $fmadd(q0, kv, a[0]);
                    a[1] = $fmadd(q1, kv, a[1]);
                }
            }
            for (i, a) in acc.iter().enumerate() {
                // SAFETY: st holds NK rows of LANES floats.
                unsafe {
                    $store(st.add(i * LANES), a[0]);
                    $store(st.add(i * LANES + WIDTH), a[1]);
                }
            }
        }

        /// Phase 3 for `NT` output dims: `ot[t] = inv * sum_j st[j] * v_j[t]`, `j < len`.
        ///
        /// # Safety
        /// The CPU has the kernel's features; `st` holds `len * LANES` floats, `ot`
        /// `NT * LANES`; value row `j < len` starts at `v + j * rs` with `NT` readable floats.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn value_tile<const NT: usize>(
            st: *const f32,
            len: usize,
            v: *const f32,
            rs: usize,
            inv: [$v; VECS],
            ot: *mut f32,
        ) {
            let mut acc = [[$zero(); VECS]; NT];
            for j in 0..len {
                // SAFETY: j < len rows of LANES floats in st.
                let (p0, p1) = unsafe { ($load(st.add(j * LANES)), $load(st.add(j * LANES + WIDTH))) };
                for (t, a) in acc.iter_mut().enumerate() {
                    // SAFETY: value row j < len, dim t < NT.
                    let vv = $set1(unsafe { *v.add(j * rs + t) });
                    a[0] = $fmadd(p0, vv, a[0]);
                    a[1] = $fmadd(p1, vv, a[1]);
                }
            }
            for (t, a) in acc.iter().enumerate() {
                // SAFETY: ot holds NT rows of LANES floats.
                unsafe {
                    $store(ot.add(t * LANES), $mul(a[0], inv[0]));
                    $store(ot.add(t * LANES + WIDTH), $mul(a[1], inv[1]));
                }
            }
        }

        /// Attention of one job, written into `out` (`[P, H * d]` row-major, rows of this
        /// patch, columns of this head).
        ///
        /// # Safety
        /// The CPU has the kernel's features; `out` points at a `[P, H * d]` buffer with
        /// `P >= start + len`, and no other thread writes this job's (rows, head) block.
        #[target_feature(enable = $feature)]
        pub(in crate::attention) unsafe fn head_job(job: Job<'_>, out: *mut f32, s: &mut Scratch) {
            let Job { qkv, start, len, head, heads, d } = job;
            let c = heads * d;
            let rs = 3 * c;
            assert!(qkv.len() >= (start + len) * rs, "qkv holds fewer slots than the job");
            let base = qkv.as_ptr();
            // SAFETY (all pointer offsets below): rows start..start + len of `qkv` are in
            // bounds (asserted above) and every column offset is < 3C.
            let k = unsafe { base.add(start * rs + c + head * d) };
            let v = unsafe { base.add(start * rs + 2 * c + head * d) };
            let scale = 1.0 / (d as f32).sqrt();
            s.reset(d, len, LANES);
            for r0 in (0..len).step_by(LANES) {
                let rows = LANES.min(len - r0);
                s.load_queries(&job, r0, rows, LANES, scale);
                let st = s.st.as_mut_ptr();
                for j0 in (0..len).step_by(TILE) {
                    let nk = TILE.min(len - j0);
                    // SAFETY: keys j0..j0 + nk < len, d dims each; st rows j0..j0 + nk < len.
                    unsafe { by_tile!(nk, score_tile, s.qt.as_ptr(), d, k.add(j0 * rs), rs, st.add(j0 * LANES)) };
                }
                let mut max = [$set1(f32::NEG_INFINITY); VECS];
                for row in s.st.chunks_exact(LANES) {
                    for (h, m) in max.iter_mut().enumerate() {
                        // SAFETY: a row of LANES floats.
                        *m = $max(*m, unsafe { $load(row.as_ptr().add(h * WIDTH)) });
                    }
                }
                let mut sum = [$zero(); VECS];
                for row in s.st.chunks_exact_mut(LANES) {
                    for h in 0..VECS {
                        // SAFETY: a row of LANES floats.
                        unsafe {
                            let p = row.as_mut_ptr().add(h * WIDTH);
                            let e = exp_neg($sub($load(p), max[h]));
                            $store(p, e);
                            sum[h] = $add(sum[h], e);
                        }
                    }
                }
                let one = $set1(1.0);
                let inv = [$div(one, sum[0]), $div(one, sum[1])];
                let ot = s.ot.as_mut_ptr();
                for t0 in (0..d).step_by(TILE) {
                    let nt = TILE.min(d - t0);
                    // SAFETY: value dims t0..t0 + nt < d of len rows; ot rows t0..t0 + nt < d.
                    unsafe { by_tile!(nt, value_tile, s.st.as_ptr(), len, v.add(t0), rs, inv, ot.add(t0 * LANES)) };
                }
                for lane in 0..rows {
                    // SAFETY: row start + r0 + lane < P; columns head * d .. head * d + d < C.
                    let row = unsafe { out.add((start + r0 + lane) * c + head * d) };
                    for t in 0..d {
                        // SAFETY: as above; this job alone writes this block.
                        unsafe { *row.add(t) = s.ot[t * LANES + lane] };
                    }
                }
            }
        }
    };
}
