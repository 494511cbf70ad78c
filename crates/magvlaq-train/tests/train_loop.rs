//! The training loop end to end on the tiny synthetic world with the tiny random model:
//! loss goes down, files are written, an interrupted run resumes bit for bit (the same
//! weights, optimiser state and metrics as an uninterrupted run), a finished run refuses
//! to be overwritten. One test function: the runs share the process-wide device RNG.

use std::path::{Path, PathBuf};

use magvlaq_data::{DatasetKind, MapSelection};
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::run::{EMA_FILE, METRICS_FILE, MODEL_FILE, OPTIM_FILE, STATE_FILE};
use magvlaq_train::{train, DataSpec, Hooks, RunConfig, RunDir};

mod common;
use common::{digest, step_lines};

const TINY: &str = include_str!("../configs/tiny.toml");
const EPOCHS: usize = 3;

fn overrides() -> Vec<String> {
    [
        format!("train.epochs={EPOCHS}"),
        "train.batch=2".into(),
        "train.negs_per_query=3".into(),
        "train.neg_samples=12".into(),
        "train.cache_refresh=8".into(),
        "train.lr.head=2e-3".into(),
        "train.eval_batch=4".into(),
        "train.early_stop=0".into(),
        // Exercise the sensor-failure dropout and the augmentation paths.
        "train.modality_dropout=0.3".into(),
        "train.grad_clip=5.0".into(),
        // The weight average: validated, kept as best, tested, resumed.
        "train.ema_decay=0.9".into(),
        // The contrastive term (off by default) through a real step.
        "train.weights.contrastive=0.5".into(),
    ]
    .into()
}

#[test]
fn trains_resumes_bit_for_bit_and_evaluates() {
    let world = tempfile::tempdir().expect("tmp");
    generate(&SynthConfig::preset(Preset::Tiny, 3), world.path(), &|_| {}).expect("world");
    let spec = DataSpec::new(DatasetKind::Kitti360Ag, world.path(), MapSelection::Satellite);
    let cfg = RunConfig::from_toml(TINY, "tiny.toml", &overrides()).expect("config");
    let runs = tempfile::tempdir().expect("tmp");
    let run_a: PathBuf = runs.path().join("a");
    let run_b: PathBuf = runs.path().join("b");

    // A: uninterrupted.
    let a = train(&RunDir::new(&run_a), Some((cfg.clone(), spec.clone())), false, None, None, &Hooks::silent())
        .expect("train a");
    assert!(!a.interrupted && a.state.finished);
    assert_eq!(a.state.epochs_done, EPOCHS);
    let test = a.test.as_ref().expect("test evaluation");
    assert!(test.report.queries > 0 && test.report.database > 0);
    for f in
        ["config.toml", "data.json", METRICS_FILE, STATE_FILE, "results.json", "results.md", "best/model.safetensors"]
    {
        assert!(run_a.join(f).is_file(), "{f} missing");
    }
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_a.join("results.json")).expect("results")).expect("json");
    for k in ["1", "5", "10", "20"] {
        assert!(results["recall_at"][k].is_number(), "recall_at.{k} in {results}");
    }
    assert_eq!(results["queries"], test.report.queries);
    assert_eq!(results["split"], "test");
    // Loss went down: the last epoch's mean below the first's.
    let h = &a.state.history;
    assert!(
        h[EPOCHS - 1].train_loss < h[0].train_loss,
        "losses {:?}",
        h.iter().map(|e| e.train_loss).collect::<Vec<_>>()
    );
    assert!(h.iter().all(|e| e.val.is_some()), "validation every epoch");

    // B: killed in the middle of epoch 1, then resumed.
    let stop_at = |epoch: usize, step: usize| epoch == 1 && step == 2;
    let b = train(
        &RunDir::new(&run_b),
        Some((cfg.clone(), spec.clone())),
        false,
        None,
        None,
        &Hooks { event: &|_| {}, interrupt: &stop_at },
    )
    .expect("train b");
    assert!(b.interrupted);
    assert_eq!(b.state.epochs_done, 1, "epoch 0 finished and checkpointed");
    assert!(!run_b.join("results.json").exists());
    let resumed = train(&RunDir::new(&run_b), None, true, None, None, &Hooks::silent()).expect("resume b");
    assert!(resumed.state.finished);
    assert_eq!(resumed.state.steps_done, a.state.steps_done);
    let (la, lb) = (step_lines(&run_a), step_lines(&run_b));
    assert_eq!(la.len(), lb.len(), "step lines (the partial epoch's must be dropped)");
    for (i, (x, y)) in la.iter().zip(&lb).enumerate() {
        assert_eq!(x, y, "step line {i} differs");
    }
    let nce = la.iter().filter(|l| l.contains("\"contrastive\":")).count();
    assert!(nce > 0, "no step logged the contrastive term");
    let last = |run: &Path| run.join("checkpoint").join(format!("epoch-{:04}", EPOCHS - 1));
    for file in [MODEL_FILE, OPTIM_FILE, EMA_FILE] {
        let (da, db) = (digest(&last(&run_a).join(file)), digest(&last(&run_b).join(file)));
        assert_eq!(da.len(), db.len(), "{file}: tensor count");
        for (x, y) in da.iter().zip(&db) {
            assert_eq!(x, y, "{file}: tensor differs");
        }
    }
    assert_eq!(resumed.state.history, a.state.history);
    // The best model is the average, not the live weights of its epoch.
    // (Only the last epoch's checkpoint is kept; compare when it is the best.)
    if a.state.best_epoch == Some(EPOCHS - 1) {
        let best = digest(&run_a.join("best/model.safetensors"));
        assert_ne!(best, digest(&last(&run_a).join(MODEL_FILE)), "best/ holds the weight average");
    }
    assert_eq!(resumed.test.expect("test").report, a.test.as_ref().expect("test").report);

    // A finished run is never overwritten by a new one.
    let err = train(&RunDir::new(&run_a), Some((cfg, spec)), false, None, None, &Hooks::silent()).expect_err("exists");
    assert!(err.to_string().contains("--resume"), "{err}");
}
