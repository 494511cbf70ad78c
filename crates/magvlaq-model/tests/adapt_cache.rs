//! Adaptation modes (gradients by finite differences, frozen parameters get none) and the
//! frozen-prefix cache (same tokens, hits, invalidation).

mod common;

use common::*;
use magvlaq_model::adapt::adapters::{AdapterConfig, AdapterKind};
use magvlaq_model::adapt::lora::LoraConfig;
use magvlaq_model::adapt::AdaptMode;
use magvlaq_model::burn::module::Param;
use magvlaq_model::burn::tensor::{Device, Distribution, Tensor};
use magvlaq_model::cache::PrefixCache;
use magvlaq_model::encoders::ImageEncoder;

const FD_EPS: f64 = 4e-2;
const FD_REL_TOL: f64 = 5e-2;
const FD_SEED: u64 = 42;
/// f32 rounding of the loss (multi-threaded reductions vary by ~1e-5 relative), divided
/// by the step, bounds the numeric derivative's error.
const FD_ABS_TOL_PER_LOSS: f64 = 3e-4;

fn loss(enc: &ImageEncoder, x: Tensor<4>) -> Tensor<1> {
    let toks = enc.tokens(x).expect("tokens");
    toks.into_iter().map(|t| (t.clone() * t.sin()).sum()).reduce(|a, b| a + b).expect("one")
}

/// Directional finite difference of the loss along `dir` for a parameter, compared with
/// the autodiff gradient.
fn check_fd(enc: &ImageEncoder, x: Tensor<4>, get: impl Fn(&mut ImageEncoder) -> &mut Param<Tensor<2>>, label: &str) {
    let mut e = enc.clone();
    let p = get(&mut e).val();
    p.device().seed(FD_SEED);
    let dir = Tensor::<2>::random(p.dims(), Distribution::Normal(0.0, 1.0), &p.device());
    let grads = loss(enc, x.clone()).backward();
    let g = get(&mut enc.clone()).val().grad(&grads).expect(label);
    let analytic = values((g * dir.clone().inner()).sum())[0] as f64;
    let shifted = |step: f64| {
        let mut e = enc.clone();
        let slot = get(&mut e);
        let moved = (slot.val().detach() + dir.clone() * step).into_data();
        *slot = Param::from_tensor(Tensor::from_data(moved, &p.device()));
        values(loss(&e, x.clone()))[0] as f64
    };
    let base = values(loss(enc, x.clone()))[0] as f64;
    // Richardson extrapolation of two central differences cancels the O(eps^2) term.
    let central = |h: f64| (shifted(h) - shifted(-h)) / (2.0 * h);
    let numeric = (4.0 * central(FD_EPS / 2.0) - central(FD_EPS)) / 3.0;
    let diff = (analytic - numeric).abs();
    let ok = diff < FD_REL_TOL * numeric.abs() || diff < FD_ABS_TOL_PER_LOSS * base.abs();
    assert!(ok, "{label}: analytic {analytic} numeric {numeric} loss {base}");
}

#[test]
fn trainable_blocks_and_lora_pass_finite_differences() {
    let device = Device::flex().autodiff();
    let x = structured_batch(1, 28, 28, &device);
    let enc = ImageEncoder::new(random_model(3, &device), AdaptMode::LastK(2), Some(vec![1, 2]), 0, &device)
        .expect("encoder");
    check_fd(&enc, x.clone(), |e| &mut e.vit.blocks[2].mlp.fc1.base.weight, "last block fc1");
    check_fd(&enc, x.clone(), |e| &mut e.vit.blocks[1].attn.qkv.base.weight, "block 1 qkv");
    let grads = loss(&enc, x.clone()).backward();
    assert!(enc.vit.blocks[0].attn.qkv.base.weight.val().grad(&grads).is_none());

    let lora = LoraConfig { rank: 2, alpha: 4.0, blocks: vec![1, 2] };
    let mut enc = ImageEncoder::new(random_model(3, &device), AdaptMode::Lora(lora), None, 0, &device).expect("lora");
    // B starts at zero; give it values so that A's gradient is not trivially zero.
    for b in &mut enc.vit.blocks[1..] {
        if let Some(l) = b.attn.qkv.lora.as_mut() {
            l.b = Param::from_tensor(Tensor::random(l.b.val().dims(), Distribution::Normal(0.0, 0.1), &device));
        }
    }
    check_fd(&enc, x.clone(), |e| &mut e.vit.blocks[1].attn.qkv.lora.as_mut().expect("lora").a, "lora A");
    check_fd(&enc, x.clone(), |e| &mut e.vit.blocks[2].mlp.fc2.lora.as_mut().expect("lora").b, "lora B");
    let grads = loss(&enc, x.clone()).backward();
    assert!(enc.vit.blocks[1].attn.qkv.base.weight.val().grad(&grads).is_none(), "base frozen");
    assert!(enc.vit.blocks[0].mlp.fc1.lora.is_none());

    for kind in [AdapterKind::Mlp, AdapterKind::MultiConv] {
        let cfg = AdapterConfig { kind, bottleneck: 4, blocks: vec![2] };
        let enc =
            ImageEncoder::new(random_model(3, &device), AdaptMode::Adapter(cfg), None, 0, &device).expect("adapter");
        let grads = loss(&enc, x.clone()).backward();
        let b = &enc.vit.blocks[2];
        let up = match kind {
            AdapterKind::Mlp => b.mlp_adapter.as_ref().map(|a| a.up.weight.val()),
            AdapterKind::MultiConv => b.conv_adapter.as_ref().map(|a| a.up.weight.val()),
        };
        assert!(up.expect("adapter").grad(&grads).is_some(), "{kind:?} adapter trains");
        assert!(b.mlp.fc1.base.weight.val().grad(&grads).is_none(), "{kind:?} backbone frozen");
    }

    let frozen = ImageEncoder::new(random_model(3, &device), AdaptMode::Frozen, None, 0, &device).expect("frozen");
    let grads = loss(&frozen, x.clone().require_grad()).backward();
    assert!(frozen.vit.blocks[2].mlp.fc1.base.weight.val().grad(&grads).is_none());
}

#[test]
fn prefix_cache_serves_the_same_tokens_and_invalidates() {
    let device = Device::flex();
    let x = structured_batch(2, 28, 42, &device);
    let enc = ImageEncoder::new(random_model(4, &device), AdaptMode::LastK(2), Some(vec![0, 2, 3]), 0, &device)
        .expect("encoder");
    assert_eq!(enc.frozen_prefix(), 2);
    let plain: Vec<Vec<f32>> = enc.tokens(x.clone()).expect("tokens").into_iter().map(values).collect();
    let dir = tempfile::tempdir().expect("tmp");
    let mut cache = PrefixCache::on_disk("pre-v1", dir.path()).expect("cache");
    for round in 0..2 {
        let cached: Vec<Vec<f32>> =
            enc.tokens_cached(x.clone(), &mut cache).expect("cached").into_iter().map(values).collect();
        for (a, b) in plain.iter().zip(&cached) {
            assert!(max_abs_diff(a, b) < 1e-5, "round {round}");
        }
    }
    assert_eq!((cache.stats.misses, cache.stats.hits), (2, 2));
    // Disk: a fresh cache on the same folder hits.
    let mut again = PrefixCache::on_disk("pre-v1", dir.path()).expect("cache");
    enc.tokens_cached(x.clone(), &mut again).expect("disk");
    assert_eq!(again.stats.hits, 2);
    // Another preprocessing: miss.
    let mut other = PrefixCache::on_disk("pre-v2", dir.path()).expect("cache");
    enc.tokens_cached(x.clone(), &mut other).expect("other");
    assert_eq!(other.stats.misses, 2);
    // New prefix weights: rebind and miss; the tokens follow the new weights.
    let mut enc2 = enc.clone();
    let w = enc2.vit.blocks[0].ls1.val();
    enc2.vit.blocks[0].ls1 = Param::from_tensor(w * 0.5);
    let before = cache.stats;
    let t2 = enc2.tokens_cached(x.clone(), &mut cache).expect("rebound");
    assert_eq!(cache.stats.rebinds, before.rebinds + 1);
    assert_eq!(cache.stats.misses, before.misses + 2);
    let want = values(enc2.tokens(x.clone()).expect("tokens").remove(0));
    assert!(max_abs_diff(&values(t2[0].clone()), &want) < 1e-5);
    // Trainable-block weights are not part of the key: changing them still hits.
    let mut enc3 = enc.clone();
    let w = enc3.vit.blocks[3].ls2.val();
    enc3.vit.blocks[3].ls2 = Param::from_tensor(w * 2.0);
    let mut fresh = PrefixCache::in_memory("pre-v1");
    enc.tokens_cached(x.clone(), &mut fresh).expect("fill");
    enc3.tokens_cached(x, &mut fresh).expect("reuse");
    assert_eq!(fresh.stats.hits, 2);
}

#[test]
fn batch_keys_equal_single_image_keys() {
    let device = Device::flex();
    let x = structured_batch(3, 28, 42, &device);
    let enc =
        ImageEncoder::new(random_model(3, &device), AdaptMode::LastK(1), Some(vec![2]), 0, &device).expect("encoder");
    let mut cache = PrefixCache::in_memory("pre-v1");
    enc.tokens_cached(x.clone(), &mut cache).expect("bind");
    let keys = cache.keys(x.clone().into_data()).expect("keys");
    assert_eq!(keys.len(), 3);
    for (i, k) in keys.iter().enumerate() {
        assert_eq!(*k, cache.key(x.clone().narrow(0, i, 1).into_data()).expect("key"), "image {i}");
        assert_eq!(k.len(), 64, "256-bit hex key");
    }
    assert!(keys[0] != keys[1] && keys[1] != keys[2], "distinct images, distinct keys");
    // Another context (preprocessing) changes every key.
    let mut other = PrefixCache::in_memory("pre-v2");
    enc.tokens_cached(x.clone(), &mut other).expect("bind");
    let other_keys = other.keys(x.into_data()).expect("keys");
    assert!(keys.iter().zip(&other_keys).all(|(a, b)| a != b));
}

#[test]
fn only_the_deepest_block_is_final_normed_when_asked() {
    use magvlaq_model::encoders::dinov2::FinalNorm;
    let device = Device::flex();
    let x = structured_batch(2, 28, 42, &device);
    let every = ImageEncoder::new(random_model(4, &device), AdaptMode::LastK(2), Some(vec![0, 2, 3]), 0, &device)
        .expect("encoder");
    let last = every.clone().with_final_norm(FinalNorm::LastBlock);
    let normed: Vec<Vec<f32>> = every.tokens(x.clone()).expect("tokens").into_iter().map(values).collect();
    let raw: Vec<Vec<f32>> = last.tokens(x.clone()).expect("tokens").into_iter().map(values).collect();
    // The deepest block is the same; the shallower ones are the raw residual stream: not
    // unit-variance rows, and their LayerNorm is the normed tokens.
    assert!(max_abs_diff(&normed[2], &raw[2]) < 1e-6, "the deepest block is normed either way");
    let c = 16;
    for s in 0..2 {
        assert!(max_abs_diff(&normed[s], &raw[s]) > 1e-2, "block {s} differs");
        for (row_n, row_r) in normed[s].chunks(c).zip(raw[s].chunks(c)).take(5) {
            let mean = row_r.iter().sum::<f32>() / c as f32;
            let var = row_r.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / c as f32;
            let ln: Vec<f32> = row_r.iter().map(|v| (v - mean) / (var + 1e-6).sqrt()).collect();
            // The random model's final LayerNorm has unit weight and zero bias.
            assert!(max_abs_diff(&ln, row_n) < 1e-3, "block {s}: LN(raw) is the normed row");
        }
    }
    // The frozen-prefix cache (raw blocks stored, normed on the way out) serves the same.
    let mut cache = PrefixCache::in_memory("pre-v1");
    let cached: Vec<Vec<f32>> = last.tokens_cached(x, &mut cache).expect("cached").into_iter().map(values).collect();
    for (a, b) in raw.iter().zip(&cached) {
        assert!(max_abs_diff(a, b) < 1e-5);
    }
}
