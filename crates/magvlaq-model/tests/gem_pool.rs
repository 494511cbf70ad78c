//! The fused GeM power mean against burn's chain of operations (the formula it replaces):
//! values, the gradients to the tokens and to p, with weighted and padded tokens, some
//! below the clamp's floor; and the inference path (no autodiff) to the same values.

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::init::SeededRng;
use magvlaq_model::kernels::gem_pool::gem_power_mean;
use magvlaq_model::ops::masked_mean_tokens;

const B: usize = 3;
const N: usize = 37;
const C: usize = 21;
const EPS: f64 = 1e-6;
const P: f32 = 2.7;

/// burn's operations: mean_w(max(x, eps)^p). x: [B, N, C], w: [B, N] -> [B, C]
fn reference(x: Tensor<3>, p: Tensor<1>, w: Option<Tensor<2>>) -> Tensor<2> {
    let powered = x.clamp_min(EPS).log().mul(p.reshape([1, 1, 1])).exp();
    masked_mean_tokens(powered, w)
}

fn inputs(dev: &Device) -> (Tensor<3>, Tensor<1>, Tensor<2>) {
    let mut rng = SeededRng::new(4);
    // Mostly positive (GeM follows a ReLU or LayerNorm), a fifth below the floor.
    let x: Vec<f32> = (0..B * N * C).map(|_| (rng.normal() as f32 + 0.8).max(-0.2)).collect();
    // Per-sample weights with padding (0) at the end of all but the first sample.
    let w: Vec<f32> = (0..B * N)
        .map(|i| {
            let (b, n) = (i / N, i % N);
            if n >= N - 5 * b {
                0.0
            } else {
                0.5 + (n % 3) as f32
            }
        })
        .collect();
    (
        Tensor::from_data(TensorData::new(x, [B, N, C]), dev),
        Tensor::from_floats([P], dev),
        Tensor::from_data(TensorData::new(w, [B, N]), dev),
    )
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 values")
}

fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}[{i}]: {x} vs {y}");
    }
}

#[test]
fn fused_power_mean_matches_burn_forward_and_backward() {
    let dev = Device::flex().autodiff();
    for weighted in [true, false] {
        let (x, p, w) = inputs(&dev);
        let w = weighted.then_some(w);
        let (x, p) = (x.require_grad(), p.require_grad());
        // A computed input (not a leaf), as the head's tokens are.
        let fused = gem_power_mean(x.clone().mul_scalar(1.0), p.clone(), w.as_ref(), EPS)
            .expect("flex autodiff takes the fused op");
        let want = reference(x.clone(), p.clone(), w.clone());
        // A loss that weighs each output differently, through a nonlinearity as GeM's
        // 1/p root does.
        let coef = Tensor::<2>::from_data(
            TensorData::new((0..B * C).map(|i| 0.3 + (i % 5) as f32).collect::<Vec<_>>(), [B, C]),
            &dev,
        );
        let g_fused = (fused.clone().sqrt() * coef.clone()).sum().backward();
        let g_want = (want.clone().sqrt() * coef).sum().backward();
        assert_close(&values(fused), &values(want), 2e-5, "pooled");
        let dx = values(x.grad(&g_fused).expect("fused dx"));
        let dx_want = values(x.grad(&g_want).expect("burn dx"));
        assert_close(&dx, &dx_want, 2e-4, "d/dx");
        // Tokens below the floor and padded tokens get no gradient.
        let xs = values(x.clone());
        assert!(xs.iter().zip(&dx).all(|(v, g)| *v > EPS as f32 || *g == 0.0), "gradient below the floor");
        let dp = values(p.grad(&g_fused).expect("fused dp"));
        let dp_want = values(p.grad(&g_want).expect("burn dp"));
        assert_close(&dp, &dp_want, 2e-4, "d/dp");
    }
}

#[test]
fn inference_path_gives_the_same_values() {
    let ad = Device::flex().autodiff();
    let plain = Device::flex();
    let (x, p, w) = inputs(&ad);
    let tracked = values(gem_power_mean(x.clone().require_grad(), p.clone(), Some(&w), EPS).expect("tracked"));
    let (x, p, w) = inputs(&plain);
    let fused = values(gem_power_mean(x.clone(), p.clone(), Some(&w), EPS).expect("plain flex takes the kernel"));
    let want = values(reference(x, p, Some(w)));
    assert_close(&fused, &want, 2e-5, "plain");
    assert_eq!(fused, tracked, "tracked and plain kernels differ");
}

#[test]
fn weights_of_the_wrong_shape_fall_back() {
    let dev = Device::flex();
    let (x, p, _) = inputs(&dev);
    let w = Tensor::<2>::ones([B, N + 1], &dev);
    assert!(gem_power_mean(x, p, Some(&w), EPS).is_none());
}
