//! The f32 matrix-product floor of this machine and the bf16 dense layers against f32,
//! on the dense shapes of a DINOv2 ViT-S/14 block at 224 px, batch 8 (2,056 token rows).
//!
//! - `floor`: `gemm` on a 2048^3 f32 product, the best of the repetitions, in GFLOP/s.
//!   The ViT-S forward's f32 floor is its 12.2 GFLOP per image at that rate.
//! - each shape: f32 (`DenseLinear::forward_into` on unpacked weights, `gemm`), bf16
//!   (`PackedBf16::product`) and packed f32 (`PackedF32::product`, the AVX2 path of
//!   prepacked layers), interleaved, best of the repetitions, the ratio bf16 / f32 and the
//!   median over repetitions of packed-f32 / f32, in this one process.
//!
//! Run: `cargo bench -p magvlaq-kernels --bench dense` (`DENSE_BENCH_REPS`, default 10).

use std::time::Instant;

use magvlaq_kernels::bf16::{self, PackedBf16};
use magvlaq_kernels::cpu;
use magvlaq_kernels::packed::PackedF32;
use magvlaq_kernels::rows::DenseLinear;

/// Side of the square floor product.
const FLOOR_SIDE: usize = 2048;
/// Token rows of a ViT-S/14 batch of 8 at 224 px: 8 x (1 + 16 x 16).
const ROWS: usize = 2056;
/// ViT-S/14 dense layers: (name, d_in, d_out).
const SHAPES: [(&str, usize, usize); 4] =
    [("qkv", 384, 1152), ("proj", 384, 384), ("fc1", 384, 1536), ("fc2", 1536, 384)];
/// FLOP of one ViT-S/14 forward at 224 px (dense layers and attention products).
const VIT_S_GFLOP: f64 = 12.2;
/// Default repetitions.
const DEFAULT_REPS: usize = 10;

fn values(len: usize, seed: u32) -> Vec<f32> {
    (0..len as u32)
        .map(|i| ((i.wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}

fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let reps =
        std::env::var("DENSE_BENCH_REPS").ok().and_then(|v| v.parse().ok()).filter(|&n| n > 0).unwrap_or(DEFAULT_REPS);
    println!(
        "# dense layers, {} threads, SIMD level {}, bf16 path {}, best of {reps}",
        rayon::current_num_threads(),
        cpu::isa().level(),
        bf16::path_name()
    );
    let s = FLOOR_SIDE;
    let (a, b) = (values(s * s, 1), values(s * s, 2));
    let mut c = vec![0f32; s * s];
    let floor_s = best(reps.min(5), || magvlaq_kernels::rows::matmul_into(&a, &b, &mut c, s, s, s));
    let floor_gflops = 2.0 * (s as f64).powi(3) / floor_s / 1e9;
    let packed_sq = PackedBf16::new(&b, s, s);
    let bf16_sq_s = best(reps.min(5), || packed_sq.product(&a, None, &mut c, false));
    println!(
        "case=floor f32_gflops={floor_gflops:.1} bf16_gflops={:.1} vit_s_f32_floor_ms_per_image={:.1}",
        2.0 * (s as f64).powi(3) / bf16_sq_s / 1e9,
        VIT_S_GFLOP / floor_gflops * 1e3
    );
    let mut total = (0.0, 0.0);
    for (name, k, n) in SHAPES {
        let x = values(ROWS * k, 3);
        let w = values(k * n, 4);
        let bias = values(n, 5);
        let dense = DenseLinear::new(w.clone(), Some(bias.clone()), k, n).expect("shape");
        let packed = PackedBf16::new(&w, k, n);
        let packed32 = PackedF32::new(&w, k, n);
        let mut out32 = Vec::new();
        let mut out16 = vec![0f32; ROWS * n];
        let mut outp = vec![0f32; ROWS * n];
        let (mut t32, mut t16, mut tp) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut ratios = Vec::new();
        for _ in 0..reps {
            let a = best(1, || dense.forward_into(&x, &mut out32));
            t32 = t32.min(a);
            t16 = t16.min(best(1, || packed.product(&x, Some(&bias), &mut out16, false)));
            let b = best(1, || packed32.product(&x, Some(&bias), &mut outp, false));
            tp = tp.min(b);
            ratios.push(b / a);
        }
        ratios.sort_by(f64::total_cmp);
        let packed_ratio = ratios[ratios.len() / 2];
        total = (total.0 + t32, total.1 + t16);
        let gf = |t: f64| 2.0 * (ROWS * k * n) as f64 / t / 1e9;
        println!(
            "case={name} rows={ROWS} k={k} n={n} f32_ms={:.2} bf16_ms={:.2} packed_f32_ms={:.2} f32_gflops={:.1} \
             bf16_gflops={:.1} packed_f32_gflops={:.1} ratio={:.3} packed_f32_ratio={packed_ratio:.3}",
            t32 * 1e3,
            t16 * 1e3,
            tp * 1e3,
            gf(t32),
            gf(t16),
            gf(tp),
            t16 / t32
        );
    }
    println!(
        "case=block-dense f32_ms={:.2} bf16_ms={:.2} ratio={:.3}",
        total.0 * 1e3,
        total.1 * 1e3,
        total.1 / total.0
    );
}
