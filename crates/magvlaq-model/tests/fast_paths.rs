//! The fused inference paths (`kernels`, `dinov2::fast`, `utonia::fast`) against the burn
//! modules they replace, on the same weights: every block kind (MLP, SwiGLU, LoRA merged,
//! random LayerScale), the DINOv2 block runs with kept outputs, and whole Utonia stages on a
//! batch of two clouds. The references are the modules' own `forward` (burn ops), which the
//! torch/onnx parity tests pin to PyTorch.

mod common;

use common::{max_abs_diff, random_model, structured_batch, tiny_config, values};
use magvlaq_data::lidar::UtoniaInput;
use magvlaq_model::adapt::lora::LoraConfig;
use magvlaq_model::burn::module::Param;
use magvlaq_model::burn::tensor::{Device, Distribution, Tensor};
use magvlaq_model::encoders::dinov2::fast::{FastBlock, Workspace};
use magvlaq_model::encoders::dinov2::{Dinov2, FastBlocks};
use magvlaq_model::encoders::utonia::{Utonia, UtoniaBatch, UtoniaConfig, UtoniaPreset};
use magvlaq_model::kernels::needs_grad;

/// Fused vs burn agreement on activations of order 1.
const TOL: f32 = 2e-5;

fn randomise<const D: usize>(p: &mut Param<Tensor<D>>, std: f64, device: &Device) {
    let dims = p.val().dims();
    *p = Param::from_tensor(Tensor::random(dims, Distribution::Normal(0.0, std), device));
}

/// Gives LayerScale, norms and biases values far from their initialisation, so a folding
/// or ordering mistake shows.
fn perturb(vit: &mut Dinov2, device: &Device) {
    for b in &mut vit.blocks {
        randomise(&mut b.ls1, 0.5, device);
        randomise(&mut b.ls2, 0.5, device);
        randomise(&mut b.norm1.gamma, 1.0, device);
        randomise(&mut b.norm2.gamma, 1.0, device);
        if let Some(beta) = b.norm2.beta.as_mut() {
            randomise(beta, 0.3, device);
        }
        if let Some(bias) = b.attn.qkv.base.bias.as_mut() {
            randomise(bias, 0.3, device);
        }
    }
}

#[test]
fn dinov2_fused_blocks_equal_the_burn_blocks() {
    let device = Device::flex();
    // Seeds the random inputs and perturbations drawn below; the model weights follow
    // the seed argument of their constructor.
    device.seed(3);
    for family in ["mlp", "swiglu", "reg4"] {
        let mut vit = Dinov2::new(&tiny_config(family), 0, &device).expect("config");
        perturb(&mut vit, &device);
        let (x, grid) = vit.embed(structured_batch(3, 42, 28, &device)).expect("embed");
        let [b, t, _] = x.dims();
        let mut fused = values(x.clone());
        let mut reference = x;
        let mut ws = Workspace::default();
        for block in &vit.blocks {
            reference = block.forward(reference, grid);
            let fast = FastBlock::new(block, vit.config.layer_norm_eps, Default::default())
                .expect("snapshot")
                .expect("no adapter");
            fast.forward(&mut fused, b, t, &mut ws);
            let err = max_abs_diff(&fused, &values(reference.clone()));
            assert!(err < TOL, "{family}: {err}");
        }
    }
}

#[test]
fn dinov2_run_blocks_takes_the_fused_path_and_keeps_outputs() {
    let device = Device::flex();
    let mut vit = random_model(4, &device);
    perturb(&mut vit, &device);
    // LoRA with a non-zero B on blocks 1 and 2: merged into the weight by the fused path.
    let lora = LoraConfig { rank: 2, alpha: 4.0, blocks: vec![1, 2] };
    vit.blocks = vit
        .blocks
        .into_iter()
        .enumerate()
        .map(|(i, mut blk)| {
            if lora.blocks.contains(&i) {
                blk.attn.qkv = blk.attn.qkv.with_lora(&lora, &mut magvlaq_model::init::SeededRng::new(0), &device);
                blk.mlp.fc2 = blk.mlp.fc2.with_lora(&lora, &mut magvlaq_model::init::SeededRng::new(0), &device);
                for p in [&mut blk.attn.qkv, &mut blk.mlp.fc2] {
                    if let Some(l) = p.lora.as_mut() {
                        randomise(&mut l.b, 0.2, &device);
                    }
                }
            }
            blk
        })
        .collect();
    assert!(!needs_grad(&vit), "a model on a device without autodiff keeps no gradient");
    let (x, grid) = vit.embed(structured_batch(2, 28, 42, &device)).expect("embed");
    let mut kept = Vec::new();
    let out = vit.run_blocks(x.clone(), grid, 0..4, &[1, 3], &mut kept);
    let mut reference = x;
    let mut reference_kept = Vec::new();
    for (i, block) in vit.blocks.iter().enumerate() {
        reference = block.forward(reference, grid);
        if [1, 3].contains(&i) {
            reference_kept.push(values(reference.clone()));
        }
    }
    assert!(max_abs_diff(&values(out.clone()), &values(reference)) < TOL);
    assert_eq!(kept.len(), 2);
    for ((i, k), r) in kept.into_iter().zip(&reference_kept) {
        assert!(max_abs_diff(&values(k), r) < TOL, "kept block {i}");
    }

    // Fused blocks converted once and reused for other inputs give each input's own
    // result, to the bit.
    let mut fast = FastBlocks::default();
    let (other, _) = vit.embed(structured_batch(2, 28, 42, &device).mul_scalar(0.5)).expect("embed");
    let reused_other = vit.run_blocks_with(other.clone(), grid, 0..4, &[], &mut Vec::new(), &mut fast);
    let (x, _) = vit.embed(structured_batch(2, 28, 42, &device)).expect("embed");
    let reused = vit.run_blocks_with(x, grid, 0..4, &[], &mut Vec::new(), &mut fast);
    assert_eq!(values(reused), values(out), "reused snapshots");
    assert_eq!(values(reused_other), values(vit.run_blocks(other, grid, 0..4, &[], &mut Vec::new())));
}

#[test]
fn dinov2_trainable_blocks_still_build_a_graph() {
    let device = Device::flex().autodiff();
    let vit = random_model(2, &device);
    assert!(needs_grad(&vit.blocks[1]));
    let (x, grid) = vit.embed(structured_batch(1, 28, 28, &device)).expect("embed");
    let out = vit.run_blocks(x, grid, 0..2, &[], &mut Vec::new());
    let grads = out.sum().backward();
    assert!(vit.blocks[1].mlp.fc1.base.weight.val().grad(&grads).is_some());
}

/// A scan-like cloud: two walls and a floor, with 9 input channels.
fn cloud(seed: u32, n: usize) -> UtoniaInput {
    let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        (state % 10_000) as f32 / 10_000.0
    };
    let mut coord = Vec::new();
    let mut grid = std::collections::HashSet::new();
    let mut feat = Vec::new();
    let mut out_grid = Vec::new();
    while coord.len() < n {
        let (u, v) = (next() * 4.0, next() * 2.0);
        let p = match coord.len() % 3 {
            0 => [u, 0.0, v],
            1 => [u, 2.0, v],
            _ => [u, v, 0.0],
        };
        let g = p.map(|c| (c / 0.05).floor() as i32);
        if grid.insert(g) {
            coord.push(p);
            out_grid.push(g);
            let mut f = [0f32; 9];
            for (i, x) in f.iter_mut().enumerate() {
                *x = if i < 3 { p[i] } else { next() - 0.5 };
            }
            feat.push(f);
        }
    }
    UtoniaInput { coord, grid: out_grid, feat }
}

#[test]
fn utonia_fused_stages_equal_the_burn_blocks() {
    let device = Device::flex();
    // Seeds the random inputs and perturbations drawn below; the model weights follow
    // the seed argument of their constructor.
    device.seed(5);
    let config = UtoniaConfig::preset(UtoniaPreset::Tiny);
    let model = Utonia::new(&config, 0, &device).expect("config");
    let inputs = [cloud(1, 700), cloud(2, 450)];
    let batch = UtoniaBatch::new(&inputs, &config, config.stages(), &device).expect("batch");
    let mut x = model.embedding.forward(batch.feat.clone());
    for (s, geo) in batch.stages.iter().enumerate() {
        // The fused stage (model.run_stage on a device without autodiff) ...
        let fused = model.run_stage(s, x.clone(), geo).expect("stage");
        // ... against pooling + the burn blocks one by one.
        let mut reference = match (&model.stages[s].down, &geo.pooled_from) {
            (Some(down), Some(clusters)) => down.forward(x.clone(), clusters).expect("pool"),
            _ => x.clone(),
        };
        for block in &model.stages[s].blocks {
            reference = block.forward(reference, geo);
        }
        let (a, b) = (values(fused.clone()), values(reference));
        let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = max_abs_diff(&a, &b) / scale;
        assert!(err < 1e-5, "stage {s}: relative {err}");
        x = fused;
    }
}

#[test]
fn the_fused_paths_recognise_the_cpu_backend() {
    use magvlaq_model::kernels::autodiff::on_flex;
    assert!(on_flex(&Tensor::<2>::zeros([2, 3], &Device::flex())));
    assert!(on_flex(&Tensor::<2>::zeros([2, 3], &Device::flex().autodiff()).require_grad()));
}
