//! The paper preset's LiDAR augmentation (`scale_law = log_uniform_anisotropic`) against
//! draws of the official KITTI360-AG code (tools/make_official_layer_fixtures.py calls
//! `_rand_rotation_outdoor_scene`, `_rand_scale_jitter(1.1)` and
//! `_rand_anisotropic_jitter(1.1)` of the checkout 10,000 times, numpy seeded with 0): the
//! two samplers use different random streams, so the test compares distributions, by the
//! two-sample Kolmogorov-Smirnov distance, of what a point undergoes: each axis's total
//! scale, the tilt of the vertical and the heading of the forward axis.

use std::path::Path;

use magvlaq_data::lidar::augment::{AugmentDraw, LidarAugment, ScaleLaw};

/// Above the 0.1 % critical value of the two-sample KS statistic at n = m = 10,000
/// (1.95 * sqrt(2 / 10,000) = 0.028): a law that differs by more fails.
const KS_MAX: f64 = 0.03;

/// `name` of a safetensors file of little-endian f32s: (shape, values).
fn tensor(bytes: &[u8], name: &str) -> (Vec<usize>, Vec<f32>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let t = &header[name];
    assert_eq!(t["dtype"], "F32", "{name}");
    let shape = t["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
    let [a, b] = [0, 1].map(|i| t["data_offsets"][i].as_u64().unwrap() as usize + 8 + n);
    (shape, bytes[a..b].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
}

fn ks(mut a: Vec<f64>, mut b: Vec<f64>) -> f64 {
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let (mut i, mut j, mut d) = (0, 0, 0.0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
    }
    d
}

/// The official row-vector rotation `p @ R` of point `p`, then the per-axis scale.
fn official_apply(r: &[f32], s: &[f32], p: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| (0..3).map(|i| p[i] * f64::from(r[i * 3 + k])).sum::<f64>() * f64::from(s[k]))
}

#[test]
fn the_log_uniform_anisotropic_augmentation_draws_as_the_official_code() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/official_augment.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let (shape, scale) = tensor(&bytes, "axis_scale");
    let (_, rot) = tensor(&bytes, "rotation");
    let n = shape[0];
    assert_eq!(shape, [n, 3]);
    let aug = LidarAugment { scale_law: ScaleLaw::LogUniformAnisotropic, ..LidarAugment::default() };
    let ours: Vec<AugmentDraw> = (0..n as u64).map(|seed| aug.draw(seed)).collect();

    // Each axis's total scale s * a_k: log-triangular on [-2 ln 1.1, 2 ln 1.1].
    for k in 0..3 {
        let theirs = (0..n).map(|i| f64::from(scale[i * 3 + k]).ln()).collect();
        let mine = ours.iter().map(|d| f64::from(d.axis_scale[k]).ln()).collect();
        let d = ks(mine, theirs);
        eprintln!("axis {k} scale: KS {d:.4}");
        assert!(d < KS_MAX, "axis {k} scale: KS {d}");
    }
    // The uniform law (one factor in [0.9, 1.1]) is another distribution: the test can tell.
    let uniform: Vec<f64> =
        (0..n as u64).map(|s| f64::from(LidarAugment::default().draw(s).axis_scale[0]).ln()).collect();
    let theirs0: Vec<f64> = (0..n).map(|i| f64::from(scale[i * 3]).ln()).collect();
    let d = ks(uniform, theirs0);
    eprintln!("uniform law against the official: KS {d:.4}");
    assert!(d > 3.0 * KS_MAX, "the uniform law must differ");

    // Rotation (scale 1): the vertical's tilt and the forward axis's heading.
    let unit = |d: &AugmentDraw, p: [f32; 3]| LidarAugment::apply(&AugmentDraw { axis_scale: [1.0; 3], ..*d }, &[p])[0];
    let one = [1.0f32; 3];
    let (mut tilt_ours, mut tilt_theirs, mut head_ours, mut head_theirs) = (vec![], vec![], vec![], vec![]);
    for (i, d) in ours.iter().enumerate() {
        let r = &rot[i * 9..(i + 1) * 9];
        tilt_ours.push(f64::from(unit(d, [0.0, 0.0, 1.0])[2]));
        tilt_theirs.push(official_apply(r, &one, [0.0, 0.0, 1.0])[2]);
        let f = unit(d, [1.0, 0.0, 0.0]);
        head_ours.push(f64::from(f[1]).atan2(f64::from(f[0])));
        let g = official_apply(r, &one, [1.0, 0.0, 0.0]);
        head_theirs.push(g[1].atan2(g[0]));
    }
    let d = ks(tilt_ours, tilt_theirs);
    eprintln!("tilt: KS {d:.4}");
    assert!(d < KS_MAX, "tilt of the vertical: KS {d}");
    let d = ks(head_ours, head_theirs);
    eprintln!("heading: KS {d:.4}");
    assert!(d < KS_MAX, "heading: KS {d}");
}
