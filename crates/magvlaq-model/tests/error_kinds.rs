//! Each failure is its own `ModelError` variant, carrying what failed: an override that
//! does not apply, a checkpoint of another config, an unknown weights name, inputs a
//! forward cannot take, an operation the configured head does not have.

use std::path::PathBuf;

use burn::tensor::Device;
use magvlaq_model::aggregate::query_init::kmeans;
use magvlaq_model::checkpoint::{load, save};
use magvlaq_model::config::{set_key, ModelConfig};
use magvlaq_model::head::{AggregatorKind, HeadConfig, MagVlaqHead};
use magvlaq_model::weights::fetch::get_weights_in;
use magvlaq_model::ModelError;

mod common;

fn head_cfg() -> HeadConfig {
    common::small_head_config(0)
}

#[test]
fn an_override_that_does_not_apply_names_itself() {
    let preset = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/paper.toml");
    match ModelConfig::load(&preset, &["head.vlaq.dropuot=0.1".into()]) {
        Err(ModelError::Override { assignment, reason }) => {
            assert_eq!(assignment, "head.vlaq.dropuot=0.1");
            assert!(reason.contains("\"dropuot\"") && reason.contains("dropout"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    let mut table = toml::Table::new();
    for (bad, why) in [("novalue", "not key=value"), ("=1", "no key"), ("a.b=1", "not a table")] {
        match set_key(&mut table, bad) {
            Err(ModelError::Override { assignment, reason }) => {
                assert_eq!(assignment, bad);
                assert!(reason.contains(why), "{bad}: {reason}");
            }
            other => panic!("{bad}: {other:?}"),
        }
    }
}

#[test]
fn a_checkpoint_of_another_config_lists_the_keys() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    save(&MagVlaqHead::new(&head_cfg(), &dev).unwrap(), &head_cfg(), &path).unwrap();
    let other = HeadConfig { token_norm: false, ..head_cfg() };
    let mut m = MagVlaqHead::new(&other, &dev).unwrap();
    match load(&mut m, &other, &path) {
        Err(ModelError::CheckpointConfig { path: p, differing }) => {
            assert_eq!(p, path);
            assert_eq!(differing, ["token_norm"]);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn an_unknown_weights_name_lists_the_known_ones() {
    let dir = tempfile::tempdir().unwrap();
    match get_weights_in("dinov3-huge", dir.path(), None, &mut |_| {}) {
        Err(e @ ModelError::UnknownWeights { .. }) => {
            let ModelError::UnknownWeights { name, known } = &e else { unreachable!() };
            assert_eq!(name, "dinov3-huge");
            assert!(known.iter().any(|k| k == "dinov2-small"), "{known:?}");
            assert!(e.to_string().contains("known: dinov2-small"), "{e}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn bad_inputs_and_missing_operations_are_told_apart() {
    let dev = Device::flex();
    let head = MagVlaqHead::new(&head_cfg(), &dev).unwrap();
    // No sensor at all: an input the forward cannot take.
    assert!(matches!(head.ground(None, None), Err(ModelError::Input(_))));
    // No tile where the head reads one map type: a shape error naming both counts.
    match head.aerial(&[]) {
        Err(e @ ModelError::Shape { .. }) => assert!(e.to_string().contains("1 map types"), "{e}"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(kmeans(&[0.0; 6], 3, 4, 5, 0), Err(ModelError::Input(_))));
    // A GeM head has no queries to set: an operation it does not have.
    let gem = MagVlaqHead::new(&HeadConfig { aggregator: AggregatorKind::Gem, ..head_cfg() }, &dev).unwrap();
    match gem.aggregator.with_queries(&[0.0; 12]) {
        Err(ModelError::Unsupported(why)) => assert!(why.contains("gem"), "{why}"),
        other => panic!("{other:?}"),
    }
    // A bad value of the config stays a configuration error.
    let bad = HeadConfig { map_types: 0, ..head_cfg() };
    assert!(matches!(MagVlaqHead::new(&bad, &dev), Err(ModelError::Config(_))));
}
