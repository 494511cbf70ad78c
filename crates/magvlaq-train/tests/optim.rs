//! Grouped Adam (against an f64 re-implementation of torch's update), parameter groups,
//! frozen parameters, bit-for-bit save / load, refusing a foreign state, store-equal
//! parameter paths, gradient clipping and ReduceLROnPlateau.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::optim::GradientsParams;
use burn::store::{ModuleSnapshot, ModuleStore, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_io::FileError;
use magvlaq_train::optim::{
    add_grads, clip_grad_norm, param_paths, path_matches_prefix, scale_grads, AdamSettings, GroupedAdam, ParamGroup,
    PlateauMode, PlateauSettings, ReduceLrOnPlateau,
};
use magvlaq_train::TrainError;

#[derive(Module, Debug)]
struct Block {
    w: Param<Tensor<2>>,
    b: Param<Tensor<1>>,
}

#[derive(Module, Debug)]
struct Tiny {
    enc: Block,
    head: Block,
    frozen: Param<Tensor<1>>,
}

/// A module with the container kinds whose paths must match burn-store's keys.
#[derive(Module, Debug)]
struct Nested {
    blocks: Vec<Block>,
    proj: Linear,
    extra: Option<Block>,
    none: Option<Block>,
    scale: Param<Tensor<1>>,
}

fn param<const D: usize>(v: &[f32], shape: [usize; D], dev: &Device) -> Param<Tensor<D>> {
    Param::from_tensor(Tensor::from_data(TensorData::new(v.to_vec(), shape), dev))
}

fn block(seed: f32, dev: &Device) -> Block {
    let w: Vec<f32> = (0..6).map(|i| seed + 0.1 * i as f32 - 0.2).collect();
    Block { w: param(&w, [2, 3], dev), b: param(&[seed, -seed * 0.5], [2], dev) }
}

fn tiny(dev: &Device) -> Tiny {
    Tiny { enc: block(0.3, dev), head: block(-0.7, dev), frozen: param(&[1.0, 2.0], [2], dev).set_require_grad(false) }
}

fn vals<const D: usize>(p: &Param<Tensor<D>>) -> Vec<f32> {
    p.val().into_data().try_to_vec::<f32>().unwrap()
}

fn bits<const D: usize>(p: &Param<Tensor<D>>) -> Vec<u32> {
    vals(p).into_iter().map(f32::to_bits).collect()
}

fn all_bits(m: &Tiny) -> Vec<u32> {
    [bits(&m.enc.w), bits(&m.enc.b), bits(&m.head.w), bits(&m.head.b), bits(&m.frozen)].concat()
}

/// Gradient values of step `t` for a parameter with `n` entries (deterministic, signed).
fn grad_values(n: usize, t: usize, salt: f32) -> Vec<f32> {
    (0..n).map(|i| ((i as f32 + 1.0) * 0.37 + salt + t as f32 * 0.61).sin() * (1.0 + t as f32)).collect()
}

/// Hand-made gradients for the enc and head blocks (not the frozen parameter).
fn grads_for(m: &Tiny, t: usize, dev: &Device) -> GradientsParams {
    let mut g = GradientsParams::new();
    let reg2 = |g: &mut GradientsParams, p: &Param<Tensor<2>>, salt: f32| {
        g.register::<2>(p.id, Tensor::from_data(TensorData::new(grad_values(6, t, salt), [2, 3]), dev));
    };
    let reg1 = |g: &mut GradientsParams, p: &Param<Tensor<1>>, salt: f32| {
        g.register::<1>(p.id, Tensor::from_data(TensorData::new(grad_values(2, t, salt), [2]), dev));
    };
    reg2(&mut g, &m.enc.w, 0.0);
    reg1(&mut g, &m.enc.b, 1.0);
    reg2(&mut g, &m.head.w, 2.0);
    reg1(&mut g, &m.head.b, 3.0);
    g
}

fn catch_all(lr: f64) -> Vec<ParamGroup> {
    vec![ParamGroup::new("all", [""], lr)]
}

/// torch Adam in f64 for one parameter: returns the parameter after each step.
fn adam_reference(p0: &[f32], grads: &[Vec<f32>], lr: f64, s: &AdamSettings) -> Vec<Vec<f64>> {
    let mut p: Vec<f64> = p0.iter().map(|&x| f64::from(x)).collect();
    let mut m = vec![0.0; p.len()];
    let mut v = vec![0.0; p.len()];
    let mut out = Vec::new();
    for (t, g) in grads.iter().enumerate() {
        let t = (t + 1) as i32;
        let bc1 = 1.0 - s.beta1.powi(t);
        let bc2 = 1.0 - s.beta2.powi(t);
        for i in 0..p.len() {
            let gi = f64::from(g[i]) + s.weight_decay * p[i];
            m[i] = s.beta1 * m[i] + (1.0 - s.beta1) * gi;
            v[i] = s.beta2 * v[i] + (1.0 - s.beta2) * gi * gi;
            let m_hat = m[i] / bc1;
            let v_hat = v[i] / bc2;
            p[i] -= lr * m_hat / (v_hat.sqrt() + s.eps);
        }
        out.push(p.clone());
    }
    out
}

#[test]
fn accumulated_gradients_are_summed_then_averaged() {
    let dev = Device::flex();
    let m = tiny(&dev);
    let mut acc = grads_for(&m, 0, &dev);
    add_grads(&m, &mut acc, grads_for(&m, 1, &dev));
    scale_grads(&m, &mut acc, 0.5);
    let got =
        |g: &GradientsParams, p: &Param<Tensor<2>>| g.get::<2>(p.id).unwrap().into_data().try_to_vec::<f32>().unwrap();
    for (p, salt) in [(&m.enc.w, 0.0), (&m.head.w, 2.0)] {
        let want: Vec<f32> =
            grad_values(6, 0, salt).iter().zip(grad_values(6, 1, salt)).map(|(a, b)| (a + b) * 0.5).collect();
        let g = got(&acc, p);
        assert!(g.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-6), "{g:?} vs {want:?}");
    }
    assert!(acc.get::<1>(m.frozen.id).is_none(), "no gradient appears for a parameter without one");
    // A parameter with a gradient in only one of the two keeps it.
    let mut only_enc = GradientsParams::new();
    only_enc.register::<2>(m.enc.w.id, Tensor::from_data(TensorData::new(vec![1.0f32; 6], [2, 3]), &dev));
    add_grads(&m, &mut only_enc, grads_for(&m, 1, &dev));
    assert_eq!(got(&only_enc, &m.head.w), grad_values(6, 1, 2.0));
    let enc: Vec<f32> = grad_values(6, 1, 0.0).iter().map(|x| x + 1.0).collect();
    assert!(got(&only_enc, &m.enc.w).iter().zip(&enc).all(|(x, y)| (x - y).abs() < 1e-6));
}

#[test]
fn adam_matches_the_f64_reference_for_three_steps() {
    let dev = Device::flex();
    for settings in [AdamSettings::default(), AdamSettings { weight_decay: 0.05, beta1: 0.8, ..Default::default() }] {
        let lr = 1e-2;
        let mut m = tiny(&dev);
        let p0 = vals(&m.head.w);
        let mut adam = GroupedAdam::new(catch_all(lr), settings).unwrap();
        let mut got = Vec::new();
        for t in 0..3 {
            let g = grads_for(&m, t, &dev);
            m = adam.step(m, g).unwrap();
            got.push(vals(&m.head.w));
        }
        let gs: Vec<Vec<f32>> = (0..3).map(|t| grad_values(6, t, 2.0)).collect();
        let want = adam_reference(&p0, &gs, lr, &settings);
        for t in 0..3 {
            for i in 0..6 {
                let (g, w) = (f64::from(got[t][i]), want[t][i]);
                assert!((g - w).abs() < 1e-6, "step {} [{i}] {settings:?}: {g} vs {w}", t + 1);
            }
        }
        // The first step moves every entry by lr (Adam's normalised first step).
        assert_eq!(adam.steps(), 3);
        assert_eq!(adam.param_step("head.w"), Some(3));
    }
}

#[test]
fn first_step_moves_by_lr_against_the_gradient_sign() {
    // With zero weight decay, m_hat / sqrt(v_hat) = sign(g) at step 1: delta = -lr sign(g).
    let dev = Device::flex();
    let m = tiny(&dev);
    let before = vals(&m.enc.w);
    let g = grad_values(6, 0, 0.0);
    let mut adam = GroupedAdam::new(catch_all(0.25), AdamSettings::default()).unwrap();
    let grads = grads_for(&m, 0, &dev);
    let m = adam.step(m, grads).unwrap();
    for ((a, b), g) in vals(&m.enc.w).iter().zip(&before).zip(&g) {
        let delta = f64::from(*a) - f64::from(*b);
        assert!((delta + 0.25 * f64::from(g.signum())).abs() < 1e-6, "delta {delta} for g {g}");
    }
}

#[test]
fn groups_have_their_own_rates() {
    let dev = Device::flex();
    let groups = vec![ParamGroup::new("enc", ["enc"], 0.0), ParamGroup::new("rest", [""], 1e-2)];
    let mut adam = GroupedAdam::new(groups, AdamSettings::default()).unwrap();
    let mut m = tiny(&dev);
    let (enc_w, enc_b, head_w) = (bits(&m.enc.w), bits(&m.enc.b), bits(&m.head.w));
    for t in 0..2 {
        let g = grads_for(&m, t, &dev);
        m = adam.step(m, g).unwrap();
    }
    assert_eq!(bits(&m.enc.w), enc_w, "lr 0 leaves the group unchanged");
    assert_eq!(bits(&m.enc.b), enc_b);
    assert_ne!(bits(&m.head.w), head_w);
    // Moments still advance with lr 0 (torch does the same).
    assert_eq!(adam.param_step("enc.w"), Some(2));
    assert_eq!(adam.group_of("enc.w").map(|g| g.name.as_str()), Some("enc"));
    assert_eq!(adam.group_of("head.b").map(|g| g.name.as_str()), Some("rest"));
    assert_eq!(adam.lr("rest"), Some(1e-2));
    adam.set_lr("enc", 5e-3).unwrap();
    assert_eq!(adam.lr("enc"), Some(5e-3));
    assert!(adam.set_lr("nope", 1.0).is_err());
    assert!(adam.set_lr("enc", -1.0).is_err());
    let g = grads_for(&m, 2, &dev);
    let m = adam.step(m, g).unwrap();
    assert_ne!(bits(&m.enc.w), enc_w, "a positive rate moves it");
}

#[test]
fn group_prefixes_match_whole_components() {
    assert!(path_matches_prefix("head.w", "head"));
    assert!(path_matches_prefix("head.w", "head."));
    assert!(path_matches_prefix("head.w", "head.w"));
    assert!(path_matches_prefix("anything", ""));
    assert!(!path_matches_prefix("header.w", "head"));
    assert!(!path_matches_prefix("blocks.10.w", "blocks.1"));
}

#[test]
fn parameters_in_no_group_are_named() {
    let dev = Device::flex();
    let mut adam = GroupedAdam::new(vec![ParamGroup::new("enc", ["enc"], 1e-3)], AdamSettings::default()).unwrap();
    let m = tiny(&dev);
    let g = grads_for(&m, 0, &dev);
    let err = adam.step(m, g).unwrap_err().to_string();
    assert!(err.contains("head.w") && err.contains("head.b") && !err.contains("enc.w"), "{err}");
    assert!(!err.contains("frozen"), "a parameter without a gradient needs no group: {err}");
}

#[test]
fn invalid_groups_and_settings_are_refused() {
    let s = AdamSettings::default();
    assert!(GroupedAdam::new(vec![], s).is_err());
    assert!(GroupedAdam::new(vec![ParamGroup::new("a", [""], 1.0), ParamGroup::new("a", ["x"], 1.0)], s).is_err());
    assert!(GroupedAdam::new(vec![ParamGroup::new("a", Vec::<String>::new(), 1.0)], s).is_err());
    assert!(GroupedAdam::new(catch_all(f64::NAN), s).is_err());
    assert!(GroupedAdam::new(catch_all(1.0), AdamSettings { beta2: 1.0, ..s }).is_err());
    assert!(GroupedAdam::new(catch_all(1.0), AdamSettings { eps: 0.0, ..s }).is_err());
}

#[test]
fn frozen_parameters_are_untouched_and_require_grad_survives() {
    let ad = Device::flex().autodiff();
    let mut m = tiny(&ad);
    let frozen = bits(&m.frozen);
    let mut adam = GroupedAdam::new(catch_all(1e-2), AdamSettings::default()).unwrap();
    let x = Tensor::<2>::from_floats([[0.5, -1.0, 2.0]], &ad);
    for _ in 0..3 {
        let y = x.clone().matmul(m.enc.w.val().transpose()) + m.enc.b.val().reshape([1, 2]);
        let y = y.matmul(m.head.w.val().narrow(1, 0, 2).transpose()) * m.frozen.val().reshape([1, 2]);
        let loss = y.powi_scalar(2).sum();
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        m = adam.step(m, grads).unwrap();
        assert!(m.enc.w.val().is_require_grad(), "updated parameters keep require_grad");
        assert!(!m.frozen.val().is_require_grad());
    }
    assert_eq!(bits(&m.frozen), frozen);
    assert_eq!(adam.param_step("frozen"), None, "a frozen parameter gets no state");
    assert_eq!(adam.param_step("enc.w"), Some(3));
    assert_eq!(adam.param_step("head.b"), None, "head.b is not used, so it has no gradient");
    assert_eq!(adam.state_paths().collect::<Vec<_>>(), ["enc.b", "enc.w", "head.w"]);
}

#[test]
fn save_load_continue_is_bit_identical() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("optim.safetensors");
    let groups = vec![ParamGroup::new("enc", ["enc"], 3e-3), ParamGroup::new("rest", [""], 1e-2)];
    let settings = AdamSettings { weight_decay: 1e-3, ..Default::default() };
    let mut adam = GroupedAdam::new(groups.clone(), settings).unwrap();
    let mut m = tiny(&dev);
    for t in 0..2 {
        let g = grads_for(&m, t, &dev);
        m = adam.step(m, g).unwrap();
    }
    adam.set_lr("enc", 0.1 + 0.2).unwrap(); // not a short decimal
    adam.save(&path).unwrap();
    let mut loaded = GroupedAdam::load(&path, &groups).unwrap();
    loaded.check_config(&groups, &settings).unwrap();
    assert_eq!(loaded, adam);
    assert_eq!(loaded.lr("enc").map(f64::to_bits), Some((0.1f64 + 0.2).to_bits()));

    let mut m2 = m.clone();
    for t in 2..5 {
        let g = grads_for(&m, t, &dev);
        m = adam.step(m, g).unwrap();
        let g2 = grads_for(&m2, t, &dev);
        m2 = loaded.step(m2, g2).unwrap();
    }
    assert_eq!(all_bits(&m), all_bits(&m2));
    assert_eq!(adam.state_dict(), loaded.state_dict());

    // The config check refuses other groups or settings.
    let other = vec![ParamGroup::new("all", [""], 1e-2)];
    assert!(matches!(GroupedAdam::load(&path, &other), Err(TrainError::File(FileError::Format { .. }))));
    assert!(loaded.check_config(&groups, &AdamSettings::default()).is_err());
    assert_eq!(loaded.lrs(), vec![("enc".to_string(), 0.1 + 0.2), ("rest".to_string(), 1e-2)]);
}

#[derive(Module, Debug)]
struct Other {
    enc: Block,
    tail: Block,
}

#[test]
fn a_state_for_another_module_is_refused_naming_the_path() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("optim.safetensors");
    let mut adam = GroupedAdam::new(catch_all(1e-2), AdamSettings::default()).unwrap();
    let m = tiny(&dev);
    let g = grads_for(&m, 0, &dev);
    adam.step(m, g).unwrap();
    adam.save(&path).unwrap();

    // Other parameter names.
    let mut loaded = GroupedAdam::read(&path).unwrap();
    let other = Other { enc: block(0.1, &dev), tail: block(0.2, &dev) };
    let mut g = GradientsParams::new();
    g.register::<2>(other.tail.w.id, Tensor::ones([2, 3], &dev));
    let err = loaded.step(other, g).unwrap_err().to_string();
    assert!(err.contains("head.w") && err.contains("tail.w") && err.contains("frozen"), "{err}");

    // Same names, another shape.
    let mut loaded = GroupedAdam::read(&path).unwrap();
    let mut m = tiny(&dev);
    m.head.w = param(&[0.0; 8], [2, 4], &dev);
    let mut g = GradientsParams::new();
    g.register::<2>(m.head.w.id, Tensor::ones([2, 4], &dev));
    let err = loaded.step(m, g).unwrap_err().to_string();
    assert!(err.contains("head.w") && err.contains("[2, 3]") && err.contains("[2, 4]"), "{err}");

    // A gradient of the wrong shape.
    let m = tiny(&dev);
    let mut g = GradientsParams::new();
    g.register::<2>(m.enc.w.id, Tensor::ones([3, 2], &dev));
    let err = GroupedAdam::new(catch_all(1.0), AdamSettings::default()).unwrap().check(&m, &g).unwrap_err();
    assert!(err.to_string().contains("enc.w"), "{err}");
}

#[test]
fn damaged_or_foreign_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.safetensors");
    std::fs::write(&path, b"not a safetensors file").unwrap();
    assert!(matches!(GroupedAdam::read(&path), Err(TrainError::File(FileError::Format { .. }))));
    // A weights file (no optimiser metadata).
    let dev = Device::flex();
    let mut store = SafetensorsStore::from_bytes(None);
    tiny(&dev).save_into(&mut store).unwrap();
    std::fs::write(&path, store.get_bytes().unwrap()).unwrap();
    let err = GroupedAdam::read(&path).unwrap_err().to_string();
    assert!(err.contains("magvlaq.optim"), "{err}");
    assert!(matches!(GroupedAdam::read(&dir.path().join("missing")), Err(TrainError::File(FileError::Io { .. }))));
}

#[test]
fn parameter_paths_are_the_store_keys() {
    let dev = Device::flex();
    let m = Nested {
        blocks: vec![block(0.1, &dev), block(0.2, &dev)],
        proj: LinearConfig::new(3, 2).init(&dev),
        extra: Some(block(0.3, &dev)),
        none: None,
        scale: param(&[1.0], [1], &dev),
    };
    let mut ours: Vec<String> = param_paths(&m).into_iter().map(|p| p.path).collect();
    ours.sort();
    let mut collected: Vec<String> = m.collect(None, None, false).into_iter().map(|t| t.name).collect();
    collected.sort();
    let mut store = SafetensorsStore::from_bytes(None);
    m.save_into(&mut store).unwrap();
    let mut keys = store.keys().unwrap();
    keys.sort();
    assert_eq!(ours, collected);
    assert_eq!(ours, keys);
    assert!(ours.contains(&"blocks.1.w".to_string()) && ours.contains(&"proj.bias".to_string()), "{ours:?}");
    assert!(ours.contains(&"extra.b".to_string()));
    let info = param_paths(&m);
    assert_eq!(info.iter().find(|p| p.path == "proj.weight").map(|p| p.shape.clone()), Some(vec![3, 2]));
}

#[test]
fn clipping_by_hand() {
    let dev = Device::flex();
    let m = tiny(&dev);
    let make = || {
        let mut g = GradientsParams::new();
        // Norm sqrt(3^2 + 4^2 + 12^2) = 13.
        g.register::<1>(m.enc.b.id, Tensor::from_floats([3.0, 4.0], &dev));
        g.register::<1>(m.head.b.id, Tensor::from_floats([0.0, 12.0], &dev));
        g
    };
    let mut g = make();
    let norm = clip_grad_norm(&m, &mut g, 6.5).unwrap();
    assert!((norm - 13.0).abs() < 1e-12);
    let coef = 6.5 / (13.0 + 1e-6);
    let eb = g.get::<1>(m.enc.b.id).unwrap().into_data().try_to_vec::<f32>().unwrap();
    let hb = g.get::<1>(m.head.b.id).unwrap().into_data().try_to_vec::<f32>().unwrap();
    for (got, want) in eb.iter().chain(&hb).zip([3.0, 4.0, 0.0, 12.0]) {
        assert!((f64::from(*got) - want * coef).abs() < 1e-6, "{got} vs {}", want * coef);
    }
    // Below the bound nothing changes.
    let mut g = make();
    assert!((clip_grad_norm(&m, &mut g, 20.0).unwrap() - 13.0).abs() < 1e-12);
    let eb = g.get::<1>(m.enc.b.id).unwrap().into_data().try_to_vec::<f32>().unwrap();
    assert_eq!(eb, vec![3.0, 4.0]);
    assert!(clip_grad_norm(&m, &mut make(), 0.0).is_err());
    assert!(clip_grad_norm(&m, &mut make(), f64::INFINITY).is_err());
    // No gradients: norm 0.
    assert_eq!(clip_grad_norm(&m, &mut GradientsParams::new(), 1.0).unwrap(), 0.0);
}

#[test]
fn plateau_reduces_after_patience_plus_one_bad_epochs() {
    let mut adam = GroupedAdam::new(
        vec![ParamGroup::new("a", ["a"], 1e-4), ParamGroup::new("b", [""], 1e-6)],
        AdamSettings::default(),
    )
    .unwrap();
    let mut plateau = ReduceLrOnPlateau::new(0.5, 3).unwrap();
    // Epoch 1 sets the best; epochs 2..=5 do not improve (0.50001 is within the 1e-4
    // relative threshold); the 4th bad epoch (patience 3 + 1) reduces.
    let metrics = [0.5, 0.5, 0.49, 0.50001, 0.5];
    let reduced: Vec<bool> = metrics.iter().map(|&x| plateau.step_adam(x, &mut adam).unwrap()).collect();
    assert_eq!(reduced, [false, false, false, false, true]);
    assert_eq!(adam.lr("a"), Some(5e-5));
    assert_eq!(adam.lr("b"), Some(5e-7));
    assert_eq!(plateau.num_bad_epochs(), 0);
    assert_eq!(plateau.best(), 0.5);
    // Counting restarts after a reduction.
    let again: Vec<bool> = (0..4).map(|_| plateau.step(0.4)).collect();
    assert_eq!(again, [false, false, false, true]);

    // Improving every epoch never reduces.
    let mut p = ReduceLrOnPlateau::new(0.5, 3).unwrap();
    assert!((0..20).all(|i| !p.step(0.1 + 0.01 * f64::from(i))));
    // NaN counts as no improvement.
    let mut p = ReduceLrOnPlateau::with_settings(PlateauSettings { patience: 0, ..Default::default() }).unwrap();
    assert!(!p.step(0.3));
    assert!(p.step(f64::NAN));
}

#[test]
fn plateau_cooldown_min_lr_mode_min_and_serde() {
    let cfg = PlateauSettings { patience: 0, cooldown: 2, min_lr: 3e-5, ..Default::default() };
    let mut p = ReduceLrOnPlateau::with_settings(cfg).unwrap();
    let mut adam = GroupedAdam::new(catch_all(1e-4), AdamSettings::default()).unwrap();
    let fired: Vec<bool> = [1.0, 0.9, 0.9, 0.9, 0.9].iter().map(|&x| p.step_adam(x, &mut adam).unwrap()).collect();
    // Reduce at epoch 2, cooldown hides epochs 3 and 4, reduce again at 5.
    assert_eq!(fired, [false, true, false, false, true]);
    assert_eq!(adam.lr("all"), Some(3e-5), "1e-4 -> 5e-5 -> max(2.5e-5, min_lr)");
    // At min_lr nothing changes any more.
    assert!(!p.apply(&mut adam).unwrap());

    let mut m =
        ReduceLrOnPlateau::with_settings(PlateauSettings { mode: PlateauMode::Min, patience: 1, ..Default::default() })
            .unwrap();
    let fired: Vec<bool> = [1.0, 0.5, 0.6, 0.7].iter().map(|&x| m.step(x)).collect();
    assert_eq!(fired, [false, false, false, true]);

    // A fresh scheduler (best = -inf) and a used one round-trip exactly through JSON.
    for s in [ReduceLrOnPlateau::new(0.5, 3).unwrap(), p] {
        let json = serde_json::to_string(&s).unwrap();
        let back: ReduceLrOnPlateau = serde_json::from_str(&json).unwrap();
        assert_eq!(back, s, "{json}");
        assert_eq!(back.best().to_bits(), s.best().to_bits());
    }
    assert!(ReduceLrOnPlateau::with_settings(PlateauSettings { factor: 1.0, ..Default::default() }).is_err());
    let cfg: PlateauSettings = toml::from_str("patience = 5\nmode = \"min\"").unwrap();
    assert_eq!((cfg.patience, cfg.mode, cfg.factor), (5, PlateauMode::Min, 0.5));
}

/// The head of a model saved before the aggregator enum: its VLAQ at `head.vlaq`.
#[derive(Module, Debug)]
struct OldHead {
    vlaq: Block,
}

#[derive(Module, Debug)]
struct OldModel {
    head: OldHead,
}

/// Today's head: the aggregator is an enum module (`head.aggregator.Vlaq`).
#[derive(Module, Debug)]
enum Aggregator {
    Vlaq(Block),
}

#[derive(Module, Debug)]
struct NewHead {
    aggregator: Aggregator,
}

#[derive(Module, Debug)]
struct NewModel {
    head: NewHead,
}

fn block_grads(b: &Block, t: usize, dev: &Device) -> GradientsParams {
    let mut g = GradientsParams::new();
    g.register::<2>(b.w.id, Tensor::from_data(TensorData::new(grad_values(6, t, 0.0), [2, 3]), dev));
    g.register::<1>(b.b.id, Tensor::from_data(TensorData::new(grad_values(2, t, 1.0), [2]), dev));
    g
}

/// An optimiser state saved under the old names (`head.vlaq.*`) resumes a model that
/// names the same parameters `head.aggregator.Vlaq.*`, bit for bit.
#[test]
fn a_state_with_the_old_aggregator_names_resumes_the_new_model() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("optim.safetensors");
    let groups = vec![ParamGroup::new("head", ["head"], 1e-2)];
    let mut adam = GroupedAdam::new(groups.clone(), AdamSettings::default()).unwrap();
    let mut old = OldModel { head: OldHead { vlaq: block(0.4, &dev) } };
    for t in 0..2 {
        let g = block_grads(&old.head.vlaq, t, &dev);
        old = adam.step(old, g).unwrap();
    }
    adam.save(&path).unwrap();
    assert!(param_paths(&old).iter().all(|p| p.path.starts_with("head.vlaq.")));
    let mut loaded = GroupedAdam::load(&path, &groups).unwrap();
    let mut new = NewModel { head: NewHead { aggregator: Aggregator::Vlaq(old.head.vlaq.clone()) } };
    assert!(param_paths(&new).iter().all(|p| p.path.starts_with("head.aggregator.Vlaq.")));
    for t in 2..5 {
        let g = block_grads(&old.head.vlaq, t, &dev);
        old = adam.step(old, g).unwrap();
        let Aggregator::Vlaq(b) = &new.head.aggregator;
        let g = block_grads(b, t, &dev);
        new = loaded.step(new, g).unwrap();
    }
    let Aggregator::Vlaq(b) = &new.head.aggregator;
    assert_eq!([bits(&old.head.vlaq.w), bits(&old.head.vlaq.b)], [bits(&b.w), bits(&b.b)]);
}
