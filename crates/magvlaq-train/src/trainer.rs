//! The training loop: epochs of mined triplets, validation Recall@K each epoch for model
//! selection (never the test split), ReduceLROnPlateau, early stopping, an atomic
//! checkpoint per epoch, bit-for-bit `--resume`, and the final test evaluation once.

use std::time::Instant;

use burn::module::Module;
use burn::tensor::Device;
use magvlaq_data::lidar::UtoniaInputConfig;
use magvlaq_data::Split;
use magvlaq_geo::MiningRadii;
use magvlaq_io::FileError;
use magvlaq_model::checkpoint::{self, PretrainedPart};
use magvlaq_model::embed::{embed_rows, EmbedOptions, Side};
use magvlaq_model::magvlaq::{BranchCaches, MagVlaq, WeightsResolver};

use crate::config::{GroupLrs, RunConfig};
use crate::data::{DataSpec, TrainData};
use crate::error::{Result, TrainError};
use crate::eval::{evaluate_run, selection_score, EvalSetting, Evaluation};
use crate::metrics::{EpochLine, MetricsLine, StepLine};
use crate::mining::{random_triplets, select_triplets, tiles_to_embed, MiningPlan, NegativeMining, Rows, Triplet};
use crate::optim::{GroupedAdam, ParamGroup, WeightEma};
use crate::rng::Rng;
use crate::run::{EpochRecord, MetricsLog, RunDir, RunState, EMA_FILE, METRICS_FILE, MODEL_FILE, OPTIM_FILE};
use crate::step::{train_step, StepContext};

/// Serialises model construction (see [`build_model`]).
static BUILD_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

const STREAM_ORDER: u64 = 10;
const STREAM_NEGATIVES: u64 = 11;

/// What the loop reports while it runs.
#[derive(Debug, Clone)]
pub enum Event {
    /// A phase with a known amount of work (mining, validation, test).
    Phase { name: String, done: usize, total: usize },
    /// After each optimisation step.
    Step {
        epoch: usize,
        step_in_epoch: usize,
        steps_in_epoch: usize,
        loss: f64,
        samples_per_s: f64,
        /// Process CPU seconds / wall seconds over the step (NaN where unavailable).
        cores_busy: f64,
    },
    /// After each epoch.
    Epoch(EpochRecord),
    /// Something worth a log line.
    Note(String),
}

/// Callbacks of a training run.
pub struct Hooks<'a> {
    pub event: &'a dyn Fn(&Event),
    /// Asked before each step (epoch, step in epoch): `true` stops the run as a kill
    /// would, leaving the last finished epoch's checkpoint (tests use it).
    pub interrupt: &'a dyn Fn(usize, usize) -> bool,
}

impl Hooks<'_> {
    pub fn silent() -> Hooks<'static> {
        Hooks { event: &|_| {}, interrupt: &|_, _| false }
    }
}

/// How a call to [`train`] ended.
#[derive(Debug)]
pub struct TrainOutcome {
    pub state: RunState,
    /// The test evaluation (once, at the end, with the best model).
    pub test: Option<Evaluation>,
    /// True when the interrupt hook stopped the run.
    pub interrupted: bool,
    /// The caches, for the next run of the same preprocessing.
    pub caches: BranchCaches,
}

/// The aerial encoders' module paths (map type 0's, and the others' with
/// `aerial.encoder_per_map_type`).
const AERIAL_PREFIXES: [&str; 2] = ["aerial.", "aerial_by_type."];

/// The parameter groups of MAG-VLAQ, by module path: the three encoders, then DeltaQ
/// and the head's LiDAR side when they have their own rates, then the rest of the head.
pub fn param_groups(cfg: &RunConfig) -> Vec<ParamGroup> {
    let lr = &cfg.train.lr;
    let g = |name: &str, prefix: &str, lr: f64| ParamGroup::new(name, [prefix], lr);
    let mut groups = vec![
        g("image", "image.", lr.image),
        ParamGroup::new("aerial", AERIAL_PREFIXES, lr.aerial),
        g("lidar", "lidar.", lr.lidar),
    ];
    if let Some(r) = lr.deltaq {
        groups.push(g("deltaq", GroupLrs::DELTAQ_PREFIX, r));
    }
    if let Some(r) = lr.lidar_head {
        groups.push(ParamGroup::new("lidar_head", GroupLrs::LIDAR_HEAD_PREFIXES, r));
    }
    groups.push(g("head", "", lr.head));
    groups
}

/// The learning rate of each parameter group, by name.
fn lr_map(adam: &GroupedAdam) -> std::collections::BTreeMap<String, f64> {
    adam.lrs().into_iter().collect()
}

/// Builds the model: from a checkpoint when given (its tensors, and the pretrained files
/// it was trained from through `resolve` when it leaves their frozen tensors out), else
/// fresh, loading the pretrained weights the config names through `resolve`.
pub fn build_model(
    cfg: &RunConfig,
    resolve: Option<WeightsResolver<'_>>,
    weights: Option<&std::path::Path>,
    device: &Device,
) -> Result<MagVlaq> {
    // Random parts (a random-weight encoder) draw from the process-wide device RNG: seed
    // and build under a lock, so that runs in parallel threads get their own draws.
    let _guard = BUILD_LOCK.lock().unwrap_or_else(|p| p.into_inner());
    device.seed(cfg.train.seed);
    Ok(match weights {
        Some(w) => MagVlaq::from_checkpoint(&cfg.model, w, resolve, device)?,
        None => MagVlaq::new(&cfg.model, resolve, device)?,
    })
}

struct Loop<'a> {
    cfg: &'a RunConfig,
    data: TrainData,
    plan: MiningPlan,
    plain: Device,
    caches: BranchCaches,
    hooks: &'a Hooks<'a>,
}

impl Loop<'_> {
    fn embed_opts(&self) -> EmbedOptions {
        EmbedOptions {
            batch: self.cfg.train.eval_batch,
            drop: self.cfg.train.sensors.dropped(),
            ..EmbedOptions::default()
        }
    }

    /// Mines the triplets of one chunk of kept queries with the current model.
    fn mine(&mut self, model: &MagVlaq, chunk: &[usize], epoch: usize, chunk_no: usize) -> Result<Vec<Triplet>> {
        let t = &self.cfg.train;
        let view = &self.data.train;
        let mut rng = Rng::derive(t.seed, &[STREAM_NEGATIVES, epoch as u64, chunk_no as u64]);
        let mut sampled = rng.sample(view.tiles.len(), t.neg_samples);
        sampled.sort_unstable();
        let (triplets, skipped) = if t.negative_mining == NegativeMining::Random {
            random_triplets(&self.plan, chunk, &sampled, t.negs_per_query, &mut rng)?
        } else {
            self.mine_by_descriptor(model, chunk, &sampled)?
        };
        if !skipped.is_empty() {
            (self.hooks.event)(&Event::Note(format!(
                "{} queries had no negative among the sampled tiles and were skipped",
                skipped.len()
            )));
        }
        Ok(triplets)
    }

    /// The triplets of `chunk` picked by the descriptors of the current model.
    fn mine_by_descriptor(
        &mut self,
        model: &MagVlaq,
        chunk: &[usize],
        sampled: &[usize],
    ) -> Result<(Vec<Triplet>, Vec<usize>)> {
        let t = &self.cfg.train;
        let view = &self.data.train;
        let tile_rows = tiles_to_embed(&self.plan, chunk, sampled);
        let query_rows: Vec<usize> = chunk.iter().map(|&k| self.plan.queries[k]).collect();
        let valid = model.valid();
        let total = tile_rows.len() + query_rows.len();
        let ev = self.hooks.event;
        let opts = self.embed_opts();
        let mut caches = if t.prefix_cache { Some(&mut self.caches) } else { None };
        let tiles = embed_rows(
            &valid,
            &self.cfg.model,
            view,
            Side::Aerial,
            &tile_rows,
            &opts,
            caches.as_deref_mut(),
            &self.plain,
            &|d, _| ev(&Event::Phase { name: "mining".into(), done: d, total }),
        )?;
        let queries = embed_rows(
            &valid,
            &self.cfg.model,
            view,
            Side::Ground,
            &query_rows,
            &opts,
            caches,
            &self.plain,
            &|d, _| ev(&Event::Phase { name: "mining".into(), done: tile_rows.len() + d, total }),
        )?;
        select_triplets(
            &self.plan,
            chunk,
            Rows { data: &queries.data, dim: queries.dim },
            &tile_rows,
            Rows { data: &tiles.data, dim: tiles.dim },
            sampled,
            t.negs_per_query,
            t.negative_mining,
        )
    }

    fn validate(&mut self, model: &MagVlaq) -> Result<Option<Evaluation>> {
        let Some(val) = self.data.val.as_ref() else { return Ok(None) };
        let t = &self.cfg.train;
        let setting = EvalSetting { split: Split::Val, maps: val.maps, drop: t.sensors.dropped() };
        let ev = self.hooks.event;
        let caches = if t.prefix_cache { Some(&mut self.caches) } else { None };
        let e = evaluate_run(&model.valid(), self.cfg, val, setting, caches, &self.plain, &|d, n| {
            ev(&Event::Phase { name: "validation".into(), done: d, total: n })
        })?;
        Ok(Some(e))
    }
}

/// Trains (or resumes) the run in `run`. A new run needs `setup`; a resumed one reads
/// its own. `resolve` finds pretrained weights by name. `caches` from an earlier run
/// (see [`TrainOutcome::caches`]) save recomputing the frozen encoder parts.
pub fn train(
    run: &RunDir,
    setup: Option<(RunConfig, DataSpec)>,
    resume: bool,
    resolve: Option<WeightsResolver<'_>>,
    caches: Option<BranchCaches>,
    hooks: &Hooks<'_>,
) -> Result<TrainOutcome> {
    let (cfg, spec) = match (resume, setup) {
        (true, _) => run.load_setup()?,
        (false, Some((cfg, spec))) => {
            run.create(&cfg, &spec)?;
            (cfg, spec)
        }
        (false, None) => return Err(TrainError::Invalid("a new run needs a config and a dataset".into())),
    };
    let plain = Device::flex();
    let device = plain.clone().autodiff();
    let state = if resume { run.load_state()? } else { None };
    let data = TrainData::open(&spec)?;
    cfg.model.check_cameras(data.train.kind)?;
    let t = &cfg.train;
    let radii =
        MiningRadii::new(t.positive_radius, t.negative_radius).map_err(|e| TrainError::Config(e.to_string()))?;
    let view = &data.train;
    let q_utm: Vec<[f64; 2]> = view.queries.iter().map(|q| q.utm).collect();
    let q_zones: Vec<_> = view.queries.iter().map(|q| q.zone).collect();
    let t_utm: Vec<[f64; 2]> = view.tiles.iter().map(|q| q.utm).collect();
    let t_zones: Vec<_> = view.tiles.iter().map(|q| q.zone).collect();
    let plan = MiningPlan::new(&q_utm, Some(&q_zones), &t_utm, Some(&t_zones), radii)?;
    if plan.queries.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{}: no training query has a tile within {} m",
            spec.root.display(),
            t.positive_radius
        )));
    }
    (hooks.event)(&Event::Note(format!(
        "{} training queries ({} dropped: no tile within {} m), {} tiles; validation: {}",
        plan.queries.len(),
        plan.dropped.len(),
        t.positive_radius,
        view.tiles.len(),
        data.val.as_ref().map_or("none".to_string(), |v| format!(
            "{} queries, {} tiles",
            v.queries.len(),
            v.tiles.len()
        ))
    )));

    let mut caches = BranchCaches::reuse_or_new(caches, &cfg.model);
    // Model, optimiser, state: fresh or from the last finished epoch.
    let mut ema = None;
    // The pretrained tensors checkpoints leave out (and the files' digests): found once
    // on the fresh model, then carried by every checkpoint of the run.
    let pretrained: Vec<PretrainedPart>;
    let (mut model, mut adam, mut state) = match state {
        Some(s) if s.epochs_done > 0 => {
            let dir = run.epoch_dir(s.epochs_done - 1);
            let model = build_model(&cfg, resolve, Some(&dir.join(MODEL_FILE)), &device)?;
            pretrained = checkpoint::read_meta(&dir.join(MODEL_FILE))?.pretrained;
            let adam = GroupedAdam::load(&dir.join(OPTIM_FILE), &param_groups(&cfg))?;
            if t.ema_decay > 0.0 {
                ema = Some(WeightEma::load(&dir.join(EMA_FILE), t.ema_decay)?);
            }
            run.truncate_metrics(s.epochs_done)?;
            (hooks.event)(&Event::Note(format!("resuming after epoch {} ({} steps)", s.epochs_done, s.steps_done)));
            (model, adam, s)
        }
        _ => {
            run.truncate_metrics(0)?;
            // The probe first: build_model seeds the device afresh, so the model's draws
            // are the same with compact checkpoints on or off.
            let probe = match resolve {
                Some(r) if cfg.train.compact_checkpoints => {
                    let _guard = BUILD_LOCK.lock().unwrap_or_else(|p| p.into_inner());
                    MagVlaq::pretrained_probe(&cfg.model, r, &device)?.map(|p| (p, r))
                }
                _ => None,
            };
            let model = build_model(&cfg, resolve, None, &device)?;
            pretrained = match probe {
                Some((probe, r)) => model.pretrained_parts(&probe, &cfg.model, r)?,
                None => Vec::new(),
            };
            // Statistics first: the k-means queries cluster the standardised tokens. Both
            // read the frozen encoders' outputs from the caches.
            let model = crate::input_stats::init_input_stats(model, &cfg, &data.train, Some(&mut caches), &device)?;
            let model = crate::query_init::init_queries(model, &cfg, &data.train, Some(&mut caches), &device)?;
            let adam = GroupedAdam::new(param_groups(&cfg), Default::default())?;
            let state = RunState {
                epochs_done: 0,
                steps_done: 0,
                best_score: None,
                best_epoch: None,
                epochs_since_best: 0,
                plateau: t.plateau.scheduler()?,
                history: Vec::new(),
                finished: false,
                stop_reason: None,
            };
            if t.ema_decay > 0.0 {
                ema = Some(WeightEma::new(t.ema_decay)?);
            }
            (model, adam, state)
        }
    };
    let mut metrics = MetricsLog::open(run.path(METRICS_FILE))?;
    let mut lp = Loop { cfg: &cfg, data, plan, plain, caches, hooks };
    let ctx_view = lp.data.train.clone();
    let ctx = StepContext {
        cfg: &cfg,
        view: &ctx_view,
        device: &device,
        ground_pre: cfg.model.image.preprocess(),
        aerial_pre: cfg.model.aerial.preprocess(),
        lidar: cfg.model.lidar.input_config(UtoniaInputConfig::default()),
    };

    while !state.finished && state.epochs_done < t.epochs {
        let epoch = state.epochs_done;
        let started = Instant::now();
        let mut order: Vec<usize> = (0..lp.plan.queries.len()).collect();
        Rng::derive(t.seed, &[STREAM_ORDER, epoch as u64]).shuffle(&mut order);
        order.truncate(t.queries_per_epoch);
        // One optimiser step per `batch * accumulate` queries (micro-batches of `batch`).
        let per_step = t.batch * t.accumulate;
        let steps_in_epoch: usize = order.chunks(t.cache_refresh).map(|c| c.len().div_ceil(per_step)).sum();
        let mut step_in_epoch = 0;
        let mut loss_sum = 0.0;
        let mut steps = 0usize;
        let (mut mining_s, mut steps_s) = (0.0, 0.0);
        for (chunk_no, chunk) in order.chunks(t.cache_refresh).enumerate() {
            let t_mine = Instant::now();
            let triplets = lp.mine(&model, chunk, epoch, chunk_no)?;
            mining_s += t_mine.elapsed().as_secs_f64();
            for batch in triplets.chunks(per_step) {
                if (hooks.interrupt)(epoch, step_in_epoch) {
                    return Ok(TrainOutcome { state, test: None, interrupted: true, caches: lp.caches });
                }
                let t0 = Instant::now();
                let busy = magvlaq_model::memory::CoresBusy::start();
                let (m, terms) = train_step(&ctx, model, &mut adam, &mut lp.caches, batch, epoch, state.steps_done)?;
                model = m;
                if let Some(e) = ema.as_mut() {
                    e.update(&model, |path| adam.param_step(path).is_some())?;
                }
                state.steps_done += 1;
                let dt = t0.elapsed().as_secs_f64();
                let cores_busy = Some(busy.cores()).filter(|c| c.is_finite());
                steps_s += dt;
                let sps = batch.len() as f64 / dt.max(1e-9);
                loss_sum += terms.loss;
                steps += 1;
                metrics.write(&MetricsLine::Step(StepLine {
                    epoch,
                    step: state.steps_done,
                    loss: terms.loss,
                    terms: terms.terms,
                    lr: lr_map(&adam),
                    samples_per_s: Some(sps),
                    cores_busy,
                    grad_norm: terms.grad_norm,
                    dropped: terms.dropped,
                }))?;
                (hooks.event)(&Event::Step {
                    epoch,
                    step_in_epoch,
                    steps_in_epoch,
                    loss: terms.loss,
                    samples_per_s: sps,
                    cores_busy: cores_busy.unwrap_or(f64::NAN),
                });
                step_in_epoch += 1;
            }
        }
        let train_loss = if steps > 0 { loss_sum / steps as f64 } else { f64::NAN };
        // Validation, selection, plateau, early stopping.
        // The weights validated, kept as the best and tested: the average when there is one.
        let eval_model = match &ema {
            Some(e) => e.apply(model.clone())?,
            None => model.clone(),
        };
        let t_val = Instant::now();
        let val = lp.validate(&eval_model)?;
        let val_s = t_val.elapsed().as_secs_f64();
        let score = val.as_ref().map(|e| selection_score(&e.report));
        let improved = match (score, state.best_score) {
            (Some(s), Some(b)) => s > b,
            (Some(_), None) => true,
            (None, _) => true, // no validation split: the last epoch is the best
        };
        if improved {
            state.best_score = score;
            state.best_epoch = Some(epoch);
            state.epochs_since_best = 0;
        } else {
            state.epochs_since_best += 1;
        }
        let record = EpochRecord {
            epoch,
            train_loss,
            val: val.as_ref().map(|e| e.report.recall_at.iter().map(|(k, v)| (k.to_string(), v)).collect()),
            score,
            val_diagnostics: val.as_ref().map(|e| e.diagnostics.clone()),
        };
        if let Some(m) = t.plateau.metric(&state.history, &record) {
            if state.plateau.step_adam(m, &mut adam)? {
                (hooks.event)(&Event::Note(format!("validation plateau: learning rates x{}", t.plateau.factor)));
            }
        }
        metrics.write(&MetricsLine::Epoch(EpochLine {
            epoch,
            train_loss,
            val: record.val.clone(),
            score,
            val_diagnostics: record.val_diagnostics.clone(),
            lr: lr_map(&adam),
            seconds: Some(started.elapsed().as_secs_f64()),
            mining_s: Some(mining_s),
            steps_s: Some(steps_s),
            validation_s: Some(val_s),
        }))?;
        state.history.push(record.clone());
        state.epochs_done = epoch + 1;
        if t.early_stop > 0 && state.epochs_since_best >= t.early_stop {
            state.finished = true;
            state.stop_reason = Some(format!("early stop: {} epochs without a better validation score", t.early_stop));
        } else if state.epochs_done >= t.epochs {
            state.finished = true;
            state.stop_reason = Some(format!("{} epochs", t.epochs));
        }
        // Checkpoint: files of this epoch first, the state naming them last.
        let dir = run.epoch_dir(epoch);
        std::fs::create_dir_all(&dir).map_err(|e| FileError::io(&dir, e))?;
        checkpoint::save_trained(&model, &cfg.model, &dir.join(MODEL_FILE), &pretrained)?;
        adam.save(&dir.join(OPTIM_FILE))?;
        if let Some(e) = &ema {
            e.save(&dir.join(EMA_FILE))?;
        }
        if improved {
            // Staged and swapped in: a crash at any moment leaves one complete best pair.
            run.publish_best(|best| {
                if ema.is_some() {
                    // The average is not the epoch's weights: its own file.
                    checkpoint::save_trained(&eval_model, &cfg.model, best, &pretrained)?;
                } else {
                    // The epoch's weights: the checkpoint just written, shared on disk.
                    checkpoint::share(&dir.join(MODEL_FILE), best)?;
                }
                Ok(())
            })?;
        }
        run.save_state(&state)?;
        run.prune_checkpoints(epoch)?;
        (hooks.event)(&Event::Epoch(record));
    }
    if !state.finished {
        state.finished = true;
        state.stop_reason.get_or_insert_with(|| format!("{} epochs", t.epochs));
        run.save_state(&state)?;
    }

    // The test split, once, with the best model.
    let best = build_model(&cfg, resolve, Some(&run.best_model()), &lp.plain)?;
    let test_view = spec.open(Split::Test)?;
    let setting = EvalSetting { split: Split::Test, maps: spec.maps, drop: t.sensors.dropped() };
    let ev = hooks.event;
    let caches = if t.prefix_cache { Some(&mut lp.caches) } else { None };
    let test = evaluate_run(&best, &cfg, &test_view, setting, caches, &lp.plain, &|d, n| {
        ev(&Event::Phase { name: "test".into(), done: d, total: n })
    })?;
    crate::report::write_results(&run.root, &[&test], state.best_epoch)?;
    Ok(TrainOutcome { state, test: Some(test), interrupted: false, caches: lp.caches })
}
