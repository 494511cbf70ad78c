//! Utonia parity with tools/utonia_reference.py (a torch forward written from the formulas
//! of REFERENCE section 4) and with the official Pointcept/Utonia code
//! (tools/make_utonia_official_fixture.py: the forward only) on a tiny random-weight model
//! and two small clouds: every
//! stage's features, coordinates and voxels, the gradients, the released checkpoint
//! layout (`.pth` with `state_dict`), safetensors round trips, key errors, presets and the
//! adaptation modes.

use magvlaq_data::lidar::UtoniaInput;
use magvlaq_model::burn::module::Module;
use magvlaq_model::burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::encoders::utonia::weights::{read_utonia_state_dict, utonia_state_dict};
use magvlaq_model::encoders::utonia::{
    load_utonia, PatchRule, StageOutput, Utonia, UtoniaAdapt, UtoniaBatch, UtoniaConfig, UtoniaEncoder, UtoniaPreset,
};
use magvlaq_model::weights::state_dict::{read_safetensors, write_safetensors, RawTensor, StateDict};
use magvlaq_model::ModelError;

const FORWARD_TOL: f32 = 1e-4;
const GRAD_TOL: f32 = 1e-3;
const BASE_STATE_DICT_VALUES: usize = 137_253_816;

fn fixture(name: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/utonia").join(name)
}

fn io() -> StateDict {
    read_safetensors(&fixture("tiny.io.safetensors")).expect("io fixture")
}

fn weights() -> StateDict {
    read_utonia_state_dict(&fixture("tiny.pth")).expect("pth fixture")
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32")
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn rows<const W: usize>(t: &RawTensor) -> Vec<[f32; W]> {
    t.data.chunks_exact(W).map(|c| c.try_into().expect("width")).collect()
}

/// The fixture's clouds as preprocessed inputs.
fn clouds(io: &StateDict) -> Vec<UtoniaInput> {
    let (coord, grid, feat) = (rows::<3>(&io["coord"]), rows::<3>(&io["grid"]), rows::<9>(&io["feat"]));
    let mut start = 0;
    io["offsets"]
        .data
        .iter()
        .map(|&end| {
            let r = start..end as usize;
            start = end as usize;
            UtoniaInput {
                coord: coord[r.clone()].to_vec(),
                grid: grid[r.clone()].iter().map(|g| g.map(|v| v as i32)).collect(),
                feat: feat[r].to_vec(),
            }
        })
        .collect()
}

fn tiny(device: &Device) -> Utonia {
    let model = Utonia::new(&UtoniaConfig::preset(UtoniaPreset::Tiny), 0, device).expect("config");
    load_utonia(model, weights()).expect("weights fit")
}

fn run(model: &Utonia, inputs: &[UtoniaInput], device: &Device) -> Vec<StageOutput> {
    let batch = UtoniaBatch::new(inputs, &model.config, 3, device).expect("batch");
    model.forward(&batch, &[0, 1, 2]).expect("forward")
}

#[test]
fn every_stage_matches_the_reference() {
    let device = Device::flex();
    let io = io();
    let model = tiny(&device);
    let outs = run(&model, &clouds(&io), &device);
    for o in &outs {
        let s = o.stage;
        let err = max_abs_diff(&values(o.feat.clone()), &io[&format!("stage{s}.feat")].data);
        eprintln!("stage {s}: {} voxels, max |diff| {err:.2e}", o.coord.len());
        assert!(err < FORWARD_TOL, "stage {s} features: {err}");
        let coord: Vec<f32> = o.coord.iter().flatten().copied().collect();
        assert!(max_abs_diff(&coord, &io[&format!("stage{s}.coord")].data) < 1e-6, "stage {s} coords");
        let grid: Vec<f32> = o.grid.iter().flatten().map(|&v| v as f32).collect();
        assert_eq!(grid, io[&format!("stage{s}.grid")].data, "stage {s} voxels");
    }
    assert_eq!(outs[2].offsets.len(), 2);
    assert_eq!(outs[2].cloud_range(1).end, outs[2].coord.len());
    // The first cloud alone: its own patch sizes.
    let single = run(&model, &clouds(&io)[..1], &device);
    let err = max_abs_diff(&values(single[2].feat.clone()), &io["single.stage2.feat"].data);
    eprintln!("single cloud stage 2: max |diff| {err:.2e}");
    assert!(err < FORWARD_TOL, "single cloud: {err}");
}

/// The same weights and clouds through the OFFICIAL Pointcept/Utonia code (its
/// PointTransformerV3 on spconv's CPU convolutions, `tools/make_utonia_official_fixture.py`):
/// every stage's voxels in the same order, the same pooled coordinates, and the features
/// within the forward tolerance.
#[test]
fn every_stage_matches_the_official_code() {
    let device = Device::flex();
    let official = read_safetensors(&fixture("tiny.official.safetensors")).expect("official fixture");
    let model = tiny(&device);
    let outs = run(&model, &clouds(&io()), &device);
    assert_eq!(outs.len(), 3);
    for o in &outs {
        let s = o.stage;
        let feat = &official[&format!("stage{s}.feat")];
        assert_eq!(feat.shape, vec![o.coord.len(), o.feat.dims()[1]], "stage {s} shape");
        let grid: Vec<f32> = o.grid.iter().flatten().map(|&v| v as f32).collect();
        assert_eq!(grid, official[&format!("stage{s}.grid")].data, "stage {s} voxels and their order");
        let coord: Vec<f32> = o.coord.iter().flatten().copied().collect();
        let coord_err = max_abs_diff(&coord, &official[&format!("stage{s}.coord")].data);
        assert!(coord_err < 1e-6, "stage {s} pooled coordinates: {coord_err}");
        // The official batch index of each voxel against our cloud ranges.
        let batch = &official[&format!("stage{s}.batch")].data;
        for cloud in 0..o.offsets.len() {
            assert!(o.cloud_range(cloud).all(|i| batch[i] as usize == cloud), "stage {s} cloud {cloud}");
        }
        let err = max_abs_diff(&values(o.feat.clone()), &feat.data);
        eprintln!("stage {s} against the official code: {} voxels, max |diff| {err:.2e}", o.coord.len());
        assert!(err < FORWARD_TOL, "stage {s} features against the official code: {err}");
    }
}

/// Torch `[out, in]` gradient as our `[in, out]`.
fn transpose(t: &RawTensor) -> Vec<f32> {
    let (o, i) = (t.shape[0], t.shape[1]);
    let mut v = vec![0.0; t.data.len()];
    for r in 0..o {
        for c in 0..i {
            v[c * o + r] = t.data[r * i + c];
        }
    }
    v
}

/// spconv `[C_out, 3, 3, 3, C_in]` gradient as our `[27, C_in, C_out]`.
fn conv_layout(t: &RawTensor) -> Vec<f32> {
    let (o, i) = (t.shape[0], t.shape[4]);
    let mut v = vec![0.0; t.data.len()];
    for r in 0..o {
        for k in 0..27 {
            for c in 0..i {
                v[(k * i + c) * o + r] = t.data[(r * 27 + k) * i + c];
            }
        }
    }
    v
}

fn check_grad(name: &str, ours: Option<Tensor<2>>, theirs: Vec<f32>) {
    let ours = values(ours.expect("trainable parameter has a gradient"));
    let scale = theirs.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
    let err = max_abs_diff(&ours, &theirs) / scale;
    eprintln!("grad {name}: rel {err:.2e}");
    assert!(err < GRAD_TOL, "{name}: rel {err}");
}

#[test]
fn gradients_match_the_reference() {
    let device = Device::flex().autodiff();
    let io = io();
    let enc = UtoniaEncoder::new(tiny(&device), UtoniaAdapt::Full, Some(vec![2])).expect("encoder");
    let out = enc.tokens(&clouds(&io), &device).expect("encode");
    let w = &io["loss_weights"];
    let r = Tensor::<2>::from_data(TensorData::new(w.data.clone(), [w.shape[0], w.shape[1]]), &device);
    let grads = (out[0].feat.clone() * r).sum().backward();
    let m = &enc.model;
    let g = |k: &str| io[&format!("grad.{k}")].clone();
    let b2 = &m.stages[2].blocks[0];
    check_grad("enc2 qkv", b2.attn.qkv.weight.val().grad(&grads), transpose(&g("enc.enc2.block0.attn.qkv.weight")));
    check_grad("enc2 fc2", b2.mlp.fc2.weight.val().grad(&grads), transpose(&g("enc.enc2.block0.mlp.0.fc2.weight")));
    let down = m.stages[2].down.as_ref().expect("pooling");
    check_grad("enc2 down", down.proj.weight.val().grad(&grads), transpose(&g("enc.enc2.down.proj.weight")));
    let b1 = &m.stages[1].blocks[0];
    check_grad("enc1 proj", b1.attn.proj.weight.val().grad(&grads), transpose(&g("enc.enc1.block0.attn.proj.weight")));
    let stem = m.embedding.linear.weight.val().grad(&grads);
    check_grad("stem", stem, transpose(&g("embedding.stem.linear.weight")));
    for (name, conv, key) in [
        ("enc1 cpe", &b1.cpe.conv, "enc.enc1.block0.cpe.0.weight"),
        ("enc0 cpe", &m.stages[0].blocks[0].cpe.conv, "enc.enc0.block0.cpe.0.weight"),
    ] {
        let ours = conv.weight.val().grad(&grads).map(|t| {
            let [k, i, o] = t.dims();
            t.reshape([k * i, o])
        });
        check_grad(name, ours, conv_layout(&g(key)));
    }
    let bias = b2.cpe.conv.bias.val().grad(&grads).map(|t| t.unsqueeze::<2>());
    check_grad("enc2 cpe bias", bias, g("enc.enc2.block0.cpe.0.bias").data);
    let ln = m.stages[0].blocks[3].norm2.gamma.val().grad(&grads).map(|t| t.unsqueeze::<2>());
    check_grad("enc0 block3 norm2", ln, g("enc.enc0.block3.norm2.0.weight").data);
    assert!(b2.attn.rope.inv_freq.val().grad(&grads).is_none(), "RoPE frequencies never train");
}

#[test]
fn last_stage_mode_trains_only_the_last_stage() {
    let device = Device::flex().autodiff();
    let io = io();
    let enc = UtoniaEncoder::new(tiny(&device), UtoniaAdapt::default(), None).expect("encoder");
    assert_eq!(enc.out_stages, vec![0, 2]);
    assert_eq!(enc.frozen_prefix(), 2);
    let out = enc.tokens(&clouds(&io), &device).expect("encode");
    assert_eq!(out.iter().map(|o| o.stage).collect::<Vec<_>>(), vec![0, 2]);
    assert!(!out[0].feat.is_tracked(), "frozen stage output carries no graph");
    assert!(out[1].feat.is_tracked(), "trainable stage output is tracked");
    let reference =
        Utonia::forward(&enc.model, &UtoniaBatch::new(&clouds(&io), &enc.model.config, 3, &device).unwrap(), &[2])
            .unwrap();
    assert!(max_abs_diff(&values(out[1].feat.clone()), &values(reference[0].feat.clone())) < 1e-6);
    let w = &io["loss_weights"];
    let r = Tensor::<2>::from_data(TensorData::new(w.data.clone(), [w.shape[0], w.shape[1]]), &device);
    let grads = (out[1].feat.clone() * r).sum().backward();
    let m = &enc.model;
    assert!(m.stages[1].blocks[0].attn.qkv.weight.val().grad(&grads).is_none(), "stage 1 frozen");
    assert!(m.embedding.linear.weight.val().grad(&grads).is_none(), "stem frozen");
    let b2 = &m.stages[2].blocks[0];
    check_grad(
        "enc2 qkv (last stage mode)",
        b2.attn.qkv.weight.val().grad(&grads),
        transpose(&io["grad.enc.enc2.block0.attn.qkv.weight"]),
    );
    let frozen = UtoniaEncoder::new(tiny(&device), UtoniaAdapt::Frozen, None).expect("encoder");
    assert_eq!(frozen.model.num_params(), enc.model.num_params());
    let out = frozen.tokens(&clouds(&io), &device).expect("encode");
    assert!(out.iter().all(|o| !o.feat.is_tracked()));
}

#[test]
fn a_trainable_stem_trains_with_the_last_stage() {
    // The official UtoniaFE: the last stage and the stem train; the stages between are
    // frozen but carry the gradient back to the stem, which must equal the reference's.
    let device = Device::flex().autodiff();
    let io = io();
    let enc = UtoniaEncoder::new(tiny(&device), UtoniaAdapt::default(), Some(vec![0, 2]))
        .and_then(|e| e.with_training(true, 0.0))
        .expect("encoder");
    assert_eq!(enc.frozen_prefix(), 0, "nothing before a trainable stem is frozen");
    let out = enc.tokens(&clouds(&io), &device).expect("encode");
    assert!(out.iter().all(|o| o.feat.is_tracked()), "every stage carries the stem's graph");
    let w = &io["loss_weights"];
    let r = Tensor::<2>::from_data(TensorData::new(w.data.clone(), [w.shape[0], w.shape[1]]), &device);
    let grads = (out[1].feat.clone() * r).sum().backward();
    let m = &enc.model;
    assert!(m.stages[1].blocks[0].attn.qkv.weight.val().grad(&grads).is_none(), "stage 1 stays frozen");
    check_grad(
        "stem (trainable stem)",
        m.embedding.linear.weight.val().grad(&grads),
        transpose(&io["grad.embedding.stem.linear.weight"]),
    );
    check_grad(
        "enc2 qkv (trainable stem)",
        m.stages[2].blocks[0].attn.qkv.weight.val().grad(&grads),
        transpose(&io["grad.enc.enc2.block0.attn.qkv.weight"]),
    );
}

#[test]
fn drop_path_acts_in_training_forwards_only_and_spares_the_positional_encoding() {
    use magvlaq_model::encoders::utonia::DropPathDraw;
    let device = Device::flex().autodiff();
    let io = io();
    let plain = UtoniaEncoder::new(tiny(&device), UtoniaAdapt::Full, Some(vec![2])).expect("encoder");
    let enc = UtoniaEncoder::new(tiny(&device), UtoniaAdapt::Full, Some(vec![2]))
        .and_then(|e| e.with_training(false, 0.5))
        .expect("encoder");
    let c = clouds(&io);
    let base = values(plain.tokens(&c, &device).expect("plain")[0].feat.clone());
    // An evaluation forward (no draw) is the plain network.
    assert_eq!(values(enc.tokens(&c, &device).expect("eval")[0].feat.clone()), base);
    let draw = |seed| Some(DropPathDraw { seed });
    let a = values(enc.tokens_dropping(&c, &device, draw(1)).expect("train")[0].feat.clone());
    let again = values(enc.tokens_dropping(&c, &device, draw(1)).expect("train")[0].feat.clone());
    let b = values(enc.tokens_dropping(&c, &device, draw(2)).expect("train")[0].feat.clone());
    assert_eq!(a, again, "the same draw drops the same points");
    assert!(max_abs_diff(&a, &base) > 1e-3 && max_abs_diff(&a, &b) > 1e-3, "a draw drops points");
    assert!(UtoniaEncoder::new(tiny(&device), UtoniaAdapt::Full, None)
        .and_then(|e| e.with_training(false, 1.0))
        .is_err());

    // One block with every point dropped (a rate just below 1): only the positional
    // encoding is left, x + LN(Linear(conv(x))).
    let m = &enc.model;
    let batch = UtoniaBatch::new(&c, &m.config, 3, &device).expect("batch");
    let geo = &batch.stages[0];
    let x = m.embedding.forward(batch.feat.clone());
    let block = &m.stages[0].blocks[0];
    let got = block.forward_dropping(x.clone(), geo, Some((DropPathDraw { seed: 3 }, 5, 1.0 - 1e-7)));
    let cpe = block.cpe.norm.forward(block.cpe.linear.forward(block.cpe.conv.forward(x.clone(), &geo.offset_tensors)));
    assert!(max_abs_diff(&values(got), &values(x.clone() + cpe)) < 1e-5);
    // Rate 0 is the plain block.
    let kept = block.forward_dropping(x.clone(), geo, Some((DropPathDraw { seed: 3 }, 5, 0.0)));
    assert_eq!(values(kept), values(block.forward(x, geo)));
}

#[test]
fn safetensors_round_trip_and_key_errors() {
    let device = Device::flex();
    let io = io();
    let model = tiny(&device);
    let dict = utonia_state_dict(&model).expect("export");
    assert_eq!(dict.keys().collect::<Vec<_>>(), weights().keys().collect::<Vec<_>>(), "released key names");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("tiny.safetensors");
    write_safetensors(&path, &dict).expect("write");
    let fresh = Utonia::new(&UtoniaConfig::preset(UtoniaPreset::Tiny), 0, &device).expect("config");
    let reloaded = load_utonia(fresh, read_utonia_state_dict(&path).expect("read")).expect("load");
    let a = run(&model, &clouds(&io), &device);
    let b = run(&reloaded, &clouds(&io), &device);
    assert!(max_abs_diff(&values(a[2].feat.clone()), &values(b[2].feat.clone())) < 1e-6);

    let mut bad = weights();
    bad.remove("enc.enc1.down.norm.0.bias");
    bad.insert("dec.dec0.up.proj.weight".into(), bad["embedding.stem.norm.weight"].clone());
    let mut t = bad["enc.enc2.block0.cpe.0.weight"].clone();
    t.shape = vec![36, 27, 36];
    bad.insert("enc.enc2.block0.cpe.0.weight".into(), t);
    let fresh = Utonia::new(&UtoniaConfig::preset(UtoniaPreset::Tiny), 0, &device).expect("config");
    match load_utonia(fresh, bad) {
        Err(ModelError::Weights { missing, unexpected, mismatched }) => {
            assert_eq!(missing, vec!["enc.enc1.down.norm.0.bias".to_string()]);
            assert_eq!(unexpected, vec!["dec.dec0.up.proj.weight".to_string()]);
            assert_eq!(mismatched.len(), 1);
            assert_eq!(mismatched[0].key, "enc.enc2.block0.cpe.0.weight");
            assert_eq!(mismatched[0].expected, vec![36, 3, 3, 3, 36]);
        }
        other => panic!("expected a weights error, got {other:?}"),
    }
}

#[test]
fn presets_have_the_released_sizes() {
    let device = Device::flex();
    let base = Utonia::new(&UtoniaConfig::preset(UtoniaPreset::Base), 0, &device).expect("base");
    assert_eq!(base.num_params(), BASE_STATE_DICT_VALUES, "utonia.pth holds 137,253,816 values");
    let c = UtoniaConfig::preset(UtoniaPreset::BaseMagVlaq);
    assert_eq!(c.patch_size, vec![256, 256, 512, 512, 1024]);
    assert_eq!(c.heads, vec![3, 6, 12, 24, 32]);
    assert!((0..5).all(|s| c.head_dim(s) == 18));
    let small = UtoniaConfig::preset(UtoniaPreset::Small);
    assert_eq!(small.heads, vec![1, 2, 3, 4, 6]);
    let mut bad = UtoniaConfig::preset(UtoniaPreset::Tiny);
    bad.heads[1] = 2; // head dim 9: not a multiple of 6
    assert!(matches!(Utonia::new(&bad, 0, &device), Err(ModelError::Config(_))));
}

#[test]
fn per_cloud_patches_make_clouds_independent_of_their_batch() {
    let device = Device::flex();
    let io = io();
    let mut model = tiny(&device);
    model.config.patch_rule = PatchRule::PerCloud;
    let inputs = clouds(&io);
    let both = run(&model, &inputs, &device);
    let alone = run(&model, &inputs[1..], &device);
    let r = both[2].cloud_range(1);
    let part = values(both[2].feat.clone().narrow(0, r.start, r.len()));
    assert!(max_abs_diff(&part, &values(alone[2].feat.clone())) < 1e-5);
    // Bad inputs are errors, not panics.
    let mut broken = inputs[0].clone();
    broken.feat.pop();
    assert!(UtoniaBatch::new(&[broken], &model.config, 3, &device).is_err());
    let mut negative = inputs[0].clone();
    negative.grid[0][1] = -1;
    assert!(UtoniaBatch::new(&[negative], &model.config, 3, &device).is_err());
    assert!(UtoniaBatch::new(&[], &model.config, 3, &device).is_err());
}
