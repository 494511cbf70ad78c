//! The demo's unseen world: a world of a seed the demo never trains on, made beside the
//! last training, and every default run's scores on its test split.

use std::path::PathBuf;

use anyhow::{Context, Result};
use magvlaq_data::{MapSelection, Split};
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_synth::{Preset, SynthConfig};
use magvlaq_train::eval::{evaluate_run, EvalSetting};
use magvlaq_train::trainer::build_model;
use magvlaq_train::{DataSpec, RunConfig, RunDir};

use super::demo::{preset, warm_views, world, DemoArgs};
use super::demo_ablations::{Ablation, DEFAULT_ABLATION};
use super::demo_job::JobOut;
use super::demo_table::{chance_row, Row, Scored};
use super::embed::resolve_weights;
use crate::ui::Ui;

/// The seed of the unseen world every trained ODE-C model is also tested on (neither the
/// demo world, 0, nor the world the shipped Utonia was pre-trained on, 101).
pub(super) const UNSEEN_WORLD_SEED: u64 = 7;
/// Its sequences (at most): half the demo world, to keep the demo within 20 minutes.
const UNSEEN_WORLD_SEQUENCES: usize = 2;

/// The unseen world: the demo preset's world with another seed and fewer sequences.
fn unseen_world_config(preset: Preset) -> SynthConfig {
    let mut cfg = SynthConfig::preset(preset, UNSEEN_WORLD_SEED);
    cfg.sequences = cfg.sequences.min(UNSEEN_WORLD_SEQUENCES);
    cfg
}

/// The unseen world's folder.
fn unseen_dir(args: &DemoArgs) -> PathBuf {
    args.out.join(format!("world-{}-seed{UNSEEN_WORLD_SEED}", args.preset))
}

/// Makes the unseen world and fills the caches with its test split's frozen features (the
/// untrained model of `cfg`: the frozen encoders every run shares). A training worker runs
/// it once the queue holds no training: with three runs on two workers, one worker would
/// otherwise sit idle through the last training.
pub(super) fn prepare_unseen(
    args: &DemoArgs,
    spec: &DataSpec,
    cfg: &RunConfig,
    caches: &mut BranchCaches,
    ui: &Ui,
) -> Result<()> {
    let dir = unseen_dir(args);
    world(ui, &unseen_world_config(preset(&args.preset)?.world), &dir)?;
    let view = DataSpec { root: dir, ..spec.clone() }.open(Split::Test)?;
    let device = Device::flex();
    let model = build_model(cfg, Some(&resolve_weights), None, &device)?;
    let phase = ui.phase(&format!("unseen world (seed {UNSEEN_WORLD_SEED}): frozen features"), 0);
    warm_views(&model, cfg, std::iter::once(&view), caches, &device, &phase)?;
    phase.finish(&format!("{} queries, {} tiles", view.queries.len(), view.tiles.len()));
    Ok(())
}

/// Every default (ODE-C VLAQ) run on the test split of the unseen world: chance and the
/// trained models, and the size of that split.
pub(super) fn unseen_rows(
    args: &DemoArgs,
    spec: &DataSpec,
    results: &[JobOut],
    abl: &[Ablation],
    caches: &mut BranchCaches,
    radius: f64,
    ui: &Ui,
) -> Result<(Vec<Row>, usize, usize)> {
    // Made beside the trainings (`prepare_unseen`); reused here.
    let dir = unseen_dir(args);
    world(ui, &unseen_world_config(preset(&args.preset)?.world), &dir)?;
    let view = DataSpec { root: dir, ..spec.clone() }.open(Split::Test)?;
    let chance = chance_row(&format!("unseen world (seed {UNSEEN_WORLD_SEED}): chance"), &view, radius)?;
    let mut trained = Row::new(&format!(
        "unseen world (seed {UNSEEN_WORLD_SEED}, {} tiles): ODE-C VLAQ (default) trained on the demo world",
        view.tiles.len()
    ));
    let device = Device::flex();
    let setting = EvalSetting { split: Split::Test, maps: MapSelection::Satellite, drop: None };
    for r in results.iter().filter(|r| abl[r.ablation].key == DEFAULT_ABLATION) {
        let run = RunDir::new(&r.run);
        let (cfg, _) = run.load_setup().with_context(|| format!("reading {}", r.run.display()))?;
        let model = build_model(&cfg, Some(&resolve_weights), Some(&run.best_model()), &device)?;
        let e = evaluate_run(&model, &cfg, &view, setting, Some(caches), &device, &|_, _| {})?;
        let slug = format!("{}@unseen-seed{UNSEEN_WORLD_SEED}", setting.slug());
        magvlaq_train::report::write_results(&r.run.join("eval").join(slug), &[&e], None)?;
        trained.add(&Scored::of(e), Some(&r.run));
    }
    Ok((vec![chance, trained], view.queries.len(), view.tiles.len()))
}
