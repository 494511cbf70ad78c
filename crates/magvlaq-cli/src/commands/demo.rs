//! `magvlaq demo`: the README's first command. Generates the synthetic world, gets
//! DINOv2-S, trains the demo preset and its ablations (two runs at a time, sharing the
//! frozen-encoder caches), evaluates both sensor failures, and prints one Recall@K table
//! beside chance, the untrained model and the hand-made baseline, with the distinct top-1
//! tiles of each row (mean and spread over the seeds).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use magvlaq_data::{MapSelection, Split, SplitConfig};
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::embed::SensorDrop;
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::eval::{evaluate, EvalSetting};
use magvlaq_train::presets::{DEMO_TOML, TINY_TOML};
use magvlaq_train::trainer::build_model;
use magvlaq_train::{DataSpec, RunConfig, RunDir};
use serde::Serialize;

use super::demo_ablations::{ablations, full_ablations, DEFAULT_ABLATION};
use super::demo_job::{job, JobContext, JobOut, DEMO_CSLS_K};
use super::demo_reuse::build_identity;
use super::demo_table::{chance_row, table, Row, Scored, TABLE_KS};
use super::demo_unseen::{prepare_unseen, unseen_rows, UNSEEN_WORLD_SEED};
use super::embed::resolve_weights;
use crate::ui::{duration, Ui};

/// The seed of the synthetic world.
const WORLD_SEED: u64 = 0;
/// Seeds per ablation by default (`--seeds 3` gives the spreads); with `--full`, 3.
const DEFAULT_SEEDS: u64 = 1;
const FULL_SEEDS: u64 = 3;
/// Training keeps every frame of the demo world (its frames are 4.5 m apart).
const DEMO_TRAIN_DOWNSAMPLE: usize = 1;

/// Options of the demo.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// small (the demo world and DINOv2-S; about 20 minutes on 2 cores, see the README's
    /// `magvlaq demo`) or tiny (about a minute: the tiny world and a tiny random model,
    /// for CI).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Output folder: the world, one run per ablation and seed, demo.md and demo.json.
    #[arg(long, default_value = "magvlaq-demo")]
    pub out: PathBuf,
    /// Seeds per ablation (the table gives mean and spread over them); default 1, with
    /// --full 3.
    #[arg(long)]
    pub seeds: Option<u64>,
    /// Also train the rest of the paper's ablation table: BoQ, and the last-2, LoRA,
    /// MultiConv- and MLP-adapter adaptations of DINOv2 (hours on 2 cores).
    #[arg(long)]
    pub full: bool,
    /// Trainings run at the same time (they share the caches).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Keep the frozen encoders' outputs under this directory (about 3 GB for the small
    /// demo), so a rerun skips the ~7-minute cold pass. Off by default.
    #[arg(long)]
    pub feature_cache: Option<PathBuf>,
    /// Train every run again, even those that a previous demo in --out finished with the
    /// same build, config and data (by default these are reused, so an interrupted demo
    /// resumes).
    #[arg(long)]
    pub retrain: bool,
    /// Read and write the finished runs' records (config, data, scores, the build that
    /// trained them) in this folder, `<run>.json` each: a run with a record of the same
    /// config and data is taken from it, whatever build or machine wrote it, so a table
    /// too long for one sitting (`--full`) is gathered over several. ODE-C VLAQ always
    /// trains (the unseen world and the pictures need its checkpoint) and must reproduce
    /// its record to the last digit, else the demo stops: the records came from a build
    /// that trains differently.
    #[arg(long)]
    pub records: Option<PathBuf>,
    /// Print nothing but the final table (and errors).
    #[arg(long)]
    pub quiet: bool,
    /// Print demo.json (rows and phase times) instead of the Markdown table.
    #[arg(long)]
    pub json: bool,
}

/// What a demo preset sets: the world, the model preset and its overrides, the split.
pub(super) struct DemoPreset {
    pub(super) world: Preset,
    pub(super) text: &'static str,
    pub(super) origin: &'static str,
    pub(super) overrides: Vec<String>,
    pub(super) split: SplitConfig,
}

/// The preset text and its overrides for the world size.
pub(super) fn preset(name: &str) -> Result<DemoPreset> {
    match name {
        // The demo world's frames are 4.5 m apart: every frame is a training query (the
        // reference keeps every 4th frame of a drive sampled about every metre).
        "small" => Ok(DemoPreset {
            world: Preset::Demo,
            text: DEMO_TOML,
            origin: "configs/demo.toml",
            overrides: Vec::new(),
            split: SplitConfig { train_downsample: DEMO_TRAIN_DOWNSAMPLE, ..SplitConfig::default() },
        }),
        "tiny" => Ok(DemoPreset {
            world: Preset::Tiny,
            text: TINY_TOML,
            origin: "configs/tiny.toml",
            overrides: [
                "train.epochs=2",
                "train.batch=2",
                "train.negs_per_query=3",
                "train.neg_samples=12",
                "train.lr.head=2e-3",
                "train.early_stop=0",
                "train.augment.yaw=false",
                "train.augment.max_tilt=0.0",
                "train.augment.scale_jitter=0.0",
                "train.augment.drop_rgb=0.0",
                "train.augment.drop_normals=0.0",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            split: SplitConfig::default(),
        }),
        other => anyhow::bail!("--preset {other:?}: small or tiny"),
    }
}

/// Generates the world of `cfg` unless a complete one is there (a folder holding another
/// seed's or size's world is refused: its numbers would be silently different).
pub(super) fn world(ui: &Ui, cfg: &SynthConfig, dir: &Path) -> Result<()> {
    let stamp = dir.join("synth.json");
    if stamp.is_file() {
        let text = std::fs::read_to_string(&stamp).with_context(|| format!("reading {}", stamp.display()))?;
        let found: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", stamp.display()))?;
        let (seed, sequences) = (found["config"]["seed"].as_u64(), found["config"]["sequences"].as_u64());
        if seed != Some(cfg.seed) || sequences != Some(cfg.sequences as u64) {
            anyhow::bail!(
                "{} holds a world of seed {seed:?} with {sequences:?} sequences, not seed {} with {}: remove the folder",
                dir.display(),
                cfg.seed,
                cfg.sequences
            );
        }
        ui.say(&format!("world of seed {}: reusing {}", cfg.seed, dir.display()));
        return Ok(());
    }
    let phase = ui.phase(&format!("world of seed {}", cfg.seed), 0);
    let summary = generate(cfg, dir, &|p| {
        phase.note(&format!("{:?} of sequence {}", p.stage, p.sequence + 1).to_lowercase());
        phase.set(p.done as u64, p.total as u64);
    })
    .context("generating the world")?;
    phase.finish(&format!("{} sequences -> {}", summary.sequences.len(), dir.display()));
    Ok(())
}

/// Fills the shared frozen-encoder caches with every query and tile of the training and
/// validation splits, once, before the trainings start. Without it the parallel trainings
/// compute the same cold features at the same time (they mine the same queries in the
/// same order), and the cold pass dominated the demo's time.
fn warm_caches(
    model: &magvlaq_model::magvlaq::MagVlaq,
    cfg: &RunConfig,
    spec: &DataSpec,
    caches: &mut BranchCaches,
    device: &Device,
    phase: &crate::ui::Phase<'_>,
) -> Result<()> {
    let data = magvlaq_train::TrainData::open(spec).context("opening the training and validation splits")?;
    warm_views(model, cfg, std::iter::once(&data.train).chain(data.val.as_ref()), caches, device, phase)
}

/// Fills the caches with the frozen features of every query and tile of `views` (the
/// satellite tiles), running `model` over them.
pub(super) fn warm_views<'v>(
    model: &magvlaq_model::magvlaq::MagVlaq,
    cfg: &RunConfig,
    views: impl Iterator<Item = &'v magvlaq_data::SplitView>,
    caches: &mut BranchCaches,
    device: &Device,
    phase: &crate::ui::Phase<'_>,
) -> Result<()> {
    let t = &cfg.train;
    for view in views {
        phase.note(&format!("frozen features of the {} split", view.split));
        let setting = EvalSetting { split: view.split, maps: MapSelection::Satellite, drop: None };
        evaluate(
            model,
            &cfg.model,
            view,
            setting,
            &t.recall_at,
            t.negative_radius,
            t.eval_batch,
            Some(caches),
            device,
            &|d, n| phase.set(d as u64, n as u64),
        )?;
    }
    Ok(())
}

#[derive(Serialize)]
struct DemoJson<'a> {
    preset: &'a str,
    seeds: u64,
    seconds: f64,
    rows: &'a [Row],
    /// (phase, seconds) in order.
    phases: &'a [(String, f64)],
}

/// The phase times as a Markdown table.
fn phase_table(phases: &[(String, f64)], total: f64) -> String {
    let mut md = String::from("| phase | time |\n|---|---:|\n");
    for (name, s) in phases {
        md.push_str(&format!("| {name} | {} |\n", duration(*s)));
    }
    md.push_str(&format!("| **total** | **{}** |\n", duration(total)));
    md
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let started = Instant::now();
    let ui = Ui::detect(args.quiet);
    let mut phases: Vec<(String, f64)> = Vec::new();
    let plan = preset(&args.preset)?;
    let (size, text, origin, base_overrides) = (plan.world, plan.text, plan.origin, plan.overrides.clone());
    let seeds = args.seeds.unwrap_or(if args.full { FULL_SEEDS } else { DEFAULT_SEEDS });
    if seeds == 0 || args.jobs == 0 {
        anyhow::bail!("--seeds and --jobs must be >= 1");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let world_dir = args.out.join(format!("world-{}", args.preset));
    let t = Instant::now();
    world(&ui, &SynthConfig::preset(size, WORLD_SEED), &world_dir)?;
    phases.push(("synthetic world".into(), t.elapsed().as_secs_f64()));
    let base_cfg = RunConfig::from_toml(text, origin, &base_overrides)?;
    let named = [&base_cfg.model.image.weights, &base_cfg.model.aerial.weights, &base_cfg.model.lidar.weights];
    let phase = ui.phase("pretrained weights", 0);
    let mut got = Vec::new();
    for name in named.into_iter().flatten() {
        if !got.contains(name) {
            let path = resolve_weights(name).with_context(|| format!("getting the {name} weights"))?;
            ui.say(&format!("weights {name}: {}", path.display()));
            got.push(name.clone());
        }
    }
    let summary = if got.is_empty() { "none named (random weights)".to_string() } else { got.join(", ") };
    phases.push(("pretrained weights".into(), phase.finish(&summary)));
    let runs = args.out.join("runs");
    std::fs::create_dir_all(&runs).with_context(|| format!("creating {}", runs.display()))?;

    // Chance and the untrained model (this also fills the caches with the test split).
    let spec = DataSpec {
        split: plan.split,
        ..DataSpec::new(magvlaq_data::DatasetKind::Kitti360Ag, world_dir.clone(), MapSelection::Satellite)
    };
    let test_view = spec.open(Split::Test)?;
    let ks = &base_cfg.train.recall_at;
    let radius = base_cfg.train.negative_radius;
    let chance = chance_row("chance (random ranking)", &test_view, radius)?;
    let device = Device::flex();
    let mut caches = super::feature_caches(&base_cfg.model, args.feature_cache.as_deref())?;
    let mut untrained = Row::new("untrained head (pretrained encoders)");
    let phase = ui.phase("untrained model and the frozen features of every split", 0);
    let mut untrained_cfg = None;
    for seed in 0..seeds {
        let cfg = RunConfig::from_toml(
            text,
            origin,
            &[base_overrides.clone(), vec![format!("train.seed={seed}"), format!("head.seed={seed}")]].concat(),
        )?;
        let model = build_model(&cfg, Some(&resolve_weights), None, &device)?;
        let setting = EvalSetting { split: Split::Test, maps: MapSelection::Satellite, drop: None };
        phase.note(&format!("untrained seed {seed} on the test split"));
        let e = evaluate(
            &model,
            &cfg.model,
            &test_view,
            setting,
            ks,
            radius,
            cfg.train.eval_batch,
            Some(&mut caches),
            &device,
            &|d, n| phase.set(d as u64, n as u64),
        )?;
        untrained.add(&Scored::of(e), None);
        if seed == 0 {
            warm_caches(&model, &cfg, &spec, &mut caches, &device, &phase)?;
            untrained_cfg = Some(cfg);
        }
    }
    phases.push(("untrained model, frozen features".into(), phase.finish(&format!("{seeds} seed(s)"))));
    let untrained_cfg = untrained_cfg.context("no untrained model (no seed)")?;
    // The hand-made bird's-eye-view baseline (no learning; given the heading).
    let phase = ui.phase("hand-made BEV baseline", 0);
    let mut handmade = Row::new("hand-made LiDAR BEV vs road-map outlines (no learning, heading given)");
    let report = super::demo_baseline::bev_baseline(&world_dir, plan.split, &TABLE_KS, radius)
        .context("the hand-made baseline")?;
    let summary = format!("test R@1 {:.1}", report.recall_at.get("1").unwrap_or(f64::NAN));
    handmade.add(&Scored { report, distinct_top1: None }, None);
    phases.push(("hand-made baseline".into(), phase.finish(&summary)));

    // The trainings, `jobs` at a time.
    let mut abl = ablations();
    if args.full {
        abl.extend(full_ablations());
    }
    // Seed-major: every row's first seed before any row's second, so an interrupted demo
    // (resumed by the next one, see `demo_reuse`) already has a full one-seed table.
    let jobs: Vec<(usize, u64)> = (0..seeds).flat_map(|s| (0..abl.len()).map(move |a| (a, s))).collect();
    let all =
        ui.phase(&format!("{} trainings, {} at a time", jobs.len(), args.jobs.min(jobs.len())), jobs.len() as u64);
    let ctx = JobContext {
        base: &plan,
        world: &world_dir,
        runs: &runs,
        reuse: !args.retrain,
        build: build_identity(),
        records: args.records.as_deref(),
    };
    let next = AtomicUsize::new(0);
    let finished = AtomicUsize::new(0);
    let results: Mutex<Vec<JobOut>> = Mutex::new(Vec::new());
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..args.jobs.min(jobs.len()) {
            let mut caches = caches.clone();
            let (next, finished, results, first_error, jobs, abl) =
                (&next, &finished, &results, &first_error, &jobs, &abl);
            let (ctx, ui, all) = (&ctx, &ui, &all);
            let (spec, untrained_cfg) = (&spec, &untrained_cfg);
            s.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i > jobs.len() || first_error.lock().map(|e| e.is_some()).unwrap_or(true) {
                    return;
                }
                // The first worker to find the queue empty makes the unseen world.
                if i == jobs.len() {
                    if let Err(e) = prepare_unseen(args, spec, untrained_cfg, &mut caches, ui) {
                        if let Ok(mut slot) = first_error.lock() {
                            slot.get_or_insert(e.context("preparing the unseen world"));
                        }
                    }
                    return;
                }
                let (a, seed) = jobs[i];
                match job(ctx, &abl[a], seed, caches.clone(), ui) {
                    Ok((mut out, c)) => {
                        caches = c;
                        out.ablation = a;
                        let n = finished.fetch_add(1, Ordering::SeqCst) + 1;
                        all.note(&format!("last: {} seed {seed}", abl[a].key));
                        all.set(n as u64, jobs.len() as u64);
                        if let Ok(mut r) = results.lock() {
                            r.push(out);
                        }
                    }
                    Err(e) => {
                        if let Ok(mut slot) = first_error.lock() {
                            slot.get_or_insert(e);
                        }
                        return;
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut results = results.into_inner().map_err(|_| anyhow::anyhow!("a training thread panicked"))?;
    results.sort_by_key(|r| (r.ablation, r.seed));
    phases.push((
        format!("{} trainings and their evaluations (and the unseen world made beside the last)", results.len()),
        all.finish("done"),
    ));

    // The table.
    let mut rows = vec![chance, untrained, handmade];
    // Each ablation's row in order; the default model's sensor failures right after it.
    for (a, ab) in abl.iter().enumerate() {
        let mut row = Row::new(ab.label);
        let mut failure_rows =
            [Row::new(&format!("{}, camera fails", ab.label)), Row::new(&format!("{}, LiDAR fails", ab.label))];
        let mut csls_row = Row::new(&format!(
            "{}, CSLS hubness correction (k = {DEMO_CSLS_K}, validation queries; not the paper's ranking)",
            ab.label
        ));
        for r in results.iter().filter(|r| r.ablation == a) {
            row.add(&r.test, Some(&r.run));
            for (drop, rep) in &r.failures {
                let slot = if *drop == SensorDrop::Camera { 0 } else { 1 };
                failure_rows[slot].add(rep, Some(&r.run));
            }
            if let Some(c) = &r.csls {
                csls_row.add(c, Some(&r.run));
            }
        }
        rows.push(row);
        if ab.sensor_failures {
            rows.extend(failure_rows);
            rows.push(csls_row);
        }
    }
    let t = Instant::now();
    let (unseen, unseen_queries, unseen_tiles) = unseen_rows(args, &spec, &results, &abl, &mut caches, radius, &ui)?;
    rows.extend(unseen);
    phases.push((format!("unseen world (seed {UNSEEN_WORLD_SEED}): its evaluation"), t.elapsed().as_secs_f64()));

    // Pictures of the default run with seed 0.
    if let Some(r) = results.iter().find(|r| abl[r.ablation].key == DEFAULT_ABLATION && r.seed == 0) {
        let phase = ui.phase("plots, retrieval strips and attention heatmaps", 0);
        let run = RunDir::new(&r.run);
        super::train::plot_run(&run)?;
        let setting = EvalSetting { split: Split::Test, maps: MapSelection::Satellite, drop: None };
        let out = r.run.join("eval").join(setting.slug());
        // Inside this phase: its own progress is not shown.
        super::eval::eval_run(&run, setting, None, &out, None, &Ui::detect(true))?;
        let where_ = format!("{} and {}", run.root.join("plots").display(), out.display());
        phases.push(("pictures".into(), phase.finish(&where_)));
    }
    let seconds = started.elapsed().as_secs_f64();
    let world_name = format!("{size:?}").to_lowercase();
    let mut builds: Vec<&str> = results.iter().filter_map(|r| r.from_record.as_deref()).collect();
    let n_recorded = builds.len();
    builds.sort_unstable();
    builds.dedup();
    let provenance = match &args.records {
        Some(dir) if n_recorded > 0 => format!(
            " {n_recorded} of the runs are records in {} (trained by {}); the default model trained here, and \
             reproduced to the last digit every record it had (the demo stops otherwise).",
            dir.display(),
            builds.join("; ")
        ),
        _ => String::new(),
    };
    let md = format!(
        "{}\nSynthetic `{}` world of seed {WORLD_SEED} ({} test queries, {} test tiles, positives within {radius} m); \
         unseen world: seed {UNSEEN_WORLD_SEED}, {unseen_queries} test queries, {unseen_tiles} test tiles; {} runs in \
         {}.{provenance}\n\n{}",
        table(&rows, seeds, test_view.tiles.len()),
        world_name,
        test_view.queries.len(),
        test_view.tiles.len(),
        results.len(),
        duration(seconds),
        phase_table(&phases, seconds)
    );
    magvlaq_data::atomic::write_atomic(&args.out.join("demo.md"), md.as_bytes())?;
    let json =
        serde_json::to_vec_pretty(&DemoJson { preset: &args.preset, seeds, seconds, rows: &rows, phases: &phases })?;
    magvlaq_data::atomic::write_atomic(&args.out.join("demo.json"), &json)?;
    if args.json {
        println!("{}", String::from_utf8_lossy(&json));
    } else {
        println!("{md}");
    }
    ui.say(&format!("-> {} and {}", args.out.join("demo.md").display(), args.out.join("demo.json").display()));
    Ok(())
}
