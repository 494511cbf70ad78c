//! The lane attention kernel, written once for any x86-64 vector width: `lane_kernel!`
//! expands to the AVX-512 kernel of [`super::avx512`] (the AVX2 + FMA one,
//! [`super::avx2`], is register-tiled instead; it shares `vector_exp_neg!`). One query row per vector lane, so every step is a full-width vertical
//! operation:
//!
//! 1. `Q^T` of a block of `LANES` rows (`[d][LANES]`, scaled by `1/sqrt(d)`) is loaded into
//!    registers in chunks of dims; each key contributes `sum_t Q^T[t] * k[j][t]` with
//!    `k[j][t]` broadcast from memory, `KEYS` keys at a time, giving the transposed scores
//!    `S^T[j]` (`[len][LANES]`).
//! 2. The softmax over keys is a vertical max, exp and sum over the `S^T` rows.
//! 3. `O^T[t] = sum_j P^T[j] * v[j][t]`, again with `v[j][t]` broadcast, in chunks of output
//!    dims held in registers; then `O^T / sum` is transposed into the output.
//!
//! The chunk widths follow the register file: AVX-512's 32 registers hold 18 query dims
//! (a Utonia head) and 8 accumulators. (With AVX2's 16 registers the same scheme holds 8
//! dims and 4 accumulators, too few chains to hide the FMA latency: see `avx2`.)

use super::Job;

/// Scratch of one worker of a lane kernel (the AVX-512 template's and the AVX2 kernel's).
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

/// Calls `$f::<TC>($args)` for a chunk width `$tc` of a kernel's `CHUNKS`.
macro_rules! by_chunk {
    ($tc:expr, $f:ident, $($arg:expr),*) => {
        match $tc {
            18 => $f::<18>($($arg),*),
            16 => $f::<16>($($arg),*),
            8 => $f::<8>($($arg),*),
            4 => $f::<4>($($arg),*),
            2 => $f::<2>($($arg),*),
            _ => $f::<1>($($arg),*),
        }
    };
}

/// Expands to `fn exp_neg(x: $v) -> $v`: e^x for x <= 0 on every lane, the Cephes
/// polynomial of the portable kernel on one vector width (shared by the lane kernels and
/// the tiled AVX2 one).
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

/// Expands to a kernel module body: `LANES`, `Scratch` and `head_job` for one vector type.
/// `$feature` is the `target_feature` string; `$v` the vector type; `$chunks` the register
/// chunk widths, widest first, and `$exact` widths used only for exactly that many dims
/// (each must appear in `by_chunk!`'s list); the rest name the intrinsics of that width
/// (`shift`: the integer type of the shift intrinsic's immediate).
macro_rules! lane_kernel {
    (
        feature: $feature:literal,
        vector: $v:ty,
        lanes: $lanes:literal,
        keys: $keys:literal,
        exact_chunks: [$($exact:literal),*],
        chunks: [$($chunk:literal),+],
        ops: {
            load: $load:ident, store: $store:ident, set1: $set1:ident, zero: $zero:ident,
            add: $add:ident, sub: $sub:ident, mul: $mul:ident, div: $div:ident, max: $max:ident,
            fmadd: $fmadd:ident, fnmadd: $fnmadd:ident,
            add_i32: $add_i32:ident, sub_i32: $sub_i32:ident, set1_i32: $set1_i32:ident,
            slli_i32: $slli_i32:ident, shift: $shift:ty, as_bits: $as_bits:ident, from_bits: $from_bits:ident
        }
    ) => {
        use super::Job;

        /// Query rows per block: one per vector lane.
        pub(in crate::attention) const LANES: usize = $lanes;
        /// Keys scored together in phase 1 (independent accumulator chains).
        const KEYS: usize = $keys;
        /// Register chunk widths of dims, widest first.
        const CHUNKS: &[usize] = &[$($chunk),+];
        /// Widths taken only when exactly that many dims are left (a whole Utonia head).
        const EXACT_CHUNKS: &[usize] = &[$($exact),*];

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

        /// The chunk for the `rem` dims left: all of them where `EXACT_CHUNKS` has it, else
        /// the widest of `CHUNKS` that fits.
        fn chunk(rem: usize) -> usize {
            if EXACT_CHUNKS.contains(&rem) {
                return rem;
            }
            CHUNKS.iter().copied().find(|&c| c <= rem).unwrap_or(1)
        }

        /// Phase 1 on dims `t0..t0 + TC`: `st[j] (+)= sum_t qt[t0 + t] * k_j[t0 + t]`.
        ///
        /// # Safety
        /// The CPU has the kernel's features; `k` points at key 0's dim 0 with keys `rs`
        /// floats apart; `len` keys with `t0 + TC` dims each are readable; `qt` holds
        /// `(t0 + TC) * LANES` and `st` `len * LANES` floats.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn scores<const TC: usize>(qt: &[f32], k: *const f32, rs: usize, t0: usize, st: &mut [f32], first: bool) {
            let len = st.len() / LANES;
            let mut q = [$zero(); TC];
            for (t, qv) in q.iter_mut().enumerate() {
                // SAFETY: qt holds (t0 + TC) * LANES floats.
                *qv = unsafe { $load(qt.as_ptr().add((t0 + t) * LANES)) };
            }
            let st_ptr = st.as_mut_ptr();
            let mut j = 0;
            while j + KEYS <= len {
                let mut acc = [$zero(); KEYS];
                if !first {
                    for (i, a) in acc.iter_mut().enumerate() {
                        // SAFETY: row j + i < len of LANES floats in st.
                        *a = unsafe { $load(st_ptr.add((j + i) * LANES)) };
                    }
                }
                for (t, qv) in q.iter().enumerate() {
                    for (i, a) in acc.iter_mut().enumerate() {
                        // SAFETY: key j + i < len, dim t0 + t of its readable dims.
                        let kv = unsafe { *k.add((j + i) * rs + t0 + t) };
                        *a = $fmadd(*qv, $set1(kv), *a);
                    }
                }
                for (i, a) in acc.iter().enumerate() {
                    // SAFETY: as the loads above.
                    unsafe { $store(st_ptr.add((j + i) * LANES), *a) };
                }
                j += KEYS;
            }
            while j < len {
                // SAFETY: row j < len of LANES floats in st.
                let mut a = if first { $zero() } else { unsafe { $load(st_ptr.add(j * LANES)) } };
                for (t, qv) in q.iter().enumerate() {
                    // SAFETY: key j < len, dim t0 + t readable.
                    let kv = unsafe { *k.add(j * rs + t0 + t) };
                    a = $fmadd(*qv, $set1(kv), a);
                }
                // SAFETY: as the load above.
                unsafe { $store(st_ptr.add(j * LANES), a) };
                j += 1;
            }
        }

        /// Phase 3 on output dims `t0..t0 + TC`: `ot[t0 + t] = inv * sum_j st[j] * v_j[t0 + t]`.
        ///
        /// # Safety
        /// As [`scores`], with `v` in place of `k`; `ot` holds `(t0 + TC) * LANES` floats.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn values<const TC: usize>(st: &[f32], v: *const f32, rs: usize, t0: usize, inv: $v, ot: &mut [f32]) {
            let len = st.len() / LANES;
            let mut acc = [$zero(); TC];
            for j in 0..len {
                // SAFETY: row j < len of LANES floats in st.
                let p = unsafe { $load(st.as_ptr().add(j * LANES)) };
                for (t, a) in acc.iter_mut().enumerate() {
                    // SAFETY: value row j < len, dim t0 + t readable.
                    let vv = unsafe { *v.add(j * rs + t0 + t) };
                    *a = $fmadd(p, $set1(vv), *a);
                }
            }
            for (t, a) in acc.iter().enumerate() {
                // SAFETY: ot holds (t0 + TC) * LANES floats.
                unsafe { $store(ot.as_mut_ptr().add((t0 + t) * LANES), $mul(*a, inv)) };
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
                let mut t0 = 0;
                while t0 < d {
                    let tc = chunk(d - t0);
                    // SAFETY: the features (this function's contract); k's len keys have d dims.
                    unsafe { by_chunk!(tc, scores, &s.qt, k, rs, t0, &mut s.st, t0 == 0) };
                    t0 += tc;
                }
                let mut max = $set1(f32::NEG_INFINITY);
                for row in s.st.chunks_exact(LANES) {
                    // SAFETY: a row of LANES floats.
                    max = $max(max, unsafe { $load(row.as_ptr()) });
                }
                let mut sum = $zero();
                for row in s.st.chunks_exact_mut(LANES) {
                    // SAFETY: a row of LANES floats.
                    let e = exp_neg($sub(unsafe { $load(row.as_ptr()) }, max));
                    // SAFETY: as the load.
                    unsafe { $store(row.as_mut_ptr(), e) };
                    sum = $add(sum, e);
                }
                let inv = $div($set1(1.0), sum);
                let mut t0 = 0;
                while t0 < d {
                    let tc = chunk(d - t0);
                    // SAFETY: as the scores above, with v.
                    unsafe { by_chunk!(tc, values, &s.st, v, rs, t0, inv, &mut s.ot) };
                    t0 += tc;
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
