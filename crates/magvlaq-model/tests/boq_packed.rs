//! BoQ's encoder layer on the packed real tokens against burn's masked
//! `TransformerEncoderLayer`: outputs at the real tokens and the gradients of the input and
//! of every weight agree, with padding in the middle of a sample, samples of different
//! lengths and an empty sample; padding slots come back as zeros.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use magvlaq_model::aggregate::boq_encoder::{encoder_layer, Packing};
use magvlaq_model::aggregate::{Boq, BoqConfig};
use magvlaq_model::init::SeededRng;

const B: usize = 4;
const N: usize = 9;
const D: usize = 128;
const TOL: f32 = 2e-4;

/// Sample 0 all real, sample 1 with holes, sample 2 empty, sample 3 a prefix of 4.
fn real() -> Vec<bool> {
    let holes = [0, 2, 3, 5, 8];
    (0..B * N)
        .map(|i| {
            let (s, j) = (i / N, i % N);
            match s {
                0 => true,
                1 => holes.contains(&j),
                2 => false,
                _ => j < 4,
            }
        })
        .collect()
}

fn rand(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SeededRng::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

fn values<const K: usize>(t: Tensor<K>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= TOL * scale, "{what}[{i}]: {x} vs {y}");
    }
}

/// Every float parameter's gradient, in visiting order.
struct Grads<'a> {
    grads: &'a burn::tensor::Gradients,
    out: Vec<Vec<f32>>,
}

impl ModuleVisitor for Grads<'_> {
    fn visit_float<const K: usize>(&mut self, param: &Param<Tensor<K>>) {
        if let Some(g) = param.val().grad(self.grads) {
            self.out.push(values(g));
        }
    }
}

fn inputs(dev: &Device) -> (Tensor<3>, Tensor<2>, Tensor<3>) {
    let x = Tensor::<3>::from_data(TensorData::new(rand(B * N * D, 3), [B, N, D]), dev);
    let mask: Vec<f32> = real().iter().map(|&r| if r { 1.0 } else { 0.0 }).collect();
    let mask = Tensor::<2>::from_data(TensorData::new(mask.clone(), [B, N]), dev);
    // The loss weights: zero at padding slots (whose outputs differ by design).
    let w: Vec<f32> = rand(B * N * D, 4)
        .into_iter()
        .enumerate()
        .map(|(i, v)| if real()[i / D] && i / D / N != 2 { v } else { 0.0 })
        .collect();
    (x, mask, Tensor::<3>::from_data(TensorData::new(w, [B, N, D]), dev))
}

#[test]
fn packed_layer_equals_burns_masked_layer_forward_and_backward() {
    let dev = Device::flex().autodiff();
    let cfg = BoqConfig { token_dim: D, dim: D, n_queries: 3, n_blocks: 1, row_dim: 2 };
    let boq = Boq::new(&cfg, 7, &dev).unwrap();
    let layer = &boq.blocks[0].encoder.layers[0];
    let (x, mask, w) = inputs(&dev);
    let packing = Packing::new(B, N, Some(&mask), &dev).unwrap();
    assert_eq!(packing.packed(), N + 5 + 4);

    // burn's layer, padding masked as keys.
    let xr = x.clone().require_grad();
    let pad: Tensor<2, Bool> = mask.clone().lower_elem(0.5);
    let want = layer.forward(xr.clone(), Some(pad), None);
    let grads_want = (want.clone() * w.clone()).sum().backward();
    let mut gw = Grads { grads: &grads_want, out: Vec::new() };
    layer.visit(&mut gw);

    // Packed.
    let xp = x.clone().require_grad();
    let got = packing.unpack(encoder_layer(layer, packing.pack(xp.clone()), &packing));
    let grads_got = (got.clone() * w.clone()).sum().backward();
    let mut gg = Grads { grads: &grads_got, out: Vec::new() };
    layer.visit(&mut gg);

    let (want, got) = (values(want), values(got));
    let real = real();
    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
        let slot = i / D;
        if !real[slot] {
            assert_eq!(*a, 0.0, "padding slot {slot} is not zero");
        } else if slot / N != 2 {
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            assert!((a - b).abs() <= TOL * scale, "output {i}: {a} vs {b}");
        }
    }
    close(&values(xp.grad(&grads_got).unwrap()), &values(xr.grad(&grads_want).unwrap()), "d input");
    assert_eq!(gg.out.len(), gw.out.len());
    assert!(gg.out.len() >= 12, "every weight and bias of the layer has a gradient ({})", gg.out.len());
    for (k, (a, b)) in gg.out.iter().zip(&gw.out).enumerate() {
        close(a, b, &format!("d parameter {k}"));
    }
}

#[test]
fn untracked_path_equals_tracked_and_descriptors_ignore_padding() {
    let cfg = BoqConfig { token_dim: D, dim: D, n_queries: 3, n_blocks: 2, row_dim: 2 };
    let plain = Device::flex();
    let boq = Boq::new(&cfg, 7, &plain).unwrap();
    let (x, mask, _) = inputs(&plain);
    // Inference (the fused kernel) against the autodiff path of the same weights.
    let ad = Device::flex().autodiff();
    let boq_ad = Boq::new(&cfg, 7, &ad).unwrap();
    let (x_ad, mask_ad, _) = inputs(&ad);
    let a = values(boq.forward(x.clone(), Some(mask.clone())).unwrap());
    let b = values(boq_ad.forward(x_ad.require_grad(), Some(mask_ad)).unwrap());
    close(&a, &b, "descriptor, inference vs training path");
    // Sample 1 alone, its real tokens only, gives sample 1's descriptor.
    let idx: Vec<i64> = vec![0, 2, 3, 5, 8];
    let only =
        x.narrow(0, 1, 1).select(1, Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(idx, [5]), &plain));
    let alone = values(boq.forward(only, None).unwrap());
    let dim = D * cfg.row_dim;
    close(&alone, &a[dim..2 * dim], "sample 1 alone vs padded");
    assert!(Packing::new(B, N + 1, Some(&mask), &plain).is_err(), "a mask of another shape is refused");
}
