//! One (ablation, seed) of the demo's table: reused from a previous demo in the same
//! output folder, read from a `--records` record, or trained and evaluated (with both
//! sensor failures and the CSLS ranking for the default model).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use magvlaq_data::Split;
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::embed::{embed_rows, EmbedOptions, SensorDrop, Side};
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_train::eval::{evaluate_run, with_csls, EvalSetting};
use magvlaq_train::trainer::build_model;
use magvlaq_train::{DataSpec, Event, Hooks, RunConfig, RunDir};

use super::demo::DemoPreset;
use super::demo_ablations::{Ablation, DEFAULT_ABLATION};
use super::demo_records::{disagreement, lookup, Recorded};
use super::demo_reuse::{previous, record, FinishedRun, Previous, FINISHED_FILE};
use super::demo_table::Scored;
use super::embed::resolve_weights;
use crate::ui::Ui;

/// One finished (ablation, seed) of the table.
pub(super) struct JobOut {
    pub(super) ablation: usize,
    pub(super) seed: u64,
    /// Its run folder (for a run read from a record: the record).
    pub(super) run: PathBuf,
    pub(super) test: Scored,
    pub(super) failures: Vec<(SensorDrop, Scored)>,
    /// The test split re-ranked with CSLS (default model only).
    pub(super) csls: Option<Scored>,
    /// The build that trained it, when it was read from a `--records` record.
    pub(super) from_record: Option<String>,
}

/// Neighbours of the CSLS hubness correction of the demo's extra row: each test tile's
/// penalty is its mean cosine to its 10 nearest validation queries (Conneau et al. 2018
/// use 10).
pub(super) const DEMO_CSLS_K: usize = 10;

/// What every job shares: the preset, the folders, whether finished runs are reused.
pub(super) struct JobContext<'a> {
    pub(super) base: &'a DemoPreset,
    pub(super) world: &'a Path,
    pub(super) runs: &'a Path,
    pub(super) reuse: bool,
    pub(super) build: Option<String>,
    /// `--records`.
    pub(super) records: Option<&'a Path>,
}

/// Trains and evaluates one (ablation, seed), or reuses the run a previous demo finished.
pub(super) fn job(
    ctx: &JobContext<'_>,
    ab: &Ablation,
    seed: u64,
    caches: BranchCaches,
    ui: &Ui,
) -> Result<(JobOut, BranchCaches)> {
    let (base, world, runs) = (ctx.base, ctx.world, ctx.runs);
    let phase = ui.phase(&format!("training {} seed {seed}", ab.key), 0);
    let on_event = |e: &Event| match e {
        Event::Step { epoch, step_in_epoch, steps_in_epoch, .. } => {
            phase.note(&format!("epoch {epoch}"));
            phase.set(*step_in_epoch as u64 + 1, *steps_in_epoch as u64);
        }
        Event::Phase { name, done, total } => {
            phase.note(name);
            phase.set(*done as u64, *total as u64);
        }
        Event::Epoch(_) | Event::Note(_) => {}
    };
    let hooks = Hooks { event: &on_event, interrupt: &|_, _| false };
    let mut overrides = base.overrides.clone();
    overrides.extend(ab.overrides.iter().cloned());
    overrides.push(format!("train.seed={seed}"));
    overrides.push(format!("head.seed={seed}"));
    let cfg = RunConfig::from_toml(base.text, base.origin, &overrides)?;
    let spec = DataSpec { split: base.split, ..DataSpec::new(magvlaq_data::DatasetKind::Kitti360Ag, world, ab.maps) };
    let name = format!("{}-seed{seed}", ab.key);
    let dir = runs.join(&name);
    let run = RunDir::new(&dir);
    let config_text = cfg.to_toml()?;
    let recorded = match ctx.records {
        Some(r) => lookup(r, &name, &config_text, &spec)?,
        None => Recorded::None,
    };
    if ctx.reuse {
        match previous(&dir, &run.best_model(), ctx.build.as_deref(), &config_text, &spec)? {
            Previous::Reusable(f) => {
                let r1 = f.test.report.recall_at.get("1").unwrap_or(f64::NAN);
                phase.finish(&format!("reused {} (test R@1 {r1:.1})", dir.join(FINISHED_FILE).display()));
                if let (Some(r), Recorded::None) = (ctx.records, &recorded) {
                    super::demo_records::write(r, &name, &f)?;
                }
                let out = JobOut {
                    ablation: 0,
                    seed,
                    run: dir,
                    test: f.test,
                    failures: f.failures,
                    csls: f.csls,
                    from_record: None,
                };
                return Ok((out, caches));
            }
            Previous::Stale(why) => ui.say(&format!("{}: not reused ({why}); training again", dir.display())),
            Previous::None => {}
        }
        // A record stands in for the run, except for the default model (its checkpoint
        // is needed later; it trains and is checked against its record below).
        if ab.key != DEFAULT_ABLATION {
            if let Recorded::Matching(f) = &recorded {
                let r1 = f.test.report.recall_at.get("1").unwrap_or(f64::NAN);
                phase.finish(&format!("from the record of {} (test R@1 {r1:.1}; trained by {})", name, f.build));
                let f = (**f).clone();
                let out = JobOut {
                    ablation: 0,
                    seed,
                    run: super::demo_records::record_path(ctx.records.unwrap_or(runs), &name),
                    test: f.test,
                    failures: f.failures,
                    csls: f.csls,
                    from_record: Some(f.build),
                };
                return Ok((out, caches));
            }
        }
    }
    if let Recorded::Stale(why) = &recorded {
        ui.say(&format!("record of {name}: not used ({why}); kept as it is"));
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    let out = magvlaq_train::train(
        &run,
        Some((cfg.clone(), spec.clone())),
        false,
        Some(&resolve_weights),
        Some(caches),
        &hooks,
    )
    .with_context(|| format!("training {}", dir.display()))?;
    // The demo trains every run afresh: the resume state is never read again.
    run.remove_checkpoints().with_context(|| format!("removing the checkpoints of {}", dir.display()))?;
    let mut caches = out.caches;
    let test_eval = out.test.context("the run gave no test evaluation")?;
    let mut failures = Vec::new();
    let mut csls = None;
    if ab.sensor_failures {
        let device = Device::flex();
        let model = build_model(&cfg, Some(&resolve_weights), Some(&run.best_model()), &device)?;
        // The hubness-corrected ranking: penalties from the validation queries (held out
        // from training, never the test queries).
        let val = spec.open(Split::Val)?;
        let rows: Vec<usize> = (0..val.queries.len()).collect();
        let opts = EmbedOptions { batch: cfg.train.eval_batch, ..EmbedOptions::default() };
        let reference =
            embed_rows(&model, &cfg.model, &val, Side::Ground, &rows, &opts, Some(&mut caches), &device, &|_, _| {})?;
        let corrected =
            with_csls(&test_eval, &reference, DEMO_CSLS_K, &cfg.train.recall_at, cfg.train.negative_radius)?;
        let slug = format!("{}-csls{DEMO_CSLS_K}", test_eval.setting.slug());
        magvlaq_train::report::write_results(&dir.join("eval").join(slug), &[&corrected], out.state.best_epoch)?;
        csls = Some(Scored::of(corrected));
        let view = spec.open(Split::Test)?;
        for drop in [SensorDrop::Camera, SensorDrop::Lidar] {
            let setting = EvalSetting { split: Split::Test, maps: ab.maps, drop: Some(drop) };
            let e = evaluate_run(&model, &cfg, &view, setting, Some(&mut caches), &device, &|_, _| {})?;
            magvlaq_train::report::write_results(&dir.join("eval").join(setting.slug()), &[&e], out.state.best_epoch)?;
            failures.push((drop, Scored::of(e)));
        }
    }
    let summary = format!(
        "test R@1 {:.1}, {} distinct top-1",
        test_eval.report.recall_at.get("1").unwrap_or(f64::NAN),
        test_eval.diagnostics.collapse.distinct_top1
    );
    let test = Scored::of(test_eval);
    // Trained here while a record of the same config and data exists: the two must agree.
    if let Recorded::Matching(f) = &recorded {
        let failures_of =
            |v: &[(SensorDrop, Scored)], d: SensorDrop| v.iter().find(|(x, _)| *x == d).map(|(_, s)| s.clone());
        let mut pairs = vec![("test".to_string(), Some(test.clone()), Some(f.test.clone()))];
        for d in [SensorDrop::Camera, SensorDrop::Lidar] {
            pairs.push((format!("{d:?} fails"), failures_of(&failures, d), failures_of(&f.failures, d)));
        }
        pairs.push(("CSLS".to_string(), csls.clone(), f.csls.clone()));
        for (what, here, theirs) in pairs {
            if let (Some(h), Some(t)) = (here, theirs) {
                if let Some(why) = disagreement(&h, &t) {
                    anyhow::bail!(
                        "{name} ({what}) trained here disagrees with its record in {} (trained by {}): {why}. \
                         The records came from a build that trains differently: use another --records folder",
                        ctx.records.map(|p| p.display().to_string()).unwrap_or_default(),
                        f.build
                    );
                }
            }
        }
    }
    let finished = ctx.build.as_ref().map(|build| FinishedRun {
        build: build.clone(),
        config: config_text,
        data: spec,
        test: test.clone(),
        failures: failures.clone(),
        csls: csls.clone(),
    });
    if let Some(finished) = &finished {
        record(&dir, finished)?;
        // A new record; one already there (matching, or of another config) is kept.
        if let (Some(r), Recorded::None) = (ctx.records, &recorded) {
            super::demo_records::write(r, &name, finished)?;
        }
    }
    phase.finish(&summary);
    Ok((JobOut { ablation: 0, seed, run: dir, test, failures, csls, from_record: None }, caches))
}
