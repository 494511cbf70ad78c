//! Utonia trained as the official UtoniaFE trains it: the stem with the last stage
//! (`lidar.train_stem`) and stochastic depth in the training forwards (`lidar.drop_path`),
//! end to end through `train`: the stem's weights move only when it trains, drop-path
//! changes the training steps, and the same seed gives the same run.

use std::path::Path;

use magvlaq_data::{DatasetKind, MapSelection};
use magvlaq_model::weights::state_dict::read_safetensors;
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::{train, DataSpec, Hooks, RunConfig, RunDir};

mod common;
use common::step_losses;

const TINY: &str = include_str!("../configs/tiny.toml");
const QUERIES: usize = 4;

fn config(train_stem: bool, drop_path: f32) -> RunConfig {
    let sets: Vec<String> = vec![
        "train.epochs=1".into(),
        "train.batch=2".into(),
        format!("train.queries_per_epoch={QUERIES}"),
        format!("train.cache_refresh={QUERIES}"),
        "train.negs_per_query=2".into(),
        "train.neg_samples=8".into(),
        "train.eval_batch=4".into(),
        "train.lr.lidar=1e-2".into(),
        "lidar.adapt={ last_stages = 1 }".into(),
        format!("lidar.train_stem={train_stem}"),
        format!("lidar.drop_path={drop_path}"),
    ];
    RunConfig::from_toml(TINY, "tiny.toml", &sets).expect("config")
}

/// The Utonia weights of a run's best model whose key contains `part`, by key.
fn utonia_weights(run: &Path, part: &str) -> Vec<(String, Vec<f32>)> {
    let dict = read_safetensors(&run.join("best/model.safetensors")).expect("best model");
    let mut v: Vec<(String, Vec<f32>)> = dict
        .iter()
        .filter(|(k, _)| k.starts_with("lidar.") && k.contains(part))
        .map(|(k, t)| (k.clone(), t.data.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn the_stem_trains_when_asked_and_drop_path_is_seeded() {
    let world = tempfile::tempdir().expect("tmp");
    generate(&SynthConfig::preset(Preset::Tiny, 3), world.path(), &|_| {}).expect("world");
    let spec = DataSpec::new(DatasetKind::Kitti360Ag, world.path(), MapSelection::Satellite);
    let runs = tempfile::tempdir().expect("tmp");
    let run = |name: &str, train_stem: bool, drop_path: f32| {
        let dir = runs.path().join(name);
        train(
            &RunDir::new(&dir),
            Some((config(train_stem, drop_path), spec.clone())),
            false,
            None,
            None,
            &Hooks::silent(),
        )
        .expect("train");
        dir
    };
    let a = run("stem-drop", true, 0.3);
    let again = run("stem-drop-again", true, 0.3);
    let no_drop = run("stem", true, 0.0);
    let frozen_stem = run("drop", false, 0.3);
    let (la, lb) = (step_losses(&a), step_losses(&again));
    assert_eq!(la.len(), QUERIES / 2);
    assert_eq!(la, lb, "same seed, same drop-path masks, same steps");
    let ln = step_losses(&no_drop);
    assert_ne!(la[0], ln[0], "drop-path makes the first training forward another one");
    // The stem moved only where it trains; the frozen stages stayed as loaded.
    let stem = |run: &Path| utonia_weights(run, "embedding");
    let (sa, sn, sf) = (stem(&a), stem(&no_drop), stem(&frozen_stem));
    assert!(!sf.is_empty(), "the checkpoint holds the stem");
    assert_eq!(sa.iter().map(|s| &s.0).collect::<Vec<_>>(), sf.iter().map(|s| &s.0).collect::<Vec<_>>());
    assert_ne!(sa, sf, "a trainable stem is updated");
    assert_ne!(sn, sf, "a trainable stem is updated without drop-path too");
    let (fa, ff) = (utonia_weights(&a, "stages.1."), utonia_weights(&frozen_stem, "stages.1."));
    assert!(!fa.is_empty());
    assert_eq!(fa, ff, "stage 1 is frozen whether the stem trains or not");
}
