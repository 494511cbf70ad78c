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
use indicatif::{ProgressBar, ProgressStyle};
use magvlaq_data::{MapSelection, Split, SplitConfig};
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::embed::Drop;
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::eval::{chance_recall, evaluate, evaluate_run, EvalSetting};
use magvlaq_train::trainer::build_model;
use magvlaq_train::{DataSpec, Hooks, RunConfig, RunDir};
use serde::Serialize;

use super::embed::resolve_weights;

const DEMO_TOML: &str = include_str!("../../../../configs/demo.toml");
const TINY_TOML: &str = include_str!("../../../../configs/tiny.toml");
/// The K reported in the table.
const TABLE_KS: [usize; 3] = [1, 5, 10];
/// The seed of the synthetic world.
const WORLD_SEED: u64 = 0;
/// Seeds per ablation by default (`--seeds 3` gives the spreads; each seed adds about
/// 15 minutes on 2 cores: 4 runs in 884 s on 2026-12-17).
const DEFAULT_SEEDS: u64 = 1;
/// Training keeps every frame of the demo world (its frames are 4.5 m apart).
const DEMO_TRAIN_DOWNSAMPLE: usize = 1;

/// Options of the demo.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// small (the demo world and DINOv2-S, about 16 minutes on 2 cores) or tiny (about a
    /// minute: the tiny world and a tiny random model, for CI).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Output folder: the world, one run per ablation and seed, demo.md and demo.json.
    #[arg(long, default_value = "magvlaq-demo")]
    pub out: PathBuf,
    /// Seeds per ablation (the table gives mean and spread over them); default 1.
    #[arg(long)]
    pub seeds: Option<u64>,
    /// Trainings run at the same time (they share the caches).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
}

/// One trained configuration of the table.
struct Ablation {
    key: &'static str,
    label: &'static str,
    overrides: Vec<String>,
    maps: MapSelection,
    /// Also evaluate with the camera and with the LiDAR dropped.
    sensor_failures: bool,
}

/// The trained rows. BoQ is not among them: its self-attention over every LiDAR token
/// needed more than 20 GB at batch 4 with about 7k tokens per synthetic scan (Utonia's
/// 5 cm grid; not re-measured at the demo's 0.5 m voxels, about 1.2k tokens);
/// `--set head.aggregator="boq"` still trains it. The last-2 adaptation and road-map
/// ablations train with `magvlaq train` (see the README).
fn ablations() -> Vec<Ablation> {
    let a = |key, label, o: &[&str], maps, sensor_failures| Ablation {
        key,
        label,
        overrides: o.iter().map(|s| s.to_string()).collect(),
        maps,
        sensor_failures,
    };
    vec![
        a("gem", "pooling (GeM)", &["head.aggregator=\"gem\""], MapSelection::Satellite, false),
        a("vlaq", "static VLAQ", &["head.aggregator=\"vlaq\""], MapSelection::Satellite, false),
        a("odec", "ODE-C VLAQ (default)", &[], MapSelection::Satellite, true),
        // The camera alone: what the image branch learns when the random frozen LiDAR
        // tokens do not share its softmax (see the README's training section).
        a(
            "odec-camera",
            "ODE-C VLAQ, camera only (trained and tested without LiDAR)",
            &["train.sensors=\"camera\""],
            MapSelection::Satellite,
            false,
        ),
    ]
}

/// What a demo preset sets: the world, the model preset and its overrides, the split.
struct DemoPreset {
    world: Preset,
    text: &'static str,
    origin: &'static str,
    overrides: Vec<String>,
    split: SplitConfig,
}

/// The preset text and its overrides for the world size.
fn preset(name: &str) -> Result<DemoPreset> {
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

/// Generates the world unless a complete one is there.
fn world(preset: Preset, dir: &Path) -> Result<()> {
    if dir.join("synth.json").is_file() {
        println!("world: reusing {}", dir.display());
        return Ok(());
    }
    let t = Instant::now();
    let bar = ProgressBar::new_spinner();
    bar.set_message(format!("generating the {preset:?} world in {}", dir.display()));
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let summary = generate(&SynthConfig::preset(preset, WORLD_SEED), dir, &|_| {}).context("generating the world")?;
    bar.finish_and_clear();
    println!("world: {} sequences in {:.0} s -> {}", summary.sequences.len(), t.elapsed().as_secs_f64(), dir.display());
    Ok(())
}

/// Mean and sample standard deviation.
fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// A recall report with the number of distinct top-1 tiles (None where not measured).
struct Scored {
    report: magvlaq_retrieval::RecallReport,
    distinct_top1: Option<usize>,
}

impl Scored {
    fn of(e: magvlaq_train::Evaluation) -> Self {
        Self { distinct_top1: Some(e.diagnostics.collapse.distinct_top1), report: e.report }
    }
}

/// One row of the table: recall per K, one value per seed.
#[derive(Debug, Clone, Serialize)]
struct Row {
    setting: String,
    /// K -> one value per seed.
    recall_at: Vec<(usize, Vec<f64>)>,
    /// Distinct top-1 tiles, one value per seed (empty where not measured).
    distinct_top1: Vec<usize>,
    runs: Vec<String>,
}

impl Row {
    fn new(setting: &str) -> Self {
        Self {
            setting: setting.into(),
            recall_at: TABLE_KS.iter().map(|&k| (k, Vec::new())).collect(),
            distinct_top1: Vec::new(),
            runs: Vec::new(),
        }
    }

    fn add(&mut self, s: &Scored, run: Option<&Path>) {
        for (k, v) in &mut self.recall_at {
            v.push(s.report.recall_at.get(&k.to_string()).unwrap_or(f64::NAN));
        }
        self.distinct_top1.extend(s.distinct_top1);
        if let Some(r) = run {
            self.runs.push(r.display().to_string());
        }
    }

    fn cells(&self) -> Vec<String> {
        let fmt = |v: &[f64]| {
            let (m, s) = mean_std(v);
            if v.len() > 1 {
                format!("{m:.1} ± {s:.1}")
            } else {
                format!("{m:.1}")
            }
        };
        let mut cells: Vec<String> = self.recall_at.iter().map(|(_, v)| fmt(v)).collect();
        let d: Vec<f64> = self.distinct_top1.iter().map(|&x| x as f64).collect();
        cells.push(if d.is_empty() { "-".into() } else { fmt(&d) });
        cells
    }
}

fn table(rows: &[Row], seeds: u64, tiles: usize) -> String {
    let mut out = format!(
        "| setting (test split, {seeds} seeds: mean ± std) | R@1 | R@5 | R@10 | distinct top-1 (of {tiles} tiles) |\n|---|---:|---:|---:|---:|\n"
    );
    for r in rows {
        out.push_str(&format!("| {} | {} |\n", r.setting, r.cells().join(" | ")));
    }
    out
}

struct JobOut {
    ablation: usize,
    seed: u64,
    run: PathBuf,
    test: Scored,
    failures: Vec<(Drop, Scored)>,
    seconds: f64,
}

/// Trains and evaluates one (ablation, seed).
fn job(
    base: &DemoPreset,
    ab: &Ablation,
    seed: u64,
    world: &Path,
    runs: &Path,
    caches: BranchCaches,
) -> Result<(JobOut, BranchCaches)> {
    let t = Instant::now();
    let mut overrides = base.overrides.clone();
    overrides.extend(ab.overrides.iter().cloned());
    overrides.push(format!("train.seed={seed}"));
    overrides.push(format!("head.seed={seed}"));
    let cfg = RunConfig::from_toml(base.text, base.origin, &overrides)?;
    let spec = DataSpec { split: base.split, ..DataSpec::new(magvlaq_data::DatasetKind::Kitti360Ag, world, ab.maps) };
    let dir = runs.join(format!("{}-seed{seed}", ab.key));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    let run = RunDir::new(&dir);
    let out = magvlaq_train::train(
        &run,
        Some((cfg.clone(), spec.clone())),
        false,
        Some(&resolve_weights),
        Some(caches),
        &Hooks::silent(),
    )
    .with_context(|| format!("training {}", dir.display()))?;
    let mut caches = out.caches;
    let test = Scored::of(out.test.context("the run gave no test evaluation")?);
    let mut failures = Vec::new();
    if ab.sensor_failures {
        let device = Device::flex();
        let model = build_model(&cfg, None, Some(&run.best_model()), &device)?;
        let view = spec.open(Split::Test)?;
        for drop in [Drop::Camera, Drop::Lidar] {
            let setting = EvalSetting { split: Split::Test, maps: ab.maps, drop: Some(drop) };
            let e = evaluate_run(&model, &cfg, &view, setting, Some(&mut caches), &device, &|_, _| {})?;
            magvlaq_train::report::write_results(&dir.join("eval").join(setting.slug()), &[&e], out.state.best_epoch)?;
            failures.push((drop, Scored::of(e)));
        }
    }
    Ok((JobOut { ablation: 0, seed, run: dir, test, failures, seconds: t.elapsed().as_secs_f64() }, caches))
}

#[derive(Serialize)]
struct DemoJson<'a> {
    preset: &'a str,
    seeds: u64,
    seconds: f64,
    rows: &'a [Row],
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let started = Instant::now();
    let plan = preset(&args.preset)?;
    let (size, text, origin, base_overrides) = (plan.world, plan.text, plan.origin, plan.overrides.clone());
    let seeds = args.seeds.unwrap_or(DEFAULT_SEEDS);
    if seeds == 0 || args.jobs == 0 {
        anyhow::bail!("--seeds and --jobs must be >= 1");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let world_dir = args.out.join(format!("world-{}", args.preset));
    world(size, &world_dir)?;
    let base_cfg = RunConfig::from_toml(text, origin, &base_overrides)?;
    for name in [&base_cfg.model.image.weights, &base_cfg.model.aerial.weights].into_iter().flatten() {
        resolve_weights(name).with_context(|| format!("getting the {name} weights"))?;
    }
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
    let mut chance = Row::new("chance (random ranking)");
    let c = chance_recall(&test_view, &TABLE_KS, radius)?;
    for (k, v) in &mut chance.recall_at {
        v.push(c.iter().find(|(kk, _)| kk == k).map_or(f64::NAN, |x| x.1));
    }
    let device = Device::flex();
    let mut caches = BranchCaches::in_memory(&base_cfg.model);
    let mut untrained = Row::new("untrained head (pretrained encoders)");
    let bar = ProgressBar::new(seeds);
    bar.set_style(ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} eta {eta}")?.progress_chars("=> "));
    bar.set_message("untrained baseline");
    for seed in 0..seeds {
        let cfg = RunConfig::from_toml(
            text,
            origin,
            &[base_overrides.clone(), vec![format!("train.seed={seed}"), format!("head.seed={seed}")]].concat(),
        )?;
        let model = build_model(&cfg, Some(&resolve_weights), None, &device)?;
        let setting = EvalSetting { split: Split::Test, maps: MapSelection::Satellite, drop: None };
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
            &|_, _| {},
        )?;
        untrained.add(&Scored::of(e), None);
        bar.inc(1);
    }
    bar.finish_and_clear();
    // The hand-made bird's-eye-view baseline (no learning; given the heading).
    let mut handmade = Row::new("hand-made LiDAR BEV vs road-map outlines (no learning, heading given)");
    let report = super::demo_baseline::bev_baseline(&world_dir, plan.split, &TABLE_KS, radius)
        .context("the hand-made baseline")?;
    handmade.add(&Scored { report, distinct_top1: None }, None);

    // The trainings, `jobs` at a time.
    let abl = ablations();
    let jobs: Vec<(usize, u64)> = (0..abl.len()).flat_map(|a| (0..seeds).map(move |s| (a, s))).collect();
    let bar = ProgressBar::new(jobs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("training [{bar:30}] {pos}/{len} runs {msg} elapsed {elapsed} eta {eta}")?
            .progress_chars("=> "),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(500));
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<JobOut>> = Mutex::new(Vec::new());
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..args.jobs.min(jobs.len()) {
            let mut caches = caches.clone();
            let (next, results, first_error, bar, jobs, abl) = (&next, &results, &first_error, &bar, &jobs, &abl);
            let (world_dir, runs, plan) = (&world_dir, &runs, &plan);
            s.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= jobs.len() || first_error.lock().map(|e| e.is_some()).unwrap_or(true) {
                    return;
                }
                let (a, seed) = jobs[i];
                match job(plan, &abl[a], seed, world_dir, runs, caches.clone()) {
                    Ok((mut out, c)) => {
                        caches = c;
                        out.ablation = a;
                        bar.set_message(format!("(last: {} seed {seed}, {:.0} s)", abl[a].key, out.seconds));
                        bar.inc(1);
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
    bar.finish_and_clear();
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut results = results.into_inner().map_err(|_| anyhow::anyhow!("a training thread panicked"))?;
    results.sort_by_key(|r| (r.ablation, r.seed));

    // The table.
    let mut rows = vec![chance, untrained, handmade];
    let mut failure_rows =
        [Row::new("ODE-C VLAQ (default), camera fails"), Row::new("ODE-C VLAQ (default), LiDAR fails")];
    for (a, ab) in abl.iter().enumerate() {
        let mut row = Row::new(ab.label);
        for r in results.iter().filter(|r| r.ablation == a) {
            row.add(&r.test, Some(&r.run));
            for (drop, rep) in &r.failures {
                let slot = if *drop == Drop::Camera { 0 } else { 1 };
                failure_rows[slot].add(rep, Some(&r.run));
            }
        }
        rows.push(row);
    }
    // Sensor failures after the default row, the camera-only model last.
    let camera_only = rows.pop();
    rows.extend(failure_rows);
    rows.extend(camera_only);
    let seconds = started.elapsed().as_secs_f64();
    let world_name = format!("{size:?}").to_lowercase();
    let md = format!(
        "{}\nSynthetic `{}` world ({} test queries, {} test tiles, positives within {radius} m); {} runs in {:.0} s.\n",
        table(&rows, seeds, test_view.tiles.len()),
        world_name,
        test_view.queries.len(),
        test_view.tiles.len(),
        results.len(),
        seconds
    );
    magvlaq_data::atomic::write_atomic(&args.out.join("demo.md"), md.as_bytes())?;
    let json = serde_json::to_vec_pretty(&DemoJson { preset: &args.preset, seeds, seconds, rows: &rows })?;
    magvlaq_data::atomic::write_atomic(&args.out.join("demo.json"), &json)?;

    // Pictures of the default run with seed 0.
    if let Some(r) = results.iter().find(|r| abl[r.ablation].key == "odec" && r.seed == 0) {
        let run = RunDir::new(&r.run);
        super::train::plot_run(&run)?;
        let setting = EvalSetting { split: Split::Test, maps: MapSelection::Satellite, drop: None };
        let out = r.run.join("eval").join(setting.slug());
        super::eval::eval_run(&run, setting, None, &out, None)?;
        println!(
            "plots, retrieval strips and attention heatmaps: {} and {}",
            run.root.join("plots").display(),
            out.display()
        );
    }
    println!("{md}");
    println!("-> {} and {}", args.out.join("demo.md").display(), args.out.join("demo.json").display());
    Ok(())
}
