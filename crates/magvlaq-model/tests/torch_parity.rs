//! Parity with PyTorch / HF transformers on small random-weight models (fixtures made by
//! tools/make_dinov2_fixtures.py): bicubic resize, every block, last_hidden_state and the
//! gradients of the trainable blocks.

mod common;

use common::*;
use magvlaq_model::adapt::AdaptMode;
use magvlaq_model::burn::tensor::{Device, Tensor};
use magvlaq_model::encoders::dinov2::bicubic::{resize_bicubic, resize_bicubic_antialias};
use magvlaq_model::encoders::dinov2::Dinov2;
use magvlaq_model::weights::state_dict::read_pth;
use magvlaq_model::weights::{load_dinov2, StateDict};
use magvlaq_model::ModelError;

const FORWARD_TOL: f32 = 1e-4;
const GRAD_TOL: f32 = 1e-3;

#[test]
fn bicubic_matches_torch_interpolate() {
    let device = Device::flex();
    let f = load("bicubic.safetensors");
    let grid: Tensor<3> = tensor(&f["grid"], &device);
    for (h, w) in [(16, 16), (20, 12), (40, 45)] {
        let steps = [37.0 / h as f64, 37.0 / w as f64];
        let out = values(resize_bicubic(grid.clone(), [h, w], steps));
        let err = max_abs_diff(&out, &f[&format!("size_{h}x{w}")].data);
        assert!(err < 3e-5, "size {h}x{w}: {err}");
        let aa = values(resize_bicubic_antialias(grid.clone(), [h, w]));
        let err = max_abs_diff(&aa, &f[&format!("aa_{h}x{w}")].data);
        assert!(err < 3e-5, "antialias {h}x{w}: {err}");
    }
    let step = 37.0 / 16.1;
    let out = values(resize_bicubic(grid, [16, 16], [step, step]));
    let err = max_abs_diff(&out, &f["offset_16x16"].data);
    assert!(err < 1e-5, "scale-factor mode: {err}");
}

fn family_weights(family: &str) -> StateDict {
    if family == "mlp" {
        read_pth(&fixture("mlp.hub.pth"), None).expect("pth readable")
    } else {
        load(&format!("{family}.weights.safetensors"))
    }
}

fn family_model(family: &str, device: &Device) -> Dinov2 {
    let model = Dinov2::new(&tiny_config(family), 0, device).expect("config");
    load_dinov2(model, family_weights(family)).expect("weights fit")
}

#[test]
fn every_block_matches_hf_for_each_family() {
    let device = Device::flex();
    for family in ["mlp", "reg4", "swiglu"] {
        let io = load(&format!("{family}.io.safetensors"));
        let model = family_model(family, &device);
        let x: Tensor<4> = tensor(&io["pixel_values"], &device);
        let (h, grid) = model.embed(x.clone()).expect("embed");
        let mut kept = Vec::new();
        model.run_blocks(h, grid, 0..3, &[0, 1, 2], &mut kept);
        for (i, t) in kept {
            let err = max_abs_diff(&values(t), &io[&format!("block.{i}")].data);
            assert!(err < FORWARD_TOL, "{family} block {i}: {err}");
        }
        let last = values(model.last_hidden_state(x.clone()).expect("forward"));
        let err = max_abs_diff(&last, &io["last_hidden_state"].data);
        assert!(err < FORWARD_TOL, "{family} last_hidden_state: {err}");
        // tokens(): final-normed patch tokens of the selected blocks.
        let toks = model.tokens(x, &[2]).expect("tokens");
        let [b, n, c] = toks[0].dims();
        assert_eq!((b, n, c), (2, 6, 24));
    }
}

/// Torch `[out, in]` weights of q, k, v (or one layer) -> our `[in, out]` layout.
fn torch_linear_grad(io: &StateDict, prefixes: &[String]) -> Vec<f32> {
    let mut rows = Vec::new();
    for p in prefixes {
        rows.extend_from_slice(&io[&format!("grad.{p}.weight")].data);
    }
    let d_in = io[&format!("grad.{}.weight", prefixes[0])].shape[1];
    let d_out = rows.len() / d_in;
    let mut t = vec![0.0; rows.len()];
    for o in 0..d_out {
        for i in 0..d_in {
            t[i * d_out + o] = rows[o * d_in + i];
        }
    }
    t
}

#[test]
fn last_two_block_gradients_match_torch() {
    let device = Device::flex().autodiff();
    for family in ["mlp", "swiglu"] {
        let io = load(&format!("{family}.io.safetensors"));
        let model = family_model(family, &device);
        let model = AdaptMode::LastK(2).apply(model, 0, &device).expect("adapt");
        let x: Tensor<4> = tensor(&io["pixel_values"], &device);
        let r: Tensor<3> = tensor(&io["loss_weights"], &device);
        let loss = (model.last_hidden_state(x).expect("forward") * r).sum();
        let grads = loss.backward();
        assert!(model.blocks[0].ls1.val().grad(&grads).is_none(), "frozen block got a grad");
        assert!(model.embeddings.cls_token.val().grad(&grads).is_none());
        let (fc1, fc2) = if family == "swiglu" { ("weights_in", "weights_out") } else { ("fc1", "fc2") };
        for i in 1..3 {
            let b = &model.blocks[i];
            let p = format!("encoder.layer.{i}");
            let qkv: Vec<String> =
                ["query", "key", "value"].iter().map(|n| format!("{p}.attention.attention.{n}")).collect();
            let checks = [
                (b.attn.qkv.base.weight.val().grad(&grads), torch_linear_grad(&io, &qkv)),
                (
                    b.attn.proj.base.weight.val().grad(&grads),
                    torch_linear_grad(&io, &[format!("{p}.attention.output.dense")]),
                ),
                (b.mlp.fc1.base.weight.val().grad(&grads), torch_linear_grad(&io, &[format!("{p}.mlp.{fc1}")])),
                (b.mlp.fc2.base.weight.val().grad(&grads), torch_linear_grad(&io, &[format!("{p}.mlp.{fc2}")])),
            ];
            for (k, (ours, theirs)) in checks.into_iter().enumerate() {
                let ours = values(ours.expect("trainable weight has a grad"));
                let scale = theirs.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                let err = max_abs_diff(&ours, &theirs) / scale;
                assert!(err < GRAD_TOL, "{family} block {i} linear {k}: rel {err}");
            }
            let ls = values(b.ls1.val().grad(&grads).expect("ls1 grad"));
            let err = max_abs_diff(&ls, &io[&format!("grad.{p}.layer_scale1.lambda1")].data);
            assert!(err < GRAD_TOL * 10.0, "{family} ls1: {err}");
        }
        let g = values(model.norm.gamma.val().grad(&grads).expect("norm grad"));
        let err = max_abs_diff(&g, &io["grad.layernorm.weight"].data);
        assert!(err < GRAD_TOL * 10.0, "{family} norm: {err}");
    }
}

#[test]
fn weight_errors_list_missing_unexpected_and_misshaped_keys() {
    let device = Device::flex();
    let mut dict = load("swiglu.weights.safetensors");
    dict.remove("layernorm.bias");
    dict.insert("extra.key".into(), dict["layernorm.weight"].clone());
    let mut bad = dict["encoder.layer.0.norm1.weight"].clone();
    bad.shape = vec![2, 12];
    dict.insert("encoder.layer.0.norm1.weight".into(), bad);
    let model = Dinov2::new(&tiny_config("swiglu"), 0, &device).expect("config");
    match load_dinov2(model, dict) {
        Err(ModelError::Weights { missing, unexpected, mismatched }) => {
            assert_eq!(missing, vec!["layernorm.bias".to_string()]);
            assert_eq!(unexpected, vec!["extra.key".to_string()]);
            assert_eq!(mismatched.len(), 1);
            assert_eq!(mismatched[0].key, "encoder.layer.0.norm1.weight");
        }
        other => panic!("expected a weights error, got {other:?}"),
    }
}

#[test]
fn transformers5_attention_names_load_the_same_model() {
    let device = Device::flex();
    let io = load("reg4.io.safetensors");
    let hf = family_weights("reg4");
    // transformers 5 writes attention.{q,k,v,o}_proj where older HF wrote
    // attention.attention.{query,key,value} and attention.output.dense.
    let mut renamed = StateDict::new();
    for (k, t) in hf {
        let k = k
            .replace(".attention.attention.query.", ".attention.q_proj.")
            .replace(".attention.attention.key.", ".attention.k_proj.")
            .replace(".attention.attention.value.", ".attention.v_proj.")
            .replace(".attention.output.dense.", ".attention.o_proj.");
        renamed.insert(k, t);
    }
    assert!(renamed.keys().any(|k| k.ends_with("attention.o_proj.weight")));
    let model = Dinov2::new(&tiny_config("reg4"), 0, &device).expect("config");
    let model = load_dinov2(model, renamed).expect("transformers 5 names load");
    let x: Tensor<4> = tensor(&io["pixel_values"], &device);
    let last = values(model.last_hidden_state(x.clone()).expect("forward"));
    let reference = values(family_model("reg4", &device).last_hidden_state(x).expect("forward"));
    assert_eq!(last, reference, "the same weights under either naming");
    assert!(max_abs_diff(&last, &io["last_hidden_state"].data) < FORWARD_TOL);
}
