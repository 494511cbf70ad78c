//! CPU benchmark of BoQ's training step (forward + backward of the descriptor sum) on the
//! demo's shapes: d 256, 64 queries, 2 blocks, batch 4, N ground tokens of which the last
//! eighth of each sample is padding. Two ways, each case in its own child process so its
//! peak resident memory (VmHWM) is its own:
//! - `packed`: [`Boq::forward`], the encoders' self-attention on the packed real tokens
//!   through the fused kernel and a backward that recomputes the probabilities;
//! - `burn`: the same weights through burn's masked `TransformerEncoder` (BoQ's forward
//!   before 2026-12-21), which keeps `[B, H, N, N]` for the backward.
//!
//! Output: one line per case, `case=<way>-<N> ms_per_step=<best> peak_mb=<VmHWM>`.
//! Environment: `BOQ_BENCH_CASES` (comma list; default `packed-1024,burn-1024,
//! packed-4096,burn-4096,packed-10240`; burn at 10,240 tokens needs about 20 GB),
//! `BOQ_BENCH_REPS` (timed repetitions, best kept; default 2). Run:
//! `cargo bench -p magvlaq-model --bench boq`.

use std::error::Error;
use std::process::Command;
use std::time::Instant;

use burn::nn::attention::MhaInput;
use burn::nn::transformer::TransformerEncoderInput;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::{Boq, BoqConfig};
use magvlaq_model::init::SeededRng;
use magvlaq_model::ops::l2_normalize;

const BATCH: usize = 4;
/// One token in this many is padding (at the end of each sample).
const PADDING_SHARE: usize = 8;
const DEFAULT_REPS: usize = 2;
const DEFAULT_CASES: &str = "packed-1024,burn-1024,packed-4096,burn-4096,packed-10240";
const CASE_VAR: &str = "BOQ_BENCH_CASE";
const SEED: u64 = 5;

type Res<T> = std::result::Result<T, Box<dyn Error>>;

/// BoQ's forward before the packed encoder: burn's masked encoder layer on the padded
/// batch. tokens: [B, N, C], mask: [B, N] -> [B, d * row_dim]
fn burn_forward(boq: &Boq, tokens: Tensor<3>, mask: Tensor<2>) -> Tensor<2> {
    let [b, _, _] = tokens.dims();
    let pad = mask.lower_elem(0.5);
    let mut x = boq.norm_input.forward(boq.proj.forward(tokens));
    let mut outs = Vec::new();
    for blk in &boq.blocks {
        x = blk.encoder.forward(TransformerEncoderInput::new(x).mask_pad(pad.clone()));
        let [_, nq, d] = blk.queries.val().dims();
        let q = blk.queries.val().expand([b, nq, d]);
        let sa = blk.self_attn.forward(MhaInput::new(q.clone(), q.clone(), q.clone())).context;
        let q = blk.norm_q.forward(q + sa);
        let cross = MhaInput::new(q, x.clone(), x.clone()).mask_pad(pad.clone());
        outs.push(blk.norm_out.forward(blk.cross_attn.forward(cross).context));
    }
    let out = boq.fc.forward(Tensor::cat(outs, 1).swap_dims(1, 2));
    let [_, d, r] = out.dims();
    l2_normalize(out.reshape([b, d * r]))
}

fn run_case(case: &str) -> Res<String> {
    let (way, n) = case.split_once('-').ok_or("case is <way>-<tokens>")?;
    let n: usize = n.parse()?;
    let device = Device::flex().autodiff();
    let cfg = BoqConfig::default();
    let boq = Boq::new(&cfg, SEED, &device)?;
    let mut rng = SeededRng::new(SEED);
    let values: Vec<f32> = (0..BATCH * n * cfg.token_dim).map(|_| rng.normal() as f32).collect();
    let tokens = Tensor::<3>::from_data(TensorData::new(values, [BATCH, n, cfg.token_dim]), &device);
    let real = n - n / PADDING_SHARE;
    let mask: Vec<f32> = (0..BATCH * n).map(|i| if i % n < real { 1.0 } else { 0.0 }).collect();
    let mask = Tensor::<2>::from_data(TensorData::new(mask, [BATCH, n]), &device);
    let reps = std::env::var("BOQ_BENCH_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(DEFAULT_REPS);
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        let x = tokens.clone().require_grad();
        let d = match way {
            "packed" => boq.forward(x.clone(), Some(mask.clone()))?,
            "burn" => burn_forward(&boq, x.clone(), mask.clone()),
            other => return Err(format!("unknown way {other}").into()),
        };
        let grads = d.sum().backward();
        let g = x.grad(&grads).ok_or("no input gradient")?;
        let _ = g.into_data();
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(format!("case={case} ms_per_step={best:.0} peak_mb={:.0}", magvlaq_model::memory::peak_rss_mib()))
}

fn main() -> Res<()> {
    if let Ok(case) = std::env::var(CASE_VAR) {
        println!("{}", run_case(&case)?);
        return Ok(());
    }
    let cases = std::env::var("BOQ_BENCH_CASES").unwrap_or_else(|_| DEFAULT_CASES.to_string());
    let exe = std::env::current_exe()?;
    println!("kernel path: {}", magvlaq_model::kernels::attention::path_name());
    for case in cases.split(',').filter(|c| !c.is_empty()) {
        let out = Command::new(&exe).env(CASE_VAR, case).output()?;
        if out.status.success() {
            print!("{}", String::from_utf8_lossy(&out.stdout));
        } else {
            println!("case={case} failed: {}", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("?"));
        }
    }
    Ok(())
}
