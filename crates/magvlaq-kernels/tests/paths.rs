//! Every SIMD path of the kernels against brute force and against the portable path, on
//! this CPU; each test prints the paths it ran (`cargo test -p magvlaq-kernels --
//! --nocapture`; tools/test.sh shows them in CI's log).

use magvlaq_kernels::attention::{patch_attention_with, Kernel, PatchGroup};
use magvlaq_kernels::knn::{self, dot_block};

/// Seeded values in [-scale, scale) (a linear congruential sequence).
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// `softmax(q k^T / sqrt(d)) v` per patch and head in f64, `qkv` `[P, 3, H, d]` -> `[P, H * d]`.
fn brute_attention(qkv: &[f32], heads: usize, d: usize, groups: &[PatchGroup]) -> Vec<f32> {
    let c = heads * d;
    let slots: usize = groups.iter().map(|g| g.len * g.count).sum();
    let at = |slot: usize, part: usize, h: usize, i: usize| f64::from(qkv[slot * 3 * c + part * c + h * d + i]);
    let mut out = vec![0.0f32; slots * c];
    let mut start = 0;
    for g in groups {
        for _ in 0..g.count {
            for h in 0..heads {
                for r in start..start + g.len {
                    let logits: Vec<f64> = (start..start + g.len)
                        .map(|k| (0..d).map(|i| at(r, 0, h, i) * at(k, 1, h, i)).sum::<f64>() / (d as f64).sqrt())
                        .collect();
                    let top = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let w: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
                    let total: f64 = w.iter().sum();
                    for i in 0..d {
                        let v: f64 = (start..start + g.len).zip(&w).map(|(k, wk)| wk * at(k, 2, h, i)).sum();
                        out[r * c + h * d + i] = (v / total) as f32;
                    }
                }
            }
            start += g.len;
        }
    }
    out
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn every_attention_kernel_equals_brute_force_and_the_portable_one() {
    let kernels: Vec<Kernel> =
        [Kernel::Portable, Kernel::Avx2, Kernel::Avx512].into_iter().filter(|k| k.available()).collect();
    // Head dims of Utonia (18) and DINOv2 (64) and odd chunkings; patch lengths that are not
    // multiples of the kernels' row and key blocks.
    for (heads, d) in [(2usize, 18usize), (3, 12), (2, 64), (1, 6), (2, 36)] {
        let groups =
            [PatchGroup { len: 37, count: 2 }, PatchGroup { len: 5, count: 1 }, PatchGroup { len: 16, count: 1 }];
        let slots: usize = groups.iter().map(|g| g.len * g.count).sum();
        let qkv = values(slots * 3 * heads * d, (heads * 100 + d) as u64, 3.0);
        let want = brute_attention(&qkv, heads, d, &groups);
        let portable = patch_attention_with(Kernel::Portable, &qkv, heads, d, &groups);
        for &kernel in &kernels {
            let out = patch_attention_with(kernel, &qkv, heads, d, &groups);
            let err = max_abs_diff(&out, &want);
            assert!(err < 1e-5, "{kernel:?} heads {heads} dim {d}: {err} from brute force");
            assert!(max_abs_diff(&out, &portable) < 1e-5, "{kernel:?} against the portable kernel");
        }
    }
    println!("attention kernels tested on this CPU: {kernels:?} (Auto = {:?})", Kernel::Auto.resolved());
}

#[test]
fn every_knn_kernel_equals_the_portable_one_on_real_valued_data() {
    let kernels = knn::Kernel::available();
    for dim in [7usize, 64, 256, 259] {
        let (m, n) = (5, 37);
        let q = values(m * dim, dim as u64, 1.0);
        let r = values(n * dim, dim as u64 + 1, 1.0);
        let mut want = vec![0.0f32; m * n];
        dot_block(knn::Kernel::Portable, &q, &r, dim, &mut want);
        for i in 0..m {
            for j in 0..n {
                let exact: f64 = (0..dim).map(|t| f64::from(q[i * dim + t]) * f64::from(r[j * dim + t])).sum();
                assert!((f64::from(want[i * n + j]) - exact).abs() < 1e-4, "portable dim {dim}");
            }
        }
        for &kernel in &kernels {
            let mut s = vec![f32::NAN; m * n];
            dot_block(kernel, &q, &r, dim, &mut s);
            assert!(max_abs_diff(&s, &want) < 1e-4, "{kernel:?} dim {dim}");
        }
    }
    println!("k-NN kernels tested on this CPU: {kernels:?} (detected {:?})", knn::Kernel::detect());
}
