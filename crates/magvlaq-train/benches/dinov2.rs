//! CPU benchmark of the DINOv2 encoder (random weights): ViT-S/14 and ViT-B/14 forward
//! at 224 x 224, batch 8, and the training step as `magvlaq train` runs it (encoder
//! tokens, loss = mean of the last block's final-normed patch tokens, backward, the
//! project's [`GroupedAdam`] step) with the last 2 blocks trainable, with and without the
//! frozen-prefix cache. It lives in magvlaq-train because the optimiser does.
//!
//! Each case runs in its own child process so that its peak resident memory (VmHWM) is its
//! own. Output: one line per case, `case=<name> ms_per_image=<best> peak_mb=<VmHWM>`,
//! the same format as `tools/bench_dinov2_torch.py` (compare with
//! `tools/bench_dinov2.sh`).
//!
//! Environment: `DINOV2_BENCH_REPS` (timed repetitions, best kept; default 3),
//! `DINOV2_BENCH_CASES` (comma list; default all), `DINOV2_BENCH_PHASES` (set: the
//! training cases print each step's forward / backward / optimiser ms on stderr),
//! `DINOV2_BENCH_SERVE=<case>` (serve mode: one step per `step` line on stdin, for the
//! step-by-step paired comparison of `tools/bench_dinov2_paired.py`). Run:
//! `cargo bench -p magvlaq-train --bench dinov2` (gemm's AVX-512 kernels are in: the
//! `x86v4` feature is a default of magvlaq-kernels).

use std::error::Error;
use std::process::Command;
use std::time::Instant;

use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};
use magvlaq_model::adapt::AdaptMode;
use magvlaq_model::cache::PrefixCache;
use magvlaq_model::encoders::dinov2::{Dinov2, Dinov2Config, Dinov2Preset};
use magvlaq_model::encoders::{FrozenPrecision, ImageEncoder};
use magvlaq_model::preprocess::{Preprocess, DEFAULT_SIZE};
use magvlaq_train::optim::{GroupedAdam, ParamGroup};

/// Images per batch.
const BATCH: usize = 8;
/// Untimed runs before timing (the cached cases fill the cache here).
const WARMUP: usize = 1;
/// Default timed repetitions.
const DEFAULT_REPS: usize = 3;
/// Trainable blocks at the end of the network.
const TRAINABLE_BLOCKS: usize = 2;
/// Adam learning rate (the value is irrelevant to the timing).
const LEARNING_RATE: f64 = 1e-5;
/// Seed of the random weights and inputs.
const SEED: u64 = 17;
/// Environment variable that makes this process run one case.
const CASE_VAR: &str = "DINOV2_BENCH_CASE";
/// Environment variable that makes this process serve one case step by step on stdin.
const SERVE_VAR: &str = "DINOV2_BENCH_SERVE";
/// Environment variable that makes the training cases print their forward / backward /
/// optimiser split on stderr, per step.
const PHASES_VAR: &str = "DINOV2_BENCH_PHASES";
/// All cases, in report order.
/// `fwd-<s|b>-bf16`: the forward with `frozen_precision = bf16` (every block is frozen).
/// `floor-<s|b>`: the f32 matrix-product floor of the forward: one `gemm` product
/// `[M, 2048] x [2048, 2048]` with as many multiply-adds as the forward's dense layers and
/// attention products on the batch ([`forward_flop`]), so its ms per image is the time
/// the forward would take at the machine's f32 product rate.
const CASES: [&str; 10] = [
    "floor-s",
    "fwd-s",
    "fwd-s-bf16",
    "floor-b",
    "fwd-b",
    "fwd-b-bf16",
    "train-s",
    "train-s-cached",
    "train-b",
    "train-b-cached",
];
/// Side of the floor product's square operand.
const FLOOR_SIDE: usize = 2048;

type Res<T> = std::result::Result<T, Box<dyn Error>>;

fn reps() -> usize {
    std::env::var("DINOV2_BENCH_REPS").ok().and_then(|v| v.parse().ok()).filter(|&n| n > 0).unwrap_or(DEFAULT_REPS)
}

/// Best wall time in ms of `reps` runs of `f` after the warm-up.
fn best_ms(mut f: Step) -> Res<f64> {
    for _ in 0..WARMUP {
        f()?;
    }
    let mut best = f64::INFINITY;
    for _ in 0..reps() {
        let t = Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(best)
}

fn preset(name: &str) -> Res<Dinov2Preset> {
    match name {
        "s" => Ok(Dinov2Preset::Small),
        "b" => Ok(Dinov2Preset::Base),
        other => Err(format!("unknown preset {other}").into()),
    }
}

fn images(device: &Device) -> Tensor<4> {
    Tensor::random([BATCH, 3, DEFAULT_SIZE, DEFAULT_SIZE], Distribution::Normal(0.0, 1.0), device)
}

/// One timed unit of a case: a forward pass or a training step over one batch.
type Step = Box<dyn FnMut() -> Res<()>>;

fn forward(p: Dinov2Preset, precision: FrozenPrecision) -> Res<Step> {
    let device = Device::flex();
    device.seed(SEED);
    let vit = Dinov2::new(&Dinov2Config::preset(p, false), SEED, &device)?.with_frozen_precision(precision);
    let x = images(&device);
    Ok(Box::new(move || {
        let out = vit.last_hidden_state(x.clone())?;
        let _ = out.into_data();
        Ok(())
    }))
}

/// FLOP of one image's forward at 224 px: per block the four dense layers (2 T d (4d + 2h))
/// and the two attention products (4 T^2 d), T tokens, width d, MLP width h.
fn forward_flop(config: &Dinov2Config) -> f64 {
    let t = (1 + config.num_registers + (DEFAULT_SIZE / config.patch_size).pow(2)) as f64;
    let (d, h) = (config.dim as f64, config.ffn_hidden as f64);
    config.depth as f64 * (2.0 * t * d * (4.0 * d + 2.0 * h) + 4.0 * t * t * d)
}

fn floor(p: Dinov2Preset) -> Res<Step> {
    let config = Dinov2Config::preset(p, false);
    let flop = forward_flop(&config) * BATCH as f64;
    let n = FLOOR_SIDE;
    let m = (flop / (2.0 * (n * n) as f64)).round() as usize;
    eprintln!("floor-{p:?}: {:.1} GFLOP per image, product [{m}, {n}] x [{n}, {n}]", forward_flop(&config) / 1e9);
    let a: Vec<f32> = (0..m * n).map(|i| ((i % 97) as f32 - 48.0) / 48.0).collect();
    let b: Vec<f32> = (0..n * n).map(|i| ((i % 89) as f32 - 44.0) / 44.0).collect();
    let mut c = vec![0f32; m * n];
    Ok(Box::new(move || {
        magvlaq_model::kernels::rows::matmul_into(&a, &b, &mut c, m, n, n);
        Ok(())
    }))
}

fn train(p: Dinov2Preset, cached: bool) -> Res<Step> {
    let device = Device::flex().autodiff();
    device.seed(SEED);
    let config = Dinov2Config::preset(p, false);
    let last = config.depth - 1;
    let vit = Dinov2::new(&config, SEED, &device)?;
    let mut enc = Some(ImageEncoder::new(vit, AdaptMode::LastK(TRAINABLE_BLOCKS), Some(vec![last]), SEED, &device)?);
    let mut optim = GroupedAdam::new(vec![ParamGroup::new("all", [""], LEARNING_RATE)], Default::default())?;
    let mut cache = PrefixCache::for_preprocess(&Preprocess::default());
    let x = images(&device);
    let phases = std::env::var_os(PHASES_VAR).is_some();
    Ok(Box::new(move || {
        let model = enc.take().ok_or("encoder lost")?;
        let t0 = Instant::now();
        let tokens = if cached { model.tokens_cached(x.clone(), &mut cache)? } else { model.tokens(x.clone())? };
        let loss = tokens.into_iter().next().ok_or("no tokens")?.mean();
        let t1 = Instant::now();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let t2 = Instant::now();
        enc = Some(optim.step(model, grads)?);
        if phases {
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            let t3 = Instant::now();
            eprintln!("phases ms: forward {:.1} backward {:.1} optimizer {:.1}", ms(t0, t1), ms(t1, t2), ms(t2, t3));
        }
        Ok(())
    }))
}

/// The step of a case named `<fwd|train|floor>-<s|b>[-cached|-bf16]`.
fn case_step(case: &str) -> Res<Step> {
    let mut parts = case.split('-');
    let kind = parts.next().unwrap_or_default();
    let p = preset(parts.next().unwrap_or_default())?;
    let suffix = parts.next();
    let cached = suffix == Some("cached");
    let precision = if suffix == Some("bf16") { FrozenPrecision::Bf16 } else { FrozenPrecision::F32 };
    match kind {
        "fwd" => forward(p, precision),
        "floor" => floor(p),
        "train" => train(p, cached),
        other => Err(format!("unknown case kind {other}").into()),
    }
}

/// Serve mode, for `tools/bench_dinov2_paired.py`: warm up, print `ready`, then run one
/// step per `step` line on stdin and print its `ms=<wall ms per batch>`; stop at EOF.
fn serve(case: &str) -> Res<()> {
    let mut step = case_step(case)?;
    for _ in 0..WARMUP {
        step()?;
    }
    println!("ready");
    for line in std::io::stdin().lines() {
        if line?.trim() != "step" {
            return Err("serve mode reads `step` lines".into());
        }
        let t = Instant::now();
        step()?;
        println!("ms={:.3}", t.elapsed().as_secs_f64() * 1e3);
    }
    println!("peak_mb={:.0}", magvlaq_model::memory::peak_rss_mib());
    Ok(())
}

fn run_case(case: &str) -> Res<()> {
    let ms = best_ms(case_step(case)?)?;
    println!("case={case} ms_per_image={:.2} peak_mb={:.0}", ms / BATCH as f64, magvlaq_model::memory::peak_rss_mib());
    Ok(())
}

fn main() -> Res<()> {
    if let Ok(case) = std::env::var(SERVE_VAR) {
        return serve(&case);
    }
    if let Ok(case) = std::env::var(CASE_VAR) {
        return run_case(&case);
    }
    let wanted = std::env::var("DINOV2_BENCH_CASES").unwrap_or_else(|_| CASES.join(","));
    println!(
        "# burn-flex DINOv2, {DEFAULT_SIZE}x{DEFAULT_SIZE}, batch {BATCH}, best of {} (SIMD level: {}; bf16: {})",
        reps(),
        magvlaq_model::kernels::cpu::isa().level(),
        magvlaq_model::kernels::bf16::path_name()
    );
    let exe = std::env::current_exe()?;
    for case in wanted.split(',').map(str::trim).filter(|c| !c.is_empty()) {
        let out = Command::new(&exe).env(CASE_VAR, case).output()?;
        if !out.status.success() {
            return Err(format!("case {case} failed: {}", String::from_utf8_lossy(&out.stderr)).into());
        }
        print!("{}", String::from_utf8_lossy(&out.stdout));
    }
    Ok(())
}
