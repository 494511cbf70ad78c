//! `magvlaq train`: trains a preset on a dataset into a run directory (resolved config,
//! metrics.jsonl, per-epoch checkpoints, the best model, results of the test split once,
//! plots), or continues one with `--resume`.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::{Context, Result};
use clap::Args;
use magvlaq_data::{DatasetKind, MapSelection};
use magvlaq_train::{DataSpec, Event, Hooks, RunConfig, RunDir, TrainOutcome};

use super::embed::resolve_weights;
use crate::ui::{Phase, Ui};

/// Options of `magvlaq train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Preset (TOML: the model tables and [train]), e.g. configs/demo.toml. Not needed with --resume.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override config keys: --set train.epochs=10 --set head.vlaq.dropout=0.1 (repeatable).
    #[arg(long = "set")]
    pub set: Vec<String>,
    #[arg(long)]
    pub dataset: Option<DatasetKind>,
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Aerial maps trained against.
    #[arg(long, default_value = "satellite")]
    pub maps: MapSelection,
    /// Run directory (created; must not hold a run unless --resume).
    #[arg(long)]
    pub run: PathBuf,
    /// Continue the run in --run after its last finished epoch.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub split: super::SplitArgs,
    /// Keep the frozen encoders' outputs under this directory (about 0.5 MB per image and
    /// 0.1 MB per scan), so later trainings and evaluations with the same weights skip
    /// them. Entries are keyed by content and weights; one directory serves every run.
    #[arg(long)]
    pub feature_cache: Option<PathBuf>,
}

/// The loop's events as progress: a bar (on a terminal) or timed plain lines per data
/// phase and per epoch, and one line when an epoch ends.
pub struct TrainProgress<'a> {
    ui: &'a Ui,
    epoch: Mutex<Option<Phase<'a>>>,
    phase: Mutex<Option<(String, Phase<'a>)>>,
}

impl<'a> TrainProgress<'a> {
    pub fn new(ui: &'a Ui) -> Self {
        Self { ui, epoch: Mutex::new(None), phase: Mutex::new(None) }
    }

    /// Renders one event.
    pub fn on(&self, e: &Event) {
        match e {
            Event::Phase { name, done, total } => {
                let Ok(mut slot) = self.phase.lock() else { return };
                if !matches!(&*slot, Some((n, _)) if n == name) {
                    if let Some((_, p)) = slot.take() {
                        p.finish("done");
                    }
                    *slot = Some((name.clone(), self.ui.phase(name, *total as u64)));
                }
                if let Some((_, p)) = slot.as_ref() {
                    p.set(*done as u64, *total as u64);
                }
                if done >= total {
                    if let Some((_, p)) = slot.take() {
                        p.finish(&format!("{total} done"));
                    }
                }
            }
            Event::Step { epoch, step_in_epoch, steps_in_epoch, loss, samples_per_s, cores_busy } => {
                let Ok(mut slot) = self.epoch.lock() else { return };
                if *step_in_epoch == 0 || slot.is_none() {
                    if let Some(p) = slot.take() {
                        p.finish("interrupted");
                    }
                    *slot = Some(self.ui.phase(&format!("epoch {epoch}"), *steps_in_epoch as u64));
                }
                if let Some(p) = slot.as_ref() {
                    p.note(&format!("loss {loss:.4}, {samples_per_s:.1} samples/s, {cores_busy:.1} cores busy"));
                    p.set(*step_in_epoch as u64 + 1, *steps_in_epoch as u64);
                }
            }
            Event::Epoch(r) => {
                let val = r.val.as_ref().map_or("no validation split".to_string(), |v| {
                    v.iter().map(|(k, x)| format!("R@{k} {x:.1}")).collect::<Vec<_>>().join(" ")
                });
                let diag = r
                    .val_diagnostics
                    .as_ref()
                    .map_or(String::new(), |d| format!(" ({})", magvlaq_train::diagnostics::summary(d)));
                let summary = format!("train loss {:.4}; val {val}{diag}", r.train_loss);
                match self.epoch.lock().ok().and_then(|mut slot| slot.take()) {
                    Some(p) => {
                        p.finish(&summary);
                    }
                    None => self.ui.say(&format!("epoch {}: {summary}", r.epoch)),
                }
            }
            Event::Note(n) => tracing::info!("{n}"),
        }
    }
}

/// Writes the loss and validation plots of a run.
pub fn plot_run(run: &RunDir) -> Result<()> {
    let metrics_path = run.path(magvlaq_train::run::METRICS_FILE);
    let m = crate::report::curves::read_metrics(&metrics_path)?;
    let dir = run.path("plots");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    crate::report::curves::plot_losses(&m, &dir.join("losses.png"))?;
    crate::report::curves::plot_val_recall(&m, &dir.join("val_recall.png"))?;
    Ok(())
}

/// Prints what a finished run gave.
pub fn summary(run: &RunDir, out: &TrainOutcome) {
    if let Some(t) = &out.test {
        let recall: Vec<String> = t.report.recall_at.iter().map(|(k, v)| format!("R@{k} {v:.1}")).collect();
        println!(
            "test ({}): {} (best epoch {:?}, {} queries, {} tiles) -> {}",
            t.setting.label(),
            recall.join(" "),
            out.state.best_epoch,
            t.report.queries,
            t.report.database,
            run.root.join(magvlaq_train::report::RESULTS_JSON).display()
        );
    }
}

/// Runs `magvlaq train`.
pub fn run(args: &TrainArgs) -> Result<()> {
    let run = RunDir::new(&args.run);
    let setup = if args.resume {
        if args.config.is_some() || !args.set.is_empty() {
            anyhow::bail!("--resume continues the run with its own config.toml; drop --config/--set");
        }
        None
    } else {
        let config = args.config.as_ref().context("--config is required for a new run")?;
        let cfg = RunConfig::load(config, &args.set).with_context(|| format!("reading {}", config.display()))?;
        let kind = args.dataset.context("--dataset is required for a new run")?;
        let root = args.root.clone().context("--root is required for a new run")?;
        let split = args.split.config();
        split.validate().context("the split options")?;
        let (sequences, all_sequences) = (args.split.sequences.sequences.clone(), args.split.sequences.all_sequences);
        Some((cfg, DataSpec { split, sequences, all_sequences, ..DataSpec::new(kind, root, args.maps) }))
    };
    let caches = match &args.feature_cache {
        Some(dir) => {
            let model_cfg = match &setup {
                Some((cfg, _)) => cfg.model.clone(),
                None => run.load_setup().with_context(|| format!("reading the run {}", run.root.display()))?.0.model,
            };
            Some(super::feature_caches(&model_cfg, Some(dir))?)
        }
        None => None,
    };
    let ui = Ui::detect(false);
    let progress = TrainProgress::new(&ui);
    let hooks = Hooks { event: &|e| progress.on(e), interrupt: &|_, _| false };
    let out = magvlaq_train::train(&run, setup, args.resume, Some(&resolve_weights), caches, &hooks)
        .with_context(|| format!("training in {}", run.root.display()))?;
    plot_run(&run)?;
    summary(&run, &out);
    Ok(())
}
