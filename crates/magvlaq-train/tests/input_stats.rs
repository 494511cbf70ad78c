//! `head.standardise_inputs` on the tiny synthetic world: the measured statistics
//! standardise the sampled tokens (per-channel mean 0, std 1), the same seed gives the
//! same statistics, the statistics do not train, a head without the option is untouched,
//! and with identity statistics the descriptors equal those of a head without them.

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::head::input_norm::channel_stats;
use magvlaq_model::head::InputNorm;
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_train::input_stats::{init_input_stats, sample_input_rows};
use magvlaq_train::{build_model, RunConfig};

mod common;

const TINY: &str = include_str!("../configs/tiny.toml");
const ON: &str = "head.standardise_inputs=true";

fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32")
}

/// Standardised `rows` `[M, C]` through `norm`, as the head applies it.
fn through(norm: &InputNorm, rows: &[f32], dev: &Device) -> Vec<f32> {
    let c = norm.dim();
    let x = Tensor::<2>::from_data(TensorData::new(rows.to_vec(), [rows.len() / c, c]), dev);
    norm.forward(x).into_data().try_to_vec::<f32>().expect("f32")
}

#[test]
fn measured_statistics_standardise_the_sampled_tokens() {
    let (_world, view) = common::tiny_train_view(5);
    let dev = Device::flex();

    // Off: no statistics tensors, init is a no-op.
    let off = RunConfig::from_toml(TINY, "tiny.toml", &[]).expect("config");
    let m0 =
        init_input_stats(build_model(&off, None, None, &dev).expect("model"), &off, &view, None, &dev).expect("no-op");
    assert!(m0.head.image_input.is_empty() && m0.head.lidar_input.is_empty() && m0.head.aerial_input.is_empty());

    let on = RunConfig::from_toml(TINY, "tiny.toml", &[ON.into()]).expect("config");
    let h = &on.model.head;
    let fresh = build_model(&on, None, None, &dev).expect("model");
    assert_eq!((fresh.head.image_input.len(), fresh.head.lidar_input.len()), (h.scales(), h.scales()));
    assert_eq!(fresh.head.aerial_input.len(), h.map_types);
    let rows = sample_input_rows(&fresh, &on, &view, None, &dev).expect("rows");
    let m = init_input_stats(fresh, &on, &view, None, &dev).expect("stats");
    let inputs = m.head.image_input.iter().zip(&rows.image).chain(m.head.lidar_input.iter().zip(&rows.lidar));
    let mut checked = 0;
    for (norm, r) in inputs.chain(m.head.aerial_input.iter().zip(&rows.aerial)) {
        assert!(!r.is_empty(), "every input got rows");
        let (mean, std) = channel_stats(&through(norm, r, &dev), norm.dim()).expect("rows");
        for (j, (mu, s)) in mean.iter().zip(&std).enumerate() {
            assert!(mu.abs() < 1e-3, "channel {j}: mean {mu} after standardising");
            // A (near-)constant channel is only centred (std floored).
            let (_, raw_std) = channel_stats(r, norm.dim()).expect("rows");
            if raw_std[j] > 1e-2 {
                assert!((s - 1.0).abs() < 1e-3, "channel {j}: std {s} after standardising");
            }
        }
        checked += 1;
    }
    assert_eq!(checked, 2 * h.scales() + h.map_types);
    // Raw tokens are not standardised already (else the test proves nothing).
    let (raw_mean, _) = channel_stats(&rows.image[0], m.head.image_input[0].dim()).expect("rows");
    assert!(raw_mean.iter().any(|v| v.abs() > 0.1), "raw image tokens have offsets");

    // Again, the frozen encoders' outputs served by caches (filled by the first pass,
    // then read back by source without the scans): the same statistics, to the bit.
    let dir = tempfile::tempdir().expect("tmp");
    let mut caches = BranchCaches::on_disk(&on.model, dir.path()).expect("caches");
    let first = build_model(&on, None, None, &dev).expect("model");
    let filled = init_input_stats(first, &on, &view, Some(&mut caches), &dev).expect("fill");
    assert!(caches.lidar.stats.misses > 0 && caches.image.stats.misses > 0, "the first pass computes");
    let mut reread = BranchCaches::on_disk(&on.model, dir.path()).expect("caches");
    let again = build_model(&on, None, None, &dev).expect("model");
    let again = init_input_stats(again, &on, &view, Some(&mut reread), &dev).expect("again");
    assert_eq!((reread.lidar.stats.misses, reread.image.stats.misses), (0, 0), "everything served");
    for model in [&filled, &again] {
        let pairs = model.head.image_input.iter().zip(&m.head.image_input);
        let pairs = pairs.chain(model.head.lidar_input.iter().zip(&m.head.lidar_input));
        for (x, y) in pairs.chain(model.head.aerial_input.iter().zip(&m.head.aerial_input)) {
            assert_eq!(vec1(x.mean.val()), vec1(y.mean.val()), "same seed, cached or not");
            assert_eq!(vec1(x.inv_std.val()), vec1(y.inv_std.val()), "same seed, cached or not");
        }
    }
    assert!(!m.head.image_input[0].mean.is_require_grad(), "statistics are frozen");
}

#[test]
fn identity_statistics_change_no_descriptor() {
    let dev = Device::flex();
    let off = RunConfig::from_toml(TINY, "tiny.toml", &[]).expect("config");
    let on = RunConfig::from_toml(TINY, "tiny.toml", &[ON.into()]).expect("config");
    let (a, b) = (build_model(&off, None, None, &dev).expect("a"), build_model(&on, None, None, &dev).expect("b"));
    let c = on.model.head.aerial_dim;
    let tiles = vec![Tensor::<3>::from_data(
        TensorData::new((0..2 * 5 * c).map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0).collect::<Vec<_>>(), [2, 5, c]),
        &dev,
    )];
    let da = a.head.aerial(&tiles).expect("a").into_data().try_to_vec::<f32>().expect("f32");
    let db = b.head.aerial(&tiles).expect("b").into_data().try_to_vec::<f32>().expect("f32");
    assert_eq!(da, db, "the statistics start as the identity and draw nothing from the head's seed");
    // Set statistics act: mean = the tokens' own values of channel 0 shifts the output.
    let mut b = b;
    let mut mean = vec![0.0f32; c];
    mean[0] = 5.0;
    b.head.aerial_input = vec![InputNorm::identity(c, &dev).with_stats(&mean, &vec![1.0; c]).expect("stats")];
    let dc = b.head.aerial(&tiles).expect("c").into_data().try_to_vec::<f32>().expect("f32");
    assert_ne!(da, dc);
}
