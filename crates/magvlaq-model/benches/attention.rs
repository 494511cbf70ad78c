//! CPU benchmark of the fused attention kernels, paired in one process: each kernel this
//! CPU can run (portable, AVX2 + FMA, AVX-512) on the same inputs, rounds interleaved so
//! that the machine's drift hits every kernel alike. Shapes: Utonia-base's patches (1,024
//! points per patch, 24-dim heads: its stages have 48..384 channels over 2..16 heads;
//! 18-dim heads of the tiny Utonia) and DINOv2's images (257 tokens, 64-dim heads, ViT-S's
//! 6 heads, a batch of 8).
//!
//! Output: one line per (shape, kernel): `shape=<name> kernel=<Kernel> ms=<median>
//! ratio_to_portable=<median of the per-round ratios>`. Environment: `ATTN_BENCH_ROUNDS`
//! (default 7). Run: `cargo bench -p magvlaq-model --bench attention` and name the SIMD
//! level beside the figures (`grep -o 'avx512f\|avx2' /proc/cpuinfo | sort -u`).

use std::time::Instant;

use magvlaq_model::encoders::utonia::patches::PatchGroup;
use magvlaq_model::init::SeededRng;
use magvlaq_model::kernels::{patch_attention_into, Kernel};

const DEFAULT_ROUNDS: usize = 7;
const SEED: u64 = 5;

struct Shape {
    name: &'static str,
    heads: usize,
    d: usize,
    groups: Vec<PatchGroup>,
}

fn shapes() -> Vec<Shape> {
    vec![
        Shape {
            name: "utonia_base_patch1024_h8_d24",
            heads: 8,
            d: 24,
            groups: vec![PatchGroup { len: 1024, count: 8 }],
        },
        Shape {
            name: "utonia_tiny_patch256_h2_d18",
            heads: 2,
            d: 18,
            groups: vec![PatchGroup { len: 256, count: 32 }],
        },
        Shape { name: "dinov2s_257tok_h6_d64_b8", heads: 6, d: 64, groups: vec![PatchGroup { len: 257, count: 8 }] },
    ]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let rounds: usize = std::env::var("ATTN_BENCH_ROUNDS").ok().and_then(|s| s.parse().ok()).unwrap_or(DEFAULT_ROUNDS);
    let kernels: Vec<Kernel> =
        [Kernel::Portable, Kernel::Avx2, Kernel::Avx512].into_iter().filter(|k| k.available()).collect();
    eprintln!(
        "kernels on this CPU: {kernels:?}; Auto = {:?}; threads = {}",
        Kernel::Auto.resolved(),
        rayon::current_num_threads()
    );
    let mut rng = SeededRng::new(SEED);
    for shape in shapes() {
        let slots: usize = shape.groups.iter().map(|g| g.len * g.count).sum();
        let qkv: Vec<f32> = (0..slots * 3 * shape.heads * shape.d).map(|_| rng.normal() as f32).collect();
        let mut out = Vec::new();
        let mut times = vec![Vec::new(); kernels.len()];
        for round in 0..=rounds {
            for (k, &kernel) in kernels.iter().enumerate() {
                let t = Instant::now();
                patch_attention_into(kernel, &qkv, shape.heads, shape.d, &shape.groups, &mut out);
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if round > 0 {
                    times[k].push(ms); // round 0 warms up
                }
            }
        }
        for (k, &kernel) in kernels.iter().enumerate() {
            let ratios: Vec<f64> = times[k].iter().zip(&times[0]).map(|(a, b)| a / b).collect();
            println!(
                "shape={} kernel={kernel:?} ms={:.2} ratio_to_portable={:.3}",
                shape.name,
                median(times[k].clone()),
                median(ratios)
            );
        }
    }
}
