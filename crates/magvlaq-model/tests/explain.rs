//! Attention explanations on the tiny random model: the weights are softmaxes over the
//! tokens, importances total S and split between the sensors, and the weights with the
//! tokens they weigh rebuild the very descriptors `MagVlaq::ground` / `aerial` produce
//! (so the test fails if the explanation looked at other tokens or other queries).

use std::path::PathBuf;

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_data::lidar::{utonia_input, UtoniaInput, UtoniaInputConfig};
use magvlaq_model::aggregate::Vlaq;
use magvlaq_model::config::ModelConfig;
use magvlaq_model::explain::{aerial_alpha, aerial_attention, ground_alpha, ground_attention, vlaq_of};
use magvlaq_model::init::SeededRng;
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_model::ops::l2_normalize;

/// Queries of the tiny preset's VLAQ.
const TINY_QUERIES: usize = 4;
/// Tolerance of sums of f32 weights.
const TOL: f32 = 1e-5;
/// Tolerance of rebuilt descriptors (the same f32 operations: equal in practice).
const DESC_TOL: f32 = 1e-6;
/// Least difference a wrong rebuild (queries not shifted) makes here.
const WRONG_MIN: f32 = 1e-4;

fn tiny_config(extra: &[&str]) -> ModelConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml");
    // An open DeltaQ gate, so the ground queries really are shifted.
    let mut over = vec!["head.deltaq.alpha_init=0.5".to_string()];
    over.extend(extra.iter().map(|s| s.to_string()));
    ModelConfig::load(&path, &over).unwrap()
}

fn image(seed: u64, dev: &Device) -> Tensor<4> {
    let mut r = SeededRng::new(seed);
    let v: Vec<f32> = (0..3 * 28 * 28).map(|_| r.normal() as f32).collect();
    Tensor::from_data(TensorData::new(v, [1, 3, 28, 28]), dev)
}

/// Ground plane and a wall, 2 m x 2 m, 10 cm spacing; x in [0, 2], y in [0, 1.9],
/// z in [-1.7, 0.2] metres.
fn cloud() -> UtoniaInput {
    let mut pts = Vec::new();
    for i in 0..20 {
        for j in 0..20 {
            pts.push([i as f32 * 0.1, j as f32 * 0.1, -1.7]);
            pts.push([2.0, i as f32 * 0.1, j as f32 * 0.1 - 1.7]);
        }
    }
    utonia_input(&pts, None, &UtoniaInputConfig::default()).unwrap()
}

fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

/// VLAQ rebuilt by hand from given weights: v_s = sum_n alpha[n, s] (z_n - q_s),
/// intra-norm, output projection, L2. tokens [1, N, C], alpha [1, N, S] -> [1, out]
fn rebuild(vlaq: &Vlaq, tokens: Tensor<3>, alpha: Tensor<3>, shift: Option<Tensor<3>>) -> Tensor<2> {
    let z = match &vlaq.token_proj {
        Some(p) => p.forward(tokens),
        None => tokens,
    };
    let q = vlaq.q_k.val().unsqueeze_dim::<3>(0);
    let q = match shift {
        Some(s) => q + s,
        None => q,
    };
    let weight = alpha.clone().sum_dim(1).swap_dims(1, 2);
    let v = alpha.swap_dims(1, 2).matmul(z) - q * weight;
    let v = if vlaq.intra_norm { l2_normalize(v) } else { v };
    let [b, s, d] = v.dims();
    l2_normalize(vlaq.out_proj.forward(v.reshape([b, s * d])))
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn ground_attention_sums_splits_and_rebuilds_the_descriptor() {
    let dev = Device::flex();
    let model = MagVlaq::new(&tiny_config(&[]), None, &dev).unwrap();
    let vlaq = vlaq_of(&model).unwrap();
    let c = cloud();

    let ga = ground_alpha(&model, Some(image(1, &dev)), Some(&c), &dev).unwrap();
    let [b, n, s] = ga.alpha.dims();
    assert_eq!((b, s), (1, TINY_QUERIES));
    assert_eq!(n, ga.tokens.n_image + ga.tokens.n_lidar);
    assert_eq!(ga.tokens.n_image, 4, "28 px at patch 14: 2 x 2 patches");
    assert!(ga.tokens.n_lidar > 0);
    // Each query's weights are a softmax over all tokens.
    for total in vec_of(ga.alpha.clone().sum_dim(1)) {
        assert!((total - 1.0).abs() < TOL, "a query's weights sum to {total}");
    }
    // The weights and the tokens rebuild MagVlaq::ground's descriptor.
    let shift = ga.tokens.query_shift.clone();
    assert!(shift.is_some(), "ODE-C VLAQ shifts the ground queries");
    let rebuilt = vec_of(rebuild(vlaq, ga.tokens.tokens.clone(), ga.alpha.clone(), shift));
    let reference =
        vec_of(model.ground(Some(image(1, &dev)), Some(std::slice::from_ref(&c)), &dev).unwrap().descriptor);
    let diff = max_abs_diff(&rebuilt, &reference);
    assert!(diff < DESC_TOL, "rebuilt ground descriptor differs by {diff}");
    // The check has teeth: ignoring the query shift gives another descriptor.
    let unshifted = vec_of(rebuild(vlaq, ga.tokens.tokens.clone(), ga.alpha.clone(), None));
    assert!(max_abs_diff(&unshifted, &reference) > WRONG_MIN);

    // Importances: image + LiDAR total S; LiDAR coordinates are metres inside the scan.
    let att = ground_attention(&model, Some(image(1, &dev)), Some(&c), &dev).unwrap();
    assert_eq!(att.grid, (2, 2));
    let img = att.image.as_ref().unwrap();
    assert_eq!(img.len(), 4);
    let (coord, lid) = att.lidar.as_ref().unwrap();
    assert_eq!(coord.len(), lid.len());
    assert_eq!(lid.len(), ga.tokens.n_lidar);
    let total = att.image_total() + att.lidar_total();
    assert!((total - TINY_QUERIES as f32).abs() < TOL, "importances total {total}");
    assert!(att.image_total() > 0.0 && att.lidar_total() > 0.0);
    let per_token = vec_of(ga.alpha.sum_dim(2));
    let joined: Vec<f32> = img.iter().chain(lid.iter()).copied().collect();
    assert!(max_abs_diff(&per_token, &joined) < 1e-6, "importance = sum over queries, image first");
    let margin = 1e-3;
    for p in coord {
        assert!((-margin..=2.0 + margin).contains(&p[0]), "x {} m", p[0]);
        assert!((-margin..=1.9 + margin).contains(&p[1]), "y {} m", p[1]);
        assert!((-1.7 - margin..=0.2 + margin).contains(&p[2]), "z {} m", p[2]);
    }
    let spread =
        coord.iter().map(|p| p[0]).fold(f32::MIN, f32::max) - coord.iter().map(|p| p[0]).fold(f32::MAX, f32::min);
    assert!(spread > 0.5, "coordinates in metres, not in Utonia's 0.2-scaled units (x spread {spread})");
}

#[test]
fn a_failed_sensor_gives_the_other_all_the_weight() {
    let dev = Device::flex();
    let model = MagVlaq::new(&tiny_config(&[]), None, &dev).unwrap();
    let vlaq = vlaq_of(&model).unwrap();
    let c = cloud();
    let lidar_only = ground_attention(&model, None, Some(&c), &dev).unwrap();
    assert!(lidar_only.image.is_none());
    assert_eq!(lidar_only.grid, (0, 0));
    assert!((lidar_only.lidar_total() - TINY_QUERIES as f32).abs() < TOL);
    let camera_only = ground_attention(&model, Some(image(2, &dev)), None, &dev).unwrap();
    assert!(camera_only.lidar.is_none());
    assert!((camera_only.image_total() - TINY_QUERIES as f32).abs() < TOL);
    // Still the aggregator's own weights.
    let ga = ground_alpha(&model, None, Some(&c), &dev).unwrap();
    assert_eq!(ga.tokens.n_image, 0);
    let rebuilt = vec_of(rebuild(vlaq, ga.tokens.tokens, ga.alpha, ga.tokens.query_shift));
    let reference = vec_of(model.ground(None, Some(std::slice::from_ref(&c)), &dev).unwrap().descriptor);
    assert!(max_abs_diff(&rebuilt, &reference) < DESC_TOL);
    assert!(ground_attention(&model, None, None, &dev).is_err());
    let two = Tensor::cat(vec![image(1, &dev), image(2, &dev)], 0);
    assert!(ground_attention(&model, Some(two), None, &dev).is_err(), "one observation at a time");
}

#[test]
fn aerial_attention_averages_map_types_and_rebuilds_the_descriptor() {
    let dev = Device::flex();
    let model = MagVlaq::new(&tiny_config(&["head.map_types=2"]), None, &dev).unwrap();
    let vlaq = vlaq_of(&model).unwrap();
    let tiles = [image(3, &dev), image(4, &dev)];
    let per_type = aerial_alpha(&model, &tiles).unwrap();
    assert_eq!(per_type.len(), 2);
    let mut sum: Option<Tensor<2>> = None;
    for a in &per_type {
        assert_eq!(a.alpha.dims(), [1, 4, TINY_QUERIES]);
        for total in vec_of(a.alpha.clone().sum_dim(1)) {
            assert!((total - 1.0).abs() < TOL);
        }
        let d = rebuild(vlaq, a.tokens.clone(), a.alpha.clone(), None);
        sum = Some(match sum {
            Some(s) => s + d,
            None => d,
        });
    }
    let rebuilt = vec_of(l2_normalize(sum.unwrap().div_scalar(2.0)));
    let reference = vec_of(model.aerial(&tiles).unwrap());
    let diff = max_abs_diff(&rebuilt, &reference);
    assert!(diff < DESC_TOL, "rebuilt aerial descriptor differs by {diff}");
    let imp = aerial_attention(&model, &tiles).unwrap();
    assert_eq!(imp.len(), 4);
    assert!((imp.iter().sum::<f32>() - TINY_QUERIES as f32).abs() < TOL);
    let first = vec_of(per_type[0].alpha.clone().sum_dim(2));
    let second = vec_of(per_type[1].alpha.clone().sum_dim(2));
    let mean: Vec<f32> = first.iter().zip(&second).map(|(a, b)| (a + b) / 2.0).collect();
    assert!(max_abs_diff(&imp, &mean) < 1e-6);
    assert!(aerial_attention(&model, &tiles[..1]).is_err(), "one tile per map type");
}

#[test]
fn pooling_heads_have_no_attention() {
    let dev = Device::flex();
    let model = MagVlaq::new(&tiny_config(&["head.aggregator=\"gem\""]), None, &dev).unwrap();
    let err = ground_attention(&model, Some(image(1, &dev)), None, &dev).unwrap_err();
    assert!(err.to_string().contains("VLAQ"), "{err}");
    assert!(aerial_attention(&model, &[image(3, &dev)]).is_err());
}

#[test]
fn all_scales_fold_the_image_importance_per_patch_and_still_rebuild() {
    let dev = Device::flex();
    let model = MagVlaq::new(&tiny_config(&["head.ground_all_scales=true"]), None, &dev).unwrap();
    let vlaq = vlaq_of(&model).unwrap();
    let c = cloud();
    let ga = ground_alpha(&model, Some(image(1, &dev)), Some(&c), &dev).unwrap();
    let scales = model.head.lidar_proj.len();
    assert!(scales > 1, "the tiny preset has several scales");
    assert_eq!(ga.tokens.n_image, 4 * scales, "2 x 2 patches at every scale");
    let rebuilt = vec_of(rebuild(vlaq, ga.tokens.tokens.clone(), ga.alpha.clone(), ga.tokens.query_shift.clone()));
    let reference =
        vec_of(model.ground(Some(image(1, &dev)), Some(std::slice::from_ref(&c)), &dev).unwrap().descriptor);
    assert!(max_abs_diff(&rebuilt, &reference) < DESC_TOL);

    let att = ground_attention(&model, Some(image(1, &dev)), Some(&c), &dev).unwrap();
    let img = att.image.as_ref().unwrap();
    assert_eq!(img.len(), 4, "one importance per patch, summed over the scales");
    assert_eq!(att.image_tokens, 4 * scales, "the tokens weighed, before the fold");
    let per_token = vec_of(ga.alpha.sum_dim(2));
    for (p, got) in img.iter().enumerate() {
        let want: f32 = (0..scales).map(|s| per_token[s * 4 + p]).sum();
        assert!((got - want).abs() < 1e-6, "patch {p}: {got} against {want}");
    }
    let (coord, lid) = att.lidar.as_ref().unwrap();
    assert_eq!((coord.len(), lid.len()), (ga.tokens.n_lidar, ga.tokens.n_lidar), "a coordinate per LiDAR token");
    let total = att.image_total() + att.lidar_total();
    assert!((total - TINY_QUERIES as f32).abs() < TOL, "importances total {total}");
}

#[test]
fn aerial_all_scales_fold_per_patch_and_still_rebuild() {
    let dev = Device::flex();
    let model = MagVlaq::new(&tiny_config(&["head.aerial_all_scales=true"]), None, &dev).unwrap();
    let vlaq = vlaq_of(&model).unwrap();
    let scales = model.head.aerial_scales;
    assert!(scales > 1);
    let tiles = [image(3, &dev)];
    let per_type = aerial_alpha(&model, &tiles).unwrap();
    assert_eq!(per_type[0].alpha.dims(), [1, 4 * scales, TINY_QUERIES]);
    let rebuilt = vec_of(rebuild(vlaq, per_type[0].tokens.clone(), per_type[0].alpha.clone(), None));
    let reference = vec_of(model.aerial(&tiles).unwrap());
    assert!(max_abs_diff(&rebuilt, &reference) < DESC_TOL);
    let imp = aerial_attention(&model, &tiles).unwrap();
    assert_eq!(imp.len(), 4, "one importance per patch");
    let per_token = vec_of(per_type[0].alpha.clone().sum_dim(2));
    for (p, got) in imp.iter().enumerate() {
        let want: f32 = (0..scales).map(|s| per_token[s * 4 + p]).sum();
        assert!((got - want).abs() < 1e-6, "patch {p}: {got} against {want}");
    }
    // The aerial encoder must give the head a block per scale.
    let bad = ModelConfig::load(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml"),
        &["head.aerial_all_scales=true".to_string(), "aerial.out_blocks=[1]".to_string()],
    );
    let err = match bad {
        Ok(c) => MagVlaq::new(&c, None, &dev).map(|_| ()).unwrap_err(),
        Err(e) => e,
    };
    assert!(err.to_string().contains("aerial_all_scales"), "{err}");
}
