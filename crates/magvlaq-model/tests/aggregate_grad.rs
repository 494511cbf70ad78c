//! Finite-difference checks: gradients reach alpha, the ODE weights and the queries
//! through ODE fusion -> DeltaQ -> VLAQ.

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::{DeltaQ, DeltaQConfig, Vlaq, VlaqConfig};
use magvlaq_model::fusion::{OdeFusion, OdeFusionConfig};
use magvlaq_model::init::SeededRng;

const C: usize = 6;
const S: usize = 3;
const D: usize = 4;
const ALPHA: f32 = 2.0;

struct Parts {
    fusion: OdeFusion,
    dq: DeltaQ,
    vlaq: Vlaq,
}

fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SeededRng::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

fn parts(dev: &Device) -> Parts {
    let fusion = OdeFusion::new(
        &OdeFusionConfig {
            dim: C,
            image_dims: vec![C, C],
            lidar_dims: vec![C, C],
            detach_state: false,
            ..Default::default()
        },
        1,
        dev,
    )
    .unwrap();
    let mut dq = DeltaQ::new(
        &DeltaQConfig { state_dim: C, rank: 5, max_ratio: 0.0, bias_scale: 1.0, ..Default::default() },
        S,
        D,
        2,
        dev,
    )
    .unwrap();
    dq.alpha = Param::from_tensor(Tensor::from_floats([ALPHA], dev));
    let vlaq = Vlaq::new(
        &VlaqConfig {
            n_queries: S,
            query_dim: D,
            token_dim: C,
            out_dim: 5,
            dropout: 0.0,
            intra_norm: true,
            ..Default::default()
        },
        3,
        dev,
    )
    .unwrap();
    Parts { fusion, dq, vlaq }
}

/// A scalar loss of the whole ground path.
fn loss(p: &Parts, dev: &Device) -> Tensor<1> {
    let t2 = |seed: u64| Tensor::<2>::from_data(TensorData::new(rand_vec(2 * C, seed), [2, C]), dev);
    let img = [t2(10), t2(11)];
    let pts = [t2(12), t2(13)];
    let e = p.fusion.forward(Some(&img), Some(&pts)).unwrap();
    let shift = p.dq.forward(e, p.vlaq.queries());
    let tokens = Tensor::<3>::from_data(TensorData::new(rand_vec(2 * 7 * C, 14), [2, 7, C]), dev);
    let desc = p.vlaq.forward(tokens, None, Some(shift)).unwrap();
    let w = Tensor::<2>::from_data(TensorData::new(rand_vec(2 * 5, 15), [2, 5]), dev);
    (desc * w).sum()
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_data().try_to_vec::<f32>().unwrap()[0])
}

fn bump2(p: &Param<Tensor<2>>, idx: [usize; 2], h: f32) -> Param<Tensor<2>> {
    let t = p.val().detach();
    let [_, cols] = t.dims();
    let mut v = t.clone().into_data().try_to_vec::<f32>().unwrap();
    v[idx[0] * cols + idx[1]] += h;
    Param::from_tensor(Tensor::from_data(TensorData::new(v, t.dims()), &t.device()))
}

/// Central difference with Richardson extrapolation (robust to f32 noise).
fn fd(mut f: impl FnMut(f32) -> f64, h: f32) -> f64 {
    let d1 = (f(h) - f(-h)) / (2.0 * f64::from(h));
    let d2 = (f(h / 2.0) - f(-h / 2.0)) / f64::from(h);
    (4.0 * d2 - d1) / 3.0
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 5e-3 * b.abs().max(a.abs()) + 1e-6, "{what}: autodiff {a} vs finite difference {b}");
}

#[test]
fn gradients_reach_alpha_ode_weights_and_queries() {
    let dev = Device::flex().autodiff();
    let p = parts(&dev);
    let grads = loss(&p, &dev).backward();
    let g_alpha = scalar(p.dq.alpha.val().grad(&grads).expect("alpha gets a gradient"));
    let g_ode = p.fusion.blocks[1].func.weight.val().grad(&grads).expect("ODE weights get a gradient");
    let g_q = p.vlaq.q_k.val().grad(&grads).expect("queries get a gradient");
    let g_ode = f64::from(g_ode.into_data().try_to_vec::<f32>().unwrap()[2 * C + 1]);
    let g_q = f64::from(g_q.into_data().try_to_vec::<f32>().unwrap()[D + 2]);

    let plain = Device::flex();
    let h = 1e-2;
    let fd_alpha = fd(
        |d| {
            let mut q = parts(&plain);
            q.dq.alpha = Param::from_tensor(Tensor::from_floats([ALPHA + d], &plain));
            scalar(loss(&q, &plain))
        },
        h,
    );
    close(g_alpha, fd_alpha, "alpha");
    let fd_ode = fd(
        |d| {
            let mut q = parts(&plain);
            q.fusion.blocks[1].func.weight = bump2(&q.fusion.blocks[1].func.weight, [2, 1], d);
            scalar(loss(&q, &plain))
        },
        h,
    );
    close(g_ode, fd_ode, "ODE weight");
    let fd_q = fd(
        |d| {
            let mut q = parts(&plain);
            q.vlaq.q_k = bump2(&q.vlaq.q_k, [1, 2], d);
            scalar(loss(&q, &plain))
        },
        h,
    );
    close(g_q, fd_q, "query");
}

#[test]
fn detached_state_stops_gradients_at_the_fusion() {
    let dev = Device::flex().autodiff();
    let mut p = parts(&dev);
    p.fusion.detach_state = true;
    let grads = loss(&p, &dev).backward();
    assert!(p.fusion.blocks[0].func.weight.val().grad(&grads).is_none(), "the reference detaches e_fuse");
    assert!(p.dq.alpha.val().grad(&grads).is_some());
}
