//! A run whose LiDAR branch starts from pretrained weights (the shipped Utonia, its last
//! stage trained) writes compact checkpoints: the frozen Utonia tensors are left out and
//! found again in the weights cache. Training is the same as with self-contained
//! checkpoints, an interrupted compact run resumes bit for bit, and resuming without the
//! weights cache is refused. One test function: the runs share the device RNG.

use std::path::{Path, PathBuf};

use magvlaq_data::{DatasetKind, MapSelection};
use magvlaq_model::checkpoint::{read_meta, CHECKPOINT_FORMAT, FULL_CHECKPOINT_FORMAT};
use magvlaq_model::weights::fetch::get_weights_in;
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::run::MODEL_FILE;
use magvlaq_train::{train, DataSpec, Hooks, RunConfig, RunDir, TrainError};

mod common;
use common::{digest, step_lines};

const TINY: &str = include_str!("../configs/tiny.toml");
const EPOCHS: usize = 2;

fn config(compact: bool) -> RunConfig {
    let sets: Vec<String> = [
        format!("train.epochs={EPOCHS}"),
        "train.batch=2".into(),
        "train.negs_per_query=3".into(),
        "train.neg_samples=12".into(),
        "train.cache_refresh=8".into(),
        "train.eval_batch=4".into(),
        "train.early_stop=0".into(),
        "lidar.weights=\"utonia-tiny-synth\"".into(),
        "lidar.adapt={ last_stages = 1 }".into(),
        format!("train.compact_checkpoints={compact}"),
    ]
    .into();
    RunConfig::from_toml(TINY, "tiny.toml", &sets).expect("config")
}

fn last_checkpoint(run: &Path) -> PathBuf {
    run.join("checkpoint").join(format!("epoch-{:04}", EPOCHS - 1)).join(MODEL_FILE)
}

#[test]
fn compact_checkpoints_train_the_same_and_resume_from_the_weights_cache() {
    let world = tempfile::tempdir().expect("tmp");
    generate(&SynthConfig::preset(Preset::Tiny, 5), world.path(), &|_| {}).expect("world");
    let spec = DataSpec::new(DatasetKind::Kitti360Ag, world.path(), MapSelection::Satellite);
    let cache = tempfile::tempdir().expect("tmp");
    let resolve = |name: &str| get_weights_in(name, cache.path(), None, &mut |_| {});
    let runs = tempfile::tempdir().expect("tmp");
    let (compact, full, resumed) = (runs.path().join("compact"), runs.path().join("full"), runs.path().join("resumed"));

    let c = train(
        &RunDir::new(&compact),
        Some((config(true), spec.clone())),
        false,
        Some(&resolve),
        None,
        &Hooks::silent(),
    )
    .expect("compact run");
    let f =
        train(&RunDir::new(&full), Some((config(false), spec.clone())), false, Some(&resolve), None, &Hooks::silent())
            .expect("full run");
    // The same training: every step, every epoch and the test evaluation.
    assert_eq!(step_lines(&compact), step_lines(&full));
    assert_eq!(c.state.history, f.state.history);
    assert_eq!(c.test.as_ref().expect("test").report, f.test.as_ref().expect("test").report);

    // The compact checkpoint: format 2, the frozen Utonia tensors left out, the rest equal.
    let (mc, mf) = (read_meta(&last_checkpoint(&compact)).unwrap(), read_meta(&last_checkpoint(&full)).unwrap());
    assert_eq!((mc.format, mf.format), (CHECKPOINT_FORMAT, FULL_CHECKPOINT_FORMAT));
    assert_eq!(mc.pretrained.len(), 1);
    let left_out = &mc.pretrained[0].tensors;
    assert!(!left_out.is_empty() && left_out.iter().all(|t| t.starts_with("lidar.")));
    let (dc, df) = (digest(&last_checkpoint(&compact)), digest(&last_checkpoint(&full)));
    let kept: Vec<_> = df.iter().filter(|(name, _)| !left_out.contains(name)).cloned().collect();
    assert_eq!(dc, kept, "the compact file holds every other tensor, equal");
    for run in [&compact, &full] {
        assert!(run.join("best").join(MODEL_FILE).is_file());
    }
    assert_eq!(read_meta(&compact.join("best").join(MODEL_FILE)).unwrap().pretrained, mc.pretrained);
    let size = |p: &Path| std::fs::metadata(p).unwrap().len();
    assert!(size(&last_checkpoint(&compact)) < size(&last_checkpoint(&full)));

    // Interrupted in epoch 1: resuming needs the weights cache, and then continues bit for bit.
    let stop_at = |epoch: usize, step: usize| epoch == 1 && step == 2;
    let r = train(
        &RunDir::new(&resumed),
        Some((config(true), spec)),
        false,
        Some(&resolve),
        None,
        &Hooks { event: &|_| {}, interrupt: &stop_at },
    )
    .expect("interrupted run");
    assert!(r.interrupted);
    match train(&RunDir::new(&resumed), None, true, None, None, &Hooks::silent()) {
        Err(TrainError::Model(magvlaq_model::ModelError::NeedsPretrained { weights, .. })) => {
            assert_eq!(weights, ["utonia-tiny-synth"])
        }
        other => panic!("{:?}", other.err()),
    }
    let done = train(&RunDir::new(&resumed), None, true, Some(&resolve), None, &Hooks::silent()).expect("resume");
    assert_eq!(step_lines(&resumed), step_lines(&compact));
    assert_eq!(done.state.history, c.state.history);
    assert_eq!(digest(&last_checkpoint(&resumed)), dc);
    assert_eq!(done.test.expect("test").report, c.test.expect("test").report);
}
