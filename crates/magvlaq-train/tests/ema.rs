//! The weight average: hand-computed folds, only the trained paths, apply keeps the
//! autodiff state, bit-exact save / load, refusing another decay or a foreign file.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_train::optim::WeightEma;

#[derive(Module, Debug)]
struct Pair {
    enc: Param<Tensor<1>>,
    head: Param<Tensor<2>>,
}

fn pair(enc: &[f32], head: &[f32], dev: &Device) -> Pair {
    Pair {
        enc: Param::from_tensor(Tensor::from_data(TensorData::new(enc.to_vec(), [2]), dev)),
        head: Param::from_tensor(Tensor::from_data(TensorData::new(head.to_vec(), [2, 2]), dev)),
    }
}

fn vals<const D: usize>(p: &Param<Tensor<D>>) -> Vec<f32> {
    p.val().into_data().try_to_vec::<f32>().unwrap()
}

const ONLY_HEAD: fn(&str) -> bool = |p| p == "head";

#[test]
fn folds_match_the_hand_computed_average_of_the_trained_paths() {
    let dev = Device::flex();
    let mut ema = WeightEma::new(0.5).unwrap();
    // Head values 1, 3, 7 (every entry): avg = 1 -> 0.5 * 1 + 0.5 * 3 = 2 -> 0.5 * 2 + 0.5 * 7 = 4.5.
    for v in [1.0, 3.0, 7.0] {
        ema.update(&pair(&[v, v], &[v, -v, 2.0 * v, 0.0], &dev), ONLY_HEAD).unwrap();
    }
    assert_eq!(ema.updates(), 3);
    assert_eq!(ema.paths().collect::<Vec<_>>(), ["head"]);
    let applied = ema.apply(pair(&[10.0, 20.0], &[0.0; 4], &dev)).unwrap();
    assert_eq!(vals(&applied.head), [4.5, -4.5, 9.0, 0.0]);
    assert_eq!(vals(&applied.enc), [10.0, 20.0], "a path the optimiser does not train is left alone");
}

#[test]
fn apply_keeps_the_autodiff_state_and_refuses_another_shape() {
    let dev = Device::flex().autodiff();
    let mut ema = WeightEma::new(0.9).unwrap();
    let m = pair(&[1.0, 2.0], &[1.0, 2.0, 3.0, 4.0], &dev);
    ema.update(&m, |_| true).unwrap();
    let applied = ema.apply(m).unwrap();
    assert!(applied.head.val().is_require_grad(), "an averaged parameter still trains");
    #[derive(Module, Debug)]
    struct Other {
        head: Param<Tensor<1>>,
    }
    let other = Other { head: Param::from_tensor(Tensor::from_data(TensorData::new(vec![1.0f32; 3], [3]), &dev)) };
    let err = ema.apply(other).expect_err("shape [3] against an average of [2, 2]");
    assert!(err.to_string().contains("head"), "{err}");
}

#[test]
fn save_and_load_are_bit_exact_and_checked() {
    let dev = Device::flex();
    let mut ema = WeightEma::new(0.97).unwrap();
    for i in 0..4 {
        let x = (i as f32 * 0.37).sin();
        ema.update(&pair(&[x, -x], &[x, x * x, 1.0 / (2.0 + x), -0.1], &dev), |_| true).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ema.safetensors");
    ema.save(&path).unwrap();
    let back = WeightEma::load(&path, 0.97).unwrap();
    assert_eq!(back, ema);
    let err = WeightEma::load(&path, 0.99).expect_err("another decay");
    assert!(err.to_string().contains("decay") && err.to_string().contains("ema.safetensors"), "{err}");
    std::fs::write(&path, b"not a weight average").unwrap();
    let err = WeightEma::load(&path, 0.97).expect_err("foreign file");
    assert!(err.to_string().contains("ema.safetensors"), "{err}");
    assert!(WeightEma::new(1.0).is_err() && WeightEma::new(0.0).is_err());
}
