//! Gradient accumulation end to end: with losses that are means over the batch (the
//! triplet term alone), micro-batches of 1 accumulated twice train as batches of 2 (the
//! same step losses, step for step), and the epoch has one optimiser step per
//! `batch * accumulate` queries.

use magvlaq_data::{DatasetKind, MapSelection};
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::{train, DataSpec, Hooks, RunConfig, RunDir};

mod common;
use common::step_losses;

const TINY: &str = include_str!("../configs/tiny.toml");
const QUERIES: usize = 6;

fn config(batch: usize, accumulate: usize) -> RunConfig {
    let sets: Vec<String> = [
        "train.epochs=1".to_string(),
        format!("train.batch={batch}"),
        format!("train.accumulate={accumulate}"),
        format!("train.queries_per_epoch={QUERIES}"),
        format!("train.cache_refresh={QUERIES}"),
        "train.negs_per_query=2".into(),
        "train.neg_samples=8".into(),
        "train.lr.head=2e-3".into(),
        "train.eval_batch=4".into(),
        // Only the triplet term: a mean over the batch, so it splits into micro-batches.
        "train.weights.aux=0".into(),
        "train.weights.query_shift=0".into(),
        // Scans augmented per query index: the same draws whichever micro-batch holds it.
        "train.augment.yaw=false".into(),
        "train.augment.drop_rgb=0".into(),
        "train.augment.drop_normals=0".into(),
    ]
    .into();
    RunConfig::from_toml(TINY, "tiny.toml", &sets).expect("config")
}

#[test]
fn micro_batches_accumulate_into_the_large_batch_step() {
    let world = tempfile::tempdir().expect("tmp");
    generate(&SynthConfig::preset(Preset::Tiny, 3), world.path(), &|_| {}).expect("world");
    let spec = DataSpec::new(DatasetKind::Kitti360Ag, world.path(), MapSelection::Satellite);
    let runs = tempfile::tempdir().expect("tmp");
    let mut losses = Vec::new();
    for (name, batch, accumulate) in [("big", 2, 1), ("micro", 1, 2), ("small", 1, 1)] {
        let dir = runs.path().join(name);
        let out = train(
            &RunDir::new(&dir),
            Some((config(batch, accumulate), spec.clone())),
            false,
            None,
            None,
            &Hooks::silent(),
        )
        .expect("train");
        assert_eq!(out.state.steps_done as usize, QUERIES.div_ceil(batch * accumulate), "{name}: optimiser steps");
        losses.push(step_losses(&dir));
    }
    let (big, micro, small) = (&losses[0], &losses[1], &losses[2]);
    assert_eq!(big.len(), 3);
    assert_eq!(micro.len(), 3);
    for (i, (a, b)) in big.iter().zip(micro).enumerate() {
        assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "step {i}: batch 2 loss {a}, 2 x 1 accumulated {b}");
    }
    // Without accumulation the batch of 1 takes other steps: the comparison can fail.
    assert_eq!(small.len(), QUERIES);
    assert!((small[2] - big[1]).abs() > 1e-6 || (small[1] - big[1]).abs() > 1e-6);
}
