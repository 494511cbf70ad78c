//! The paper preset's learning-rate schedule against the official code: the rates, epoch by
//! epoch, of lit/module.py's two ReduceLROnPlateau schedulers stepped by
//! `maybe_step_r1_schedulers` over a made-up R@1 history (tools/make_official_layer_fixtures.py
//! runs them with torch). magvlaq runs the same history through what the trainer runs after
//! each epoch (`PlateauConfig::metric`, then `ReduceLrOnPlateau::step_adam`), with the paper
//! preset's `train.plateau`.

use std::path::Path;

use magvlaq_train::optim::{AdamSettings, GroupedAdam, ParamGroup};
use magvlaq_train::run::EpochRecord;
use magvlaq_train::RunConfig;
use serde_json::Value;

const PAPER: &str = include_str!("../configs/paper.toml");

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn the_paper_plateau_schedule_is_the_official_one() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/official_plateau.json");
    let fixture: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let r1 = floats(&fixture["r1"]);
    let want: Vec<Vec<f64>> = fixture["lr_after_epoch"].as_array().unwrap().iter().map(floats).collect();
    let initial = floats(&fixture["initial_lr"]);

    let plateau = RunConfig::from_toml(PAPER, "paper.toml", &[]).unwrap().train.plateau;
    let groups = initial.iter().enumerate().map(|(i, &lr)| ParamGroup::new(format!("g{i}"), [format!("p{i}.")], lr));
    let mut adam = GroupedAdam::new(groups.collect(), AdamSettings::default()).unwrap();
    let mut scheduler = plateau.scheduler().unwrap();
    let mut history: Vec<EpochRecord> = Vec::new();
    let mut reductions = 0;
    for (epoch, (&r, want)) in r1.iter().zip(&want).enumerate() {
        let val = [("1".to_string(), r), ("5".to_string(), 100.0)].into_iter().collect();
        let record =
            EpochRecord { epoch, train_loss: 0.0, val: Some(val), score: Some(r + 100.0), val_diagnostics: None };
        if let Some(m) = plateau.metric(&history, &record) {
            reductions += usize::from(scheduler.step_adam(m, &mut adam).unwrap());
        }
        history.push(record);
        let got: Vec<f64> = adam.groups().iter().map(|g| g.lr).collect();
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() <= 1e-12 * w.abs().max(1e-12),
                "epoch {epoch} (R@1 {r}): rates {got:?}, official {want:?}"
            );
        }
    }
    assert!(reductions >= 5, "the history exercises the schedule ({reductions} reductions)");
    // The default (ours: the selection score from the first epoch) is another schedule here.
    let ours = RunConfig::from_toml(
        PAPER,
        "paper.toml",
        &["train.plateau.monitor=\"score\"".into(), "train.plateau.start_at=0".into()],
    )
    .unwrap()
    .train
    .plateau;
    let mut adam = GroupedAdam::new(vec![ParamGroup::new("g", ["p."], 1e-5)], AdamSettings::default()).unwrap();
    let mut s = ours.scheduler().unwrap();
    let mut history = Vec::new();
    for (epoch, &r) in r1.iter().enumerate().take(9) {
        let val = [("1".to_string(), r)].into_iter().collect();
        let record = EpochRecord { epoch, train_loss: 0.0, val: Some(val), score: Some(r), val_diagnostics: None };
        if let Some(m) = ours.metric(&history, &record) {
            s.step_adam(m, &mut adam).unwrap();
        }
        history.push(record);
    }
    assert!(adam.groups()[0].lr < 1e-5, "ungated, the flat stretch below 50 reduces the rate");
}
