//! The k-means start of the VLAQ queries on the tiny synthetic world: the centroids fit
//! the sampled tokens better than the reference's orthogonal queries (lower k-means
//! inertia), the same seed gives the same queries, and the orthogonal default is left
//! untouched.

use burn::tensor::Device;
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_train::query_init::{init_queries, sample_rows};
use magvlaq_train::{build_model, RunConfig};

mod common;

const TINY: &str = include_str!("../configs/tiny.toml");

fn queries(model: &magvlaq_model::magvlaq::MagVlaq) -> Vec<f32> {
    let v = model.head.aggregator.vlaq().expect("a VLAQ head");
    v.queries().into_data().try_to_vec::<f32>().expect("f32")
}

/// Sum over rows of the squared distance to the nearest centre.
fn inertia(rows: &[f32], centres: &[f32], dim: usize) -> f64 {
    rows.chunks(dim)
        .map(|r| {
            centres
                .chunks(dim)
                .map(|c| r.iter().zip(c).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>())
                .fold(f64::INFINITY, f64::min)
        })
        .sum()
}

#[test]
fn kmeans_queries_fit_the_tokens() {
    let (_world, view) = common::tiny_train_view(5);
    let dev = Device::flex();

    let plain = RunConfig::from_toml(TINY, "tiny.toml", &["head.aggregator=\"vlaq\"".into()]).expect("config");
    let m0 = build_model(&plain, None, None, &dev).expect("model");
    let q0 = queries(&m0);
    let same = init_queries(m0, &plain, &view, None, &dev).expect("orthogonal: no-op");
    assert_eq!(queries(&same), q0, "the reference init is not touched");

    let km = RunConfig::from_toml(
        TINY,
        "tiny.toml",
        &["head.aggregator=\"vlaq\"".into(), "head.vlaq.query_init=\"kmeans\"".into()],
    )
    .expect("config");
    let m = build_model(&km, None, None, &dev).expect("model");
    let dim = m.head.aggregator.vlaq().expect("vlaq").query_dim;
    let rows = sample_rows(&m, &km, &view, None, &dev).expect("rows");
    assert!(rows.len() >= dim * km.model.head.vlaq.n_queries, "{} rows", rows.len() / dim);
    let init = init_queries(m, &km, &view, None, &dev).expect("k-means");
    let q = queries(&init);
    assert_eq!(q.len(), q0.len());
    let (fit, ortho) = (inertia(&rows, &q, dim), inertia(&rows, &q0, dim));
    assert!(fit < 0.5 * ortho, "k-means inertia {fit} vs orthogonal queries {ortho}");
    // Again with the frozen encoders' outputs from a cache (filled, then served): the
    // same queries.
    let mut caches = BranchCaches::in_memory(&km.model);
    for pass in ["filling", "served"] {
        let again = build_model(&km, None, None, &dev).expect("model");
        let again = init_queries(again, &km, &view, Some(&mut caches), &dev).expect("again");
        assert_eq!(queries(&again), q, "same seed, same queries ({pass} cache)");
    }
    assert!(caches.lidar.stats.hits > 0 && caches.image.stats.hits > 0, "the second pass was served");
}
