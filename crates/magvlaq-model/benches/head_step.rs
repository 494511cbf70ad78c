//! CPU benchmark of the head's training step on the demo's shapes (configs/demo.toml:
//! token width 128, 32 x 32 queries, three scales read on both sides, balanced sensors,
//! standardised inputs): batch 4 queries with ~10,400 LiDAR tokens each over three stages
//! (18, 18, 36 channels; the demo's 0.5 m voxels), 64 image tokens per scale (384
//! channels), 16 tiles (a positive and 3 negatives per query). One step = ground and
//! aerial descriptors, a loss on their dot products, the backward to every parameter.
//!
//! Output: one line per aggregator, `aggregator=<name> ms_per_step=<best of reps>
//! ground_tokens_ms=<forward of the ground tokens alone> ground_forward_ms=<the ground
//! descriptor's forward> aerial_forward_ms=<the aerial descriptors' forward>` (the rest
//! of a step is the backward; each figure the best of its reps). Environment:
//! `HEAD_BENCH_REPS` (default 3), `HEAD_BENCH_AGGREGATORS` (default `odec-vlaq,vlaq,gem`),
//! `HEAD_BENCH_MALLOC=default` (glibc's own malloc settings, the baseline of
//! [`magvlaq_model::memory::tune_allocator`], which the CLI applies).
//! Run: `cargo bench -p magvlaq-model --bench head_step` (name the SIMD level beside the
//! figures: `grep -o 'avx512f\|avx2' /proc/cpuinfo | sort -u`).

use std::error::Error;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::VlaqConfig;
use magvlaq_model::head::{AggregatorKind, HeadConfig, MagVlaqHead, PointTokens};
use magvlaq_model::init::SeededRng;

const BATCH: usize = 4;
const TILES: usize = 16;
const IMAGE_TOKENS: usize = 64;
const IMAGE_DIM: usize = 384;
/// LiDAR tokens per stage of the first query; the others differ by a few per cent so the
/// batch is padded as the demo's is.
const LIDAR_TOKENS: [usize; 3] = [6_600, 2_600, 1_200];
const LIDAR_DIMS: [usize; 3] = [18, 18, 36];
const DEFAULT_REPS: usize = 3;
const SEED: u64 = 11;

type Res<T> = std::result::Result<T, Box<dyn Error>>;

fn demo_head(aggregator: AggregatorKind) -> HeadConfig {
    HeadConfig {
        token_dim: 128,
        image_dim: IMAGE_DIM,
        aerial_dim: IMAGE_DIM,
        lidar_dims: LIDAR_DIMS.to_vec(),
        aggregator,
        descriptor_dim: 256,
        modality_balance: true,
        standardise_inputs: true,
        ground_all_scales: true,
        aerial_all_scales: true,
        vlaq: VlaqConfig { n_queries: 32, query_dim: 32, token_dim: 128, out_dim: 256, ..VlaqConfig::default() },
        deltaq: magvlaq_model::aggregate::DeltaQConfig { state_dim: 128, rank: 32, ..Default::default() },
        fusion: magvlaq_model::fusion::OdeFusionConfig { dim: 128, ..Default::default() },
        ..HeadConfig::default()
    }
}

fn normal(rng: &mut SeededRng, shape: &[usize]) -> Vec<f32> {
    (0..shape.iter().product::<usize>()).map(|_| rng.normal() as f32).collect()
}

fn main() -> Res<()> {
    let reps = std::env::var("HEAD_BENCH_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(DEFAULT_REPS);
    let aggregators = std::env::var("HEAD_BENCH_AGGREGATORS").unwrap_or_else(|_| "odec-vlaq,vlaq,gem".to_string());
    // HEAD_BENCH_MALLOC=default measures with glibc's own settings (the baseline).
    let tuned =
        std::env::var("HEAD_BENCH_MALLOC").as_deref() != Ok("default") && magvlaq_model::memory::tune_allocator();
    println!("allocator tuned: {tuned}");
    let device = Device::flex().autodiff();
    let mut rng = SeededRng::new(SEED);
    let image: Vec<Tensor<3>> = (0..3)
        .map(|_| {
            let v = normal(&mut rng, &[BATCH, IMAGE_TOKENS, IMAGE_DIM]);
            Tensor::from_data(TensorData::new(v, [BATCH, IMAGE_TOKENS, IMAGE_DIM]), &device)
        })
        .collect();
    let tiles: Vec<Tensor<3>> = (0..3)
        .map(|_| {
            let v = normal(&mut rng, &[TILES, IMAGE_TOKENS, IMAGE_DIM]);
            Tensor::from_data(TensorData::new(v, [TILES, IMAGE_TOKENS, IMAGE_DIM]), &device)
        })
        .collect();
    let lidar: Vec<PointTokens> = LIDAR_TOKENS
        .iter()
        .zip(LIDAR_DIMS)
        .map(|(&n, c)| {
            let mut offsets = vec![0];
            for b in 0..BATCH {
                offsets.push(offsets[b] + n - n * b / 40);
            }
            let total = offsets[BATCH];
            let v = normal(&mut rng, &[total, c]);
            PointTokens::new(Tensor::from_data(TensorData::new(v, [total, c]), &device), offsets)
        })
        .collect::<Result<_, _>>()?;
    println!("simd: {}", magvlaq_model::kernels::cpu::isa().level());
    for name in aggregators.split(',').filter(|a| !a.is_empty()) {
        let kind: AggregatorKind = serde_json::from_value(serde_json::Value::String(name.to_string()))?;
        let head = MagVlaqHead::new(&demo_head(kind), &device)?;
        let mut best = f64::INFINITY;
        let mut best_tokens = f64::INFINITY;
        let (mut best_ground, mut best_aerial) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            let g = head.ground_tokens(Some(&image), Some(&lidar))?;
            let _ = g.tokens.into_data();
            best_tokens = best_tokens.min(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let ground = head.ground(Some(&image), Some(&lidar))?.descriptor;
            let _ = ground.clone().into_data();
            let t_ground = t.elapsed().as_secs_f64() * 1e3;
            let aerial = head.aerial(&tiles)?;
            let _ = aerial.clone().into_data();
            let t_aerial = t.elapsed().as_secs_f64() * 1e3 - t_ground;
            let [_, d] = aerial.dims();
            let pos = aerial.clone().narrow(0, 0, BATCH);
            let loss = (ground.clone() * pos).sum() - ground.matmul(aerial.reshape([TILES, d]).swap_dims(0, 1)).sum();
            let grads = loss.backward();
            let _ = head.lidar_proj[0].weight.grad(&grads).ok_or("no projector gradient")?.into_data();
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            best_ground = best_ground.min(t_ground);
            best_aerial = best_aerial.min(t_aerial);
        }
        println!(
            "aggregator={name} ms_per_step={best:.0} ground_tokens_ms={best_tokens:.0} \
             ground_forward_ms={best_ground:.0} aerial_forward_ms={best_aerial:.0}"
        );
    }
    Ok(())
}
