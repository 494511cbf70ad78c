//! Fused multi-head attention over equal-length groups of rows, for the inference path
//! (no gradient): Utonia's serialised patches and DINOv2's images. `qkv` is the fused
//! projection output `[P, 3, H, d]` row-major (q and k already rotated where a model
//! rotates them); the result is `softmax(q k^T / sqrt(d)) v` per group and head,
//! `[P, H * d]`. (group, head) jobs run on the rayon pool; the AVX-512 kernel is used
//! where the CPU has it, else the AVX2 + FMA one, else the portable one.

#[cfg(target_arch = "x86_64")]
#[macro_use]
mod lanes;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod portable;

pub use portable::{exp_clamped, exp_neg, ln_normal};

use rayon::prelude::*;

use crate::cpu::{self, Isa};
use crate::SharedMut;

/// `count` consecutive patches (groups of rows attending to each other) of `len` slots:
/// a padded sequence is a list of these, partitioning its slots in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatchGroup {
    /// Slots per patch.
    pub len: usize,
    /// Number of patches.
    pub count: usize,
}

/// Which kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Picked from the CPU at run time: AVX-512, else AVX2 + FMA, else portable.
    Auto,
    /// The auto-vectorised kernel (compiled for AVX2 + FMA where available).
    Portable,
    /// The 8-lane AVX2 + FMA kernel (x86-64 CPUs that have both).
    Avx2,
    /// The 16-lane AVX-512F kernel (x86-64 CPUs that have it).
    Avx512,
}

impl Kernel {
    /// Whether this CPU can run the kernel (Auto and Portable always).
    pub fn available(self) -> bool {
        match self {
            Kernel::Auto | Kernel::Portable => true,
            Kernel::Avx2 => cpu::supports(Isa::Avx2),
            Kernel::Avx512 => cpu::supports(Isa::Avx512),
        }
    }

    /// The kernel [`Kernel::Auto`] resolves to on this CPU (others: themselves).
    pub fn resolved(self) -> Kernel {
        match (self, cpu::isa()) {
            (Kernel::Auto, Isa::Avx512) => Kernel::Avx512,
            (Kernel::Auto, Isa::Avx2) => Kernel::Avx2,
            (Kernel::Auto, Isa::Portable) => Kernel::Portable,
            (k, _) => k,
        }
    }
}

/// One (patch, head) job of a kernel: `len` slots from slot `start` of `qkv` `[P, 3, H, d]`.
#[derive(Debug, Clone, Copy)]
struct Job<'a> {
    qkv: &'a [f32],
    start: usize,
    len: usize,
    head: usize,
    heads: usize,
    d: usize,
}

/// (first slot, length, head) of every (group, head) job, and the slots in all.
pub fn jobs(groups: &[PatchGroup], heads: usize) -> (Vec<(usize, usize, usize)>, usize) {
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
    (jobs, start)
}

/// The path [`Kernel::Auto`] takes on this CPU.
pub fn path_name() -> &'static str {
    cpu::isa().path()
}

/// Attention of a padded sequence: `qkv` `[P, 3, H, d]`, `groups` partition the P slots
/// into equal-length groups; returns `[P, H * d]`.
pub fn patch_attention(qkv: &[f32], heads: usize, d: usize, groups: &[PatchGroup]) -> Vec<f32> {
    patch_attention_with(Kernel::Auto, qkv, heads, d, groups)
}

/// [`patch_attention`] with a chosen kernel (the portable one is tested against the
/// AVX-512 one and a reference).
pub fn patch_attention_with(kernel: Kernel, qkv: &[f32], heads: usize, d: usize, groups: &[PatchGroup]) -> Vec<f32> {
    let mut out = Vec::new();
    patch_attention_into(kernel, qkv, heads, d, groups, &mut out);
    out
}

/// As [`patch_attention_with`], into `out` (resized, every value overwritten).
pub fn patch_attention_into(
    kernel: Kernel,
    qkv: &[f32],
    heads: usize,
    d: usize,
    groups: &[PatchGroup],
    out: &mut Vec<f32>,
) {
    let c = heads * d;
    let (jobs, slots) = jobs(groups, heads);
    assert!(qkv.len() >= slots * 3 * c, "qkv has {} values for {slots} slots of 3 x {c}", qkv.len());
    crate::rows::sized(out, slots * c);
    let kernel = kernel.resolved();
    assert!(kernel.available(), "the {kernel:?} attention kernel needs a CPU that has it");
    #[cfg(target_arch = "x86_64")]
    {
        let ptr = SharedMut::new(out);
        match kernel {
            Kernel::Avx512 => {
                jobs.par_iter().for_each_init(avx512::Scratch::new, |scratch, &(start, len, head)| {
                    let job = Job { qkv, start, len, head, heads, d };
                    // SAFETY: AVX-512F was detected (asserted above); `out` is [slots, C]
                    // and jobs write disjoint (rows, head) blocks.
                    unsafe { avx512::head_job(job, ptr.get(), scratch) };
                });
                return;
            }
            Kernel::Avx2 => {
                jobs.par_iter().for_each_init(avx2::Scratch::new, |scratch, &(start, len, head)| {
                    let job = Job { qkv, start, len, head, heads, d };
                    // SAFETY: AVX2 and FMA were detected (asserted above); `out` is
                    // [slots, C] and jobs write disjoint (rows, head) blocks.
                    unsafe { avx2::head_job(job, ptr.get(), scratch) };
                });
                return;
            }
            Kernel::Auto | Kernel::Portable => {}
        }
    }
    let avx2 = cpu::supports(Isa::Avx2);
    let mut outs = vec![Vec::new(); jobs.len()];
    outs.par_iter_mut().zip(jobs.par_iter()).for_each_init(
        portable::Scratch::new,
        |scratch, (o, &(start, len, head))| {
            o.resize(len * d, 0.0);
            let job = Job { qkv, start, len, head, heads, d };
            if avx2 {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: AVX2 and FMA were detected.
                unsafe {
                    portable::head_job_avx2(job, o, scratch)
                };
            } else {
                portable::head_job(job, o, scratch);
            }
        },
    );
    for (&(slot, len, h), o) in jobs.iter().zip(&outs) {
        for i in 0..len {
            let dst = (slot + i) * c + h * d;
            out[dst..dst + d].copy_from_slice(&o[i * d..(i + 1) * d]);
        }
    }
}
