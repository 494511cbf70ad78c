//! Utonia forward (and last-stage backward) on a synthetic 64-beam LiDAR scan.
//!
//! `cargo run --release -p magvlaq-model --example utonia_bench --
//! [preset] [--backward] [--profile] [--bf16] [--dump FILE]` with preset `base`,
//! `base-mag-vlaq` (default), `small` or `tiny`. Prints the voxels after sampling and per
//! stage, the time of each phase and the peak resident memory; `--profile` times the parts
//! of one block per stage; `--bf16` runs the frozen blocks' dense layers in bf16
//! (`lidar.frozen_precision`); `--dump FILE` writes the sampled scan (`coord [M, 3]`,
//! `grid_coord [M, 3]`, `feat [M, 9]`, f32) as safetensors for
//! `tools/bench_utonia_official.py`, which runs the official model on the same voxels.
//!
//! `--weights FILE` loads a Utonia state dict (the official model's, as
//! `tools/bench_utonia_official.py --save DIR` writes it) instead of the seeded random
//! initialisation, and `--compare FILE` sets the last stage's output beside that script's
//! (rows matched by grid coordinate): the whole-model parity check on the same scan.
//!
//! Each timed run builds the geometry (serialisation, patches, neighbour pairs: what the
//! official model does inside its forward) and then encodes; `total` is the sum, the
//! figure to set beside the official forward.

use std::time::Instant;

use magvlaq_data::lidar::{utonia_input, UtoniaInputConfig};
use magvlaq_model::burn::module::{Module, ModuleVisitor, Param};
use magvlaq_model::burn::tensor::activation::gelu;
use magvlaq_model::burn::tensor::{Device, Tensor};
use magvlaq_model::encoders::utonia::{
    load_utonia, StageOutput, Utonia, UtoniaAdapt, UtoniaBatch, UtoniaConfig, UtoniaEncoder, UtoniaPreset,
};
use magvlaq_model::encoders::FrozenPrecision;
use magvlaq_model::weights::{read_state_dict, write_safetensors, RawTensor, StateDict};

/// HDL-64E-like geometry: 64 beams from +2 to -24.8 degrees, 2048 azimuth steps.
const BEAMS: usize = 64;
const AZIMUTHS: usize = 2048;
const ELEV_TOP_DEG: f64 = 2.0;
const ELEV_BOTTOM_DEG: f64 = -24.8;
const SENSOR_HEIGHT: f64 = 1.73;
const MAX_RANGE: f64 = 80.0;
/// Street canyon half width and car boxes.
const STREET_HALF_WIDTH: f64 = 9.0;

/// Distance along a ray to the scene (ground, two facades, parked cars), if within range.
fn cast(dir: [f64; 3]) -> Option<f64> {
    let mut best = f64::INFINITY;
    if dir[2] < -1e-6 {
        best = best.min(-SENSOR_HEIGHT / dir[2]);
    }
    if dir[1].abs() > 1e-6 {
        let t = STREET_HALF_WIDTH / dir[1].abs();
        let z = t * dir[2];
        if z < 12.0 - SENSOR_HEIGHT {
            best = best.min(t);
        }
    }
    // Cars: boxes of 4.5 x 1.8 x 1.5 m every 7 m along both kerbs.
    for i in -10..=10 {
        for side in [-1.0, 1.0] {
            let lo = [i as f64 * 7.0, side * 6.5 - 0.9, -SENSOR_HEIGHT];
            let hi = [lo[0] + 4.5, lo[1] + 1.8, -SENSOR_HEIGHT + 1.5];
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for a in 0..3 {
                if dir[a].abs() < 1e-9 {
                    if 0.0 < lo[a] || 0.0 > hi[a] {
                        t0 = f64::INFINITY;
                    }
                    continue;
                }
                let (ta, tb) = (lo[a] / dir[a], hi[a] / dir[a]);
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
            if t0 <= t1 && t0 > 0.0 {
                best = best.min(t0);
            }
        }
    }
    (best < MAX_RANGE).then_some(best)
}

fn scan() -> Vec<[f32; 3]> {
    let mut pts = Vec::with_capacity(BEAMS * AZIMUTHS);
    for b in 0..BEAMS {
        let elev = (ELEV_TOP_DEG + (ELEV_BOTTOM_DEG - ELEV_TOP_DEG) * b as f64 / (BEAMS - 1) as f64).to_radians();
        for a in 0..AZIMUTHS {
            let az = a as f64 / AZIMUTHS as f64 * std::f64::consts::TAU;
            let dir = [elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin()];
            if let Some(t) = cast(dir) {
                pts.push([(t * dir[0]) as f32, (t * dir[1]) as f32, (t * dir[2]) as f32]);
            }
        }
    }
    pts
}

/// Writes the sampled scan for the official model (grid coordinates as exact f32 values).
fn dump(path: &std::path::Path, input: &magvlaq_data::lidar::UtoniaInput) -> Result<(), Box<dyn std::error::Error>> {
    let m = input.len();
    let tensor = |data: Vec<f32>, c: usize| RawTensor { shape: vec![m, c], data };
    let mut dict = StateDict::new();
    dict.insert("coord".into(), tensor(input.coord.iter().flatten().copied().collect(), 3));
    dict.insert("grid_coord".into(), tensor(input.grid.iter().flatten().map(|&g| g as f32).collect(), 3));
    dict.insert("feat".into(), tensor(input.feat.iter().flatten().copied().collect(), input.feat[0].len()));
    write_safetensors(path, &dict)?;
    println!("wrote the sampled scan to {}", path.display());
    Ok(())
}

/// Sets our last stage beside the official one (`feat [M, C]`, `grid_coord [M, 3]` in
/// `path`): rows matched by grid coordinate; prints the largest absolute difference, it
/// over the largest official value, and the lowest row cosine.
fn compare(path: &std::path::Path, ours: &StageOutput) -> Result<(), Box<dyn std::error::Error>> {
    let theirs = read_state_dict(path)?;
    let get = |key: &str| theirs.get(key).ok_or_else(|| format!("{}: no `{key}` tensor", path.display()));
    let (feat, grid) = (get("feat")?, get("grid_coord")?);
    let [m, c] = [feat.shape[0], feat.shape[1]];
    let mine: Vec<f32> = ours.feat.clone().into_data().try_to_vec::<f32>().map_err(|e| format!("{e:?}"))?;
    let our_c = ours.feat.dims()[1];
    println!("compare: official {m} rows x {c}, ours {} rows x {our_c}", ours.grid.len());
    if c != our_c || m != ours.grid.len() {
        return Err("the official and our last stages differ in shape".into());
    }
    let row_of: std::collections::HashMap<[u32; 3], usize> =
        ours.grid.iter().enumerate().map(|(i, g)| (*g, i)).collect();
    let (mut max_abs, mut max_ref, mut min_cos, mut unmatched) = (0f64, 0f64, f64::INFINITY, 0usize);
    for r in 0..m {
        let key = [0, 1, 2].map(|j| grid.data[r * 3 + j] as u32);
        let Some(&i) = row_of.get(&key) else {
            unmatched += 1;
            continue;
        };
        let (a, b) = (&feat.data[r * c..(r + 1) * c], &mine[i * c..(i + 1) * c]);
        let (mut dot, mut na, mut nb) = (0f64, 0f64, 0f64);
        for (&x, &y) in a.iter().zip(b) {
            let (x, y) = (f64::from(x), f64::from(y));
            max_abs = max_abs.max((x - y).abs());
            max_ref = max_ref.max(x.abs());
            dot += x * y;
            na += x * x;
            nb += y * y;
        }
        min_cos = min_cos.min(dot / (na.sqrt() * nb.sqrt()).max(f64::MIN_POSITIVE));
    }
    println!(
        "compare: {} rows matched by grid ({unmatched} not), max |ours - official| {max_abs:.3e} \
         ({:.3e} of the largest official value {max_ref:.3}), lowest row cosine {min_cos:.7}",
        m - unmatched,
        max_abs / max_ref.max(f64::MIN_POSITIVE)
    );
    Ok(())
}

fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Materialises every parameter (burn initialises random parameters lazily, on first
/// use), so that the timed runs do not include drawing 137M random weights.
struct Materialise;

impl ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

fn sync(t: &Tensor<2>) -> f64 {
    let s: f32 = t.clone().sum().into_scalar();
    f64::from(s)
}

/// Seconds of `f`, synchronised on its output.
fn timed(f: impl FnOnce() -> Tensor<2>) -> f64 {
    let t = Instant::now();
    let y = f();
    sync(&y);
    t.elapsed().as_secs_f64()
}

/// Times the convolution, attention and MLP of one block of every stage.
fn profile(model: &Utonia, batch: &UtoniaBatch) {
    let mut total = 0.0;
    for (s, geo) in batch.stages.iter().enumerate() {
        let Some(block) = model.stages[s].blocks.first() else { continue };
        let c = model.config.channels[s];
        let x = Tensor::<2>::ones([geo.len(), c], &batch.feat.device()) * 0.1;
        let conv = timed(|| block.cpe.conv.forward(x.clone(), &geo.offset_tensors));
        let attn = timed(|| block.attn.forward(x.clone(), &geo.coord_tensor, &geo.layout_tensors[0]));
        let mlp = timed(|| block.mlp.fc2.forward(gelu(block.mlp.fc1.forward(x.clone()))));
        let whole = timed(|| block.forward(x.clone(), geo));
        let depth = model.config.depths[s] as f64;
        total += whole * depth;
        println!(
            "  stage {s}: N {} C {c} pairs {}: per block conv {conv:.3} s, attn {attn:.3} s, mlp {mlp:.3} s, \
             block {whole:.3} s; x{depth} = {:.2} s",
            geo.len(),
            geo.neighbours.pairs(),
            whole * depth
        );
    }
    println!("  blocks total {total:.2} s");
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1));
    let values = [value("--dump"), value("--weights"), value("--compare")];
    let preset = match args.iter().find(|a| !a.starts_with("--") && !values.contains(&Some(*a))).map(String::as_str) {
        Some("base") => UtoniaPreset::Base,
        Some("small") => UtoniaPreset::Small,
        Some("tiny") => UtoniaPreset::Tiny,
        _ => UtoniaPreset::BaseMagVlaq,
    };
    let backward = args.iter().any(|a| a == "--backward");
    let precision = if args.iter().any(|a| a == "--bf16") { FrozenPrecision::Bf16 } else { FrozenPrecision::F32 };
    println!(
        "SIMD level {}, frozen precision {} (bf16 path: {})",
        magvlaq_model::kernels::cpu::isa().level(),
        precision.name(),
        magvlaq_model::kernels::bf16::path_name()
    );
    let t = Instant::now();
    let points = scan();
    let input = utonia_input(&points, None, &UtoniaInputConfig::default())?;
    println!(
        "scan: {} points -> {} voxels ({:.2} s, normals + sampling)",
        points.len(),
        input.len(),
        t.elapsed().as_secs_f64()
    );
    if let Some(i) = args.iter().position(|a| a == "--dump") {
        let path = args.get(i + 1).ok_or("--dump needs a file")?;
        dump(std::path::Path::new(path), &input)?;
    }

    let config = UtoniaConfig::preset(preset);
    let stages = config.stages();
    let device = if backward { Device::flex().autodiff() } else { Device::flex() };
    let t = Instant::now();
    let mut model = Utonia::new(&config, 0, &device)?;
    if let Some(path) = value("--weights") {
        model = load_utonia(model, read_state_dict(std::path::Path::new(path))?)?;
        println!("weights from {path}");
    }
    let model = model.with_frozen_precision(precision);
    let mode = if backward { UtoniaAdapt::LastStages(1) } else { UtoniaAdapt::Frozen };
    let encoder = UtoniaEncoder::new(model, mode, Some(vec![stages - 1]))?;
    encoder.visit(&mut Materialise);
    println!("{preset:?}: model built in {:.2} s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let batch = UtoniaBatch::new(std::slice::from_ref(&input), &config, stages, &device)?;
    let counts: Vec<usize> = batch.stages.iter().map(|s| s.len()).collect();
    println!("geometry: voxels per stage {counts:?} ({:.2} s)", t.elapsed().as_secs_f64());
    if args.iter().any(|a| a == "--profile") {
        profile(&encoder.model, &batch);
    }
    for run in 0..3 {
        let (t, cpu) = (Instant::now(), magvlaq_model::memory::cpu_seconds());
        let batch = UtoniaBatch::new(std::slice::from_ref(&input), &config, stages, &device)?;
        let geometry = t.elapsed().as_secs_f64();
        let out = encoder.encode(&batch)?;
        let feat = out[0].feat.clone();
        let sum: f32 = feat.clone().sum().into_scalar();
        if run == 0 {
            if let Some(path) = value("--compare") {
                compare(std::path::Path::new(path), &out[0])?;
            }
        }
        let wall = t.elapsed().as_secs_f64();
        println!(
            "forward {run}: geometry {geometry:.2} s + encode {:.2} s = total {wall:.2} s, {:.2} cores busy \
             (checksum {sum:.3})",
            wall - geometry,
            (magvlaq_model::memory::cpu_seconds() - cpu) / wall
        );
        if backward {
            let t = Instant::now();
            let grads = feat.sum().backward();
            let trained = &encoder.model.stages[stages - 1].blocks[0].attn.qkv.weight;
            let has = trained.val().grad(&grads).is_some();
            println!("backward (last stage): {:.2} s, grad present {has}", t.elapsed().as_secs_f64());
        }
    }
    println!("peak RSS {:.0} MiB", peak_rss_mib());
    Ok(())
}
