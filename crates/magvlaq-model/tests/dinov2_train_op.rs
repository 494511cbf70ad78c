//! The fused training operation of a DINOv2 block (`dinov2::train_op`) against burn's
//! gradients of the same block built from composed operations: the output and the gradient
//! of the input and of every parameter, with LayerScale, norms and biases away from their
//! initial values and a loss that weighs every output differently.

mod common;

use common::{max_abs_diff, structured_batch, tiny_config, values};
use magvlaq_model::burn::module::Param;
use magvlaq_model::burn::tensor::{Device, Distribution, Tensor};
use magvlaq_model::encoders::dinov2::train_op::forward_fused;
use magvlaq_model::encoders::dinov2::Dinov2;

fn randomise<const D: usize>(p: &mut Param<Tensor<D>>, std: f64, device: &Device) {
    let dims = p.val().dims();
    *p = Param::from_tensor(Tensor::random(dims, Distribution::Normal(0.0, std), device));
}

/// max |a - b| / max |b|.
fn rel(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
    max_abs_diff(a, b) / scale
}

#[test]
fn fused_block_gradients_equal_burn_gradients() {
    check_block_gradients(true);
}

/// The first trainable block's input keeps no gradient: the op takes its shortcut for
/// norm1 and the qkv weight (no `[rows, C]` input-side product).
#[test]
fn fused_block_gradients_with_an_untracked_input_equal_burn_gradients() {
    check_block_gradients(false);
}

fn check_block_gradients(input_grad: bool) {
    let device = Device::flex().autodiff();
    // Seeds the random inputs and perturbations drawn below; the model weights follow
    // the seed argument of their constructor.
    device.seed(11);
    let mut vit = Dinov2::new(&tiny_config("mlp"), 0, &device).expect("config");
    let block = &mut vit.blocks[1];
    randomise(&mut block.ls1, 0.5, &device);
    randomise(&mut block.ls2, 0.5, &device);
    randomise(&mut block.norm1.gamma, 1.0, &device);
    for beta in [&mut block.norm1.beta, &mut block.norm2.beta].into_iter().flatten() {
        randomise(beta, 0.3, &device);
    }
    if let Some(b) = block.attn.qkv.base.bias.as_mut() {
        randomise(b, 0.3, &device);
    }
    let (x0, grid) = vit.embed(structured_batch(2, 28, 42, &device)).expect("embed");
    let x0 = Tensor::<3>::from_data(x0.into_data(), &device);
    let block = &vit.blocks[1];
    let dims = x0.dims();
    let weights = Tensor::<3>::random(dims, Distribution::Normal(0.0, 1.0), &device);
    let eps = vit.config.layer_norm_eps;

    let track = |t: Tensor<3>| if input_grad { t.require_grad() } else { t };
    let x = track(x0.clone());
    let fused = forward_fused(block, x.clone(), eps).expect("a plain block on flex autodiff takes the fused op");
    let fused_grads = (fused.clone() * weights.clone()).sum().backward();
    let xr = track(x0);
    let reference = block.forward(xr.clone(), grid);
    let ref_grads = (reference.clone() * weights).sum().backward();

    assert!(rel(&values(fused), &values(reference)) < 1e-5, "forward");
    if input_grad {
        let gx = |t: &Tensor<3>, g| values(t.grad(g).expect("input grad"));
        assert!(rel(&gx(&x, &fused_grads), &gx(&xr, &ref_grads)) < 1e-4, "input gradient");
    } else {
        assert!(x.grad(&fused_grads).is_none(), "an untracked input gets no gradient");
    }
    let pairs: Vec<(&str, Vec<f32>, Vec<f32>)> = {
        let g2 = |p: &Param<Tensor<2>>| {
            (values(p.val().grad(&fused_grads).expect("fused grad")), values(p.val().grad(&ref_grads).expect("grad")))
        };
        let g1 = |p: &Param<Tensor<1>>| {
            (values(p.val().grad(&fused_grads).expect("fused grad")), values(p.val().grad(&ref_grads).expect("grad")))
        };
        let opt = |p: &Option<Param<Tensor<1>>>| g1(p.as_ref().expect("present"));
        let named = vec![
            ("norm1.gamma", g1(&block.norm1.gamma)),
            ("norm1.beta", opt(&block.norm1.beta)),
            ("qkv.weight", g2(&block.attn.qkv.base.weight)),
            ("qkv.bias", opt(&block.attn.qkv.base.bias)),
            ("proj.weight", g2(&block.attn.proj.base.weight)),
            ("proj.bias", opt(&block.attn.proj.base.bias)),
            ("ls1", g1(&block.ls1)),
            ("norm2.gamma", g1(&block.norm2.gamma)),
            ("norm2.beta", opt(&block.norm2.beta)),
            ("fc1.weight", g2(&block.mlp.fc1.base.weight)),
            ("fc1.bias", opt(&block.mlp.fc1.base.bias)),
            ("fc2.weight", g2(&block.mlp.fc2.base.weight)),
            ("fc2.bias", opt(&block.mlp.fc2.base.bias)),
            ("ls2", g1(&block.ls2)),
        ];
        named.into_iter().map(|(n, (a, b))| (n, a, b)).collect()
    };
    for (name, a, b) in pairs {
        let err = rel(&a, &b);
        assert!(err < 1e-4, "{name}: relative {err}");
    }
}

#[test]
fn the_fused_op_declines_what_it_does_not_implement() {
    // No autodiff: the inference path handles it, the op declines.
    let device = Device::flex();
    let vit = Dinov2::new(&tiny_config("mlp"), 0, &device).expect("config");
    let (x, _) = vit.embed(structured_batch(1, 28, 28, &device)).expect("embed");
    assert!(forward_fused(&vit.blocks[0], x, vit.config.layer_norm_eps).is_none());
    // SwiGLU feed-forward: burn's composed operations.
    let device = Device::flex().autodiff();
    let vit = Dinov2::new(&tiny_config("swiglu"), 0, &device).expect("config");
    let (x, _) = vit.embed(structured_batch(1, 28, 28, &device)).expect("embed");
    assert!(forward_fused(&vit.blocks[0], x, vit.config.layer_norm_eps).is_none());
}

#[test]
fn fused_layer_norm_gradients_equal_burn_gradients() {
    use magvlaq_model::burn::nn::LayerNormConfig;
    use magvlaq_model::kernels::autodiff::layer_norm_tracked;
    let device = Device::flex().autodiff();
    // Seeds the random inputs and perturbations drawn below; the model weights follow
    // the seed argument of their constructor.
    device.seed(5);
    let eps = 1e-6;
    let mut norm = LayerNormConfig::new(24).with_epsilon(eps).init(&device);
    randomise(&mut norm.gamma, 1.0, &device);
    if let Some(b) = norm.beta.as_mut() {
        randomise(b, 0.5, &device);
    }
    // Rows with an offset and a spread of their own, as residual streams have.
    let x0 = Tensor::<3>::random([2, 7, 24], Distribution::Normal(0.0, 1.0), &device) * 3.0 + 1.5;
    let weights = Tensor::<3>::random([2, 7, 24], Distribution::Normal(0.0, 1.0), &device);
    let x = x0.clone().require_grad();
    let fused = layer_norm_tracked(x.clone(), &norm, eps).expect("flex autodiff with a shift takes the fused op");
    let fg = (fused.clone() * weights.clone()).sum().backward();
    let xr = x0.require_grad();
    let reference = norm.forward(xr.clone());
    let rg = (reference.clone() * weights).sum().backward();
    assert!(rel(&values(fused), &values(reference)) < 1e-5, "forward");
    assert!(rel(&values(x.grad(&fg).expect("x")), &values(xr.grad(&rg).expect("x"))) < 1e-4, "input gradient");
    let g = |p: &Param<Tensor<1>>, grads| values(p.val().grad(grads).expect("param grad"));
    assert!(rel(&g(&norm.gamma, &fg), &g(&norm.gamma, &rg)) < 1e-4, "gamma gradient");
    let beta = norm.beta.as_ref().expect("beta");
    assert!(rel(&g(beta, &fg), &g(beta, &rg)) < 1e-4, "beta gradient");
    // Without autodiff the op declines (inference runs burn's LayerNorm).
    let plain = Device::flex();
    let norm = LayerNormConfig::new(24).init(&plain);
    assert!(layer_norm_tracked(Tensor::<3>::zeros([1, 2, 24], &plain), &norm, eps).is_none());
}
