//! The bf16 path of frozen blocks (`image.frozen_precision = "bf16"`): close to f32 but
//! not equal to it, part of the prefix cache's key, and a config key that round-trips.
//! The kernel's arithmetic itself is pinned in `magvlaq-kernels` (`bf16` tests: brute
//! force over bf16-rounded operands, native against emulated).

mod common;

use std::path::PathBuf;

use common::{max_abs_diff, random_model, structured_batch, values};
use magvlaq_model::adapt::AdaptMode;
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::cache::PrefixCache;
use magvlaq_model::config::ModelConfig;
use magvlaq_model::encoders::{FrozenPrecision, ImageEncoder};

/// Cosine of two equal-length vectors.
fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb)
}

fn encoder(precision: FrozenPrecision, device: &Device) -> ImageEncoder {
    let vit = random_model(4, device).with_frozen_precision(precision);
    ImageEncoder::new(vit, AdaptMode::LastK(1), Some(vec![1, 3]), 0, device).expect("encoder")
}

#[test]
fn bf16_frozen_blocks_stay_close_to_f32() {
    let device = Device::flex();
    let x = structured_batch(2, 28, 42, &device);
    let f32_tokens: Vec<Vec<f32>> =
        encoder(FrozenPrecision::F32, &device).tokens(x.clone()).expect("f32").into_iter().map(values).collect();
    let bf16_tokens: Vec<Vec<f32>> =
        encoder(FrozenPrecision::Bf16, &device).tokens(x).expect("bf16").into_iter().map(values).collect();
    for (scale, (a, b)) in f32_tokens.iter().zip(&bf16_tokens).enumerate() {
        let err = max_abs_diff(a, b);
        let cos = cosine(a, b);
        // bf16 keeps 8 significant bits: the tokens move, by about 1e-2 of their size.
        assert!(err > 1e-5, "scale {scale}: bf16 tokens equal f32 ({err}): the bf16 path did not run");
        assert!(cos > 0.999, "scale {scale}: cosine {cos} (max abs diff {err})");
    }
}

#[test]
fn the_precision_is_part_of_the_prefix_cache_key() {
    let device = Device::flex();
    let x = structured_batch(2, 28, 42, &device);
    let (f32_enc, bf16_enc) = (encoder(FrozenPrecision::F32, &device), encoder(FrozenPrecision::Bf16, &device));
    let mut cache = PrefixCache::in_memory("pre-v1");
    f32_enc.tokens_cached(x.clone(), &mut cache).expect("f32 fill");
    let rebinds = cache.stats.rebinds;
    let cached = bf16_enc.tokens_cached(x.clone(), &mut cache).expect("bf16");
    assert_eq!(cache.stats.rebinds, rebinds + 1, "another precision rebinds the cache");
    assert_eq!((cache.stats.misses, cache.stats.hits), (4, 0), "bf16 entries are not served from f32 ones");
    let direct = bf16_enc.tokens(x.clone()).expect("bf16 direct");
    for (a, b) in cached.into_iter().zip(direct) {
        assert!(max_abs_diff(&values(a), &values(b)) < 1e-6, "cached bf16 tokens are the bf16 tokens");
    }
    // And back: the f32 entries are still there.
    f32_enc.tokens_cached(x, &mut cache).expect("f32 again");
    assert_eq!(cache.stats.hits, 2);
}

#[test]
fn frozen_precision_is_a_branch_key() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo.toml");
    let plain = ModelConfig::load(&path, &[]).expect("demo");
    assert_eq!(plain.image.frozen_precision, FrozenPrecision::F32);
    assert!(!plain.to_toml().expect("toml").contains("frozen_precision"), "the default is left out of saved configs");
    let sets = ["image.frozen_precision=\"bf16\"".to_string(), "aerial.frozen_precision=\"bf16\"".into()];
    let c = ModelConfig::load(&path, &sets).expect("bf16");
    assert_eq!((c.image.frozen_precision, c.aerial.frozen_precision), (FrozenPrecision::Bf16, FrozenPrecision::Bf16));
    let again = ModelConfig::from_toml(&c.to_toml().expect("toml"), "resolved", &[]).expect("round trip");
    assert_eq!(again, c);
    let e = ModelConfig::load(&path, &["image.frozen_precision=\"int4\"".into()]).unwrap_err().to_string();
    assert!(e.contains("int4") || e.contains("frozen_precision"), "{e}");
}
