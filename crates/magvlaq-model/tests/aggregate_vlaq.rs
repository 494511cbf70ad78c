//! VLAQ, DeltaQ, GeM and the ODE fusion against brute-force loops (f64) and hand values.

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::{DeltaQ, DeltaQConfig, Gem, GemConfig, Vlaq, VlaqConfig};
use magvlaq_model::fusion::{OdeFusion, OdeFusionConfig, OdeSolver};
use magvlaq_model::init::SeededRng;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f64::from).collect()
}

fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
    let mut r = SeededRng::new(seed);
    (0..n).map(|_| r.normal()).collect()
}

fn t3(v: &[f64], s: [usize; 3], d: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), s), d)
}

fn t2(v: &[f64], s: [usize; 2], d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), s), d)
}

/// Brute-force VLAQ residuals: tokens already in query space (no projection).
#[allow(clippy::too_many_arguments)]
fn vlaq_loops(z: &[f64], mask: &[f64], q: &[f64], bias: &[f64], b: usize, n: usize, s: usize, d: usize) -> Vec<f64> {
    let mut out = vec![0.0; b * s * d];
    for bi in 0..b {
        for si in 0..s {
            let qs: Vec<f64> = (0..d).map(|k| q[si * d + k] + bias[(bi * s + si) * d + k]).collect();
            let scores: Vec<f64> = (0..n)
                .map(|ni| (0..d).map(|k| z[(bi * n + ni) * d + k] * qs[k]).sum::<f64>() / (d as f64).sqrt())
                .collect();
            let m = (0..n).filter(|&ni| mask[bi * n + ni] > 0.5).map(|ni| scores[ni]).fold(f64::MIN, f64::max);
            let e: Vec<f64> =
                (0..n).map(|ni| if mask[bi * n + ni] > 0.5 { (scores[ni] - m).exp() } else { 0.0 }).collect();
            let tot: f64 = e.iter().sum();
            for k in 0..d {
                out[(bi * s + si) * d + k] = (0..n).map(|ni| e[ni] / tot * (z[(bi * n + ni) * d + k] - qs[k])).sum();
            }
        }
    }
    out
}

#[test]
fn vlaq_residuals_match_loops_with_mask_and_bias() {
    let dev = Device::flex();
    let (b, n, s, d) = (2, 5, 3, 4);
    let cfg = VlaqConfig {
        n_queries: s,
        query_dim: d,
        token_dim: d,
        out_dim: 6,
        dropout: 0.0,
        intra_norm: true,
        ..Default::default()
    };
    let vlaq = Vlaq::new(&cfg, 1, &dev).unwrap();
    assert!(vlaq.token_proj.is_none(), "token dim == query dim: identity, as the reference");
    let z = rand_vec(b * n * d, 2);
    let bias = rand_vec(b * s * d, 3).iter().map(|x| x * 0.1).collect::<Vec<_>>();
    let mask = vec![1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0];
    let q = values(vlaq.queries());
    let got = values(
        vlaq.residuals(t3(&z, [b, n, d], &dev), Some(t2(&mask, [b, n], &dev)), Some(t3(&bias, [b, s, d], &dev)))
            .unwrap(),
    );
    let want = vlaq_loops(&z, &mask, &q, &bias, b, n, s, d);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-5, "{g} vs {w}");
    }
    // Padding is invisible: sample 0 with its 3 real tokens only gives the same result.
    let z0: Vec<f64> = z[..3 * d].to_vec();
    let only =
        values(vlaq.residuals(t3(&z0, [1, 3, d], &dev), None, Some(t3(&bias[..s * d], [1, s, d], &dev))).unwrap());
    for (g, w) in only.iter().zip(&got[..s * d]) {
        assert!((g - w).abs() < 1e-5);
    }
    // The descriptor is unit length.
    let desc = values(vlaq.forward(t3(&z, [b, n, d], &dev), Some(t2(&mask, [b, n], &dev)), None).unwrap());
    for row in desc.chunks(6) {
        assert!((row.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-5);
    }
}

#[test]
fn vlaq_hand_computed_single_query() {
    // One query q = (1, 0), tokens z1 = (1, 0), z2 = (0, 1), D = 2:
    // scores = (1/sqrt 2, 0); alpha = softmax; v = a1 (z1 - q) + a2 (z2 - q) = (-a2, a2).
    let dev = Device::flex();
    let cfg = VlaqConfig {
        n_queries: 1,
        query_dim: 2,
        token_dim: 2,
        out_dim: 2,
        dropout: 0.0,
        intra_norm: false,
        ..Default::default()
    };
    let mut vlaq = Vlaq::new(&cfg, 0, &dev).unwrap();
    vlaq.q_k = Param::from_tensor(t2(&[1.0, 0.0], [1, 2], &dev));
    let v = values(vlaq.residuals(t3(&[1.0, 0.0, 0.0, 1.0], [1, 2, 2], &dev), None, None).unwrap());
    let e = (1.0f64 / 2f64.sqrt()).exp();
    let a2 = 1.0 / (e + 1.0);
    assert!((v[0] + a2).abs() < 1e-6 && (v[1] - a2).abs() < 1e-6, "{v:?}");
}

#[test]
fn orthogonal_queries_and_shape_errors() {
    let dev = Device::flex();
    let vlaq = Vlaq::new(&VlaqConfig::default(), 4, &dev).unwrap();
    let q = values(vlaq.queries());
    for i in 0..64 {
        for j in 0..64 {
            let dot: f64 = (0..64).map(|k| q[i * 64 + k] * q[j * 64 + k]).sum();
            assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5);
        }
    }
    let bad = vlaq.forward(Tensor::zeros([2, 3, 256], &dev), None, Some(Tensor::zeros([2, 64, 32], &dev)));
    assert!(bad.unwrap_err().to_string().contains("shape"));
    let bad = vlaq.forward(Tensor::zeros([2, 3, 128], &dev), None, None);
    assert!(bad.is_err());
}

#[test]
fn alpha_zero_means_ground_and_aerial_queries_are_identical() {
    let dev = Device::flex();
    let vlaq = Vlaq::new(&VlaqConfig { token_dim: 16, ..Default::default() }, 5, &dev).unwrap();
    let dq = DeltaQ::new(&DeltaQConfig { state_dim: 8, ..Default::default() }, 64, 64, 6, &dev).unwrap();
    let e = t2(&rand_vec(3 * 8, 7), [3, 8], &dev);
    let shift = dq.forward(e, vlaq.queries());
    assert!(values(shift.clone()).iter().all(|v| *v == 0.0));
    let tokens = t3(&rand_vec(3 * 10 * 16, 8), [3, 10, 16], &dev);
    let ground = values(vlaq.forward(tokens.clone(), None, Some(shift)).unwrap());
    let aerial = values(vlaq.forward(tokens, None, None).unwrap());
    assert_eq!(ground, aerial);
}

#[test]
fn the_clamp_holds_and_small_shifts_pass() {
    let dev = Device::flex();
    let vlaq = Vlaq::new(&VlaqConfig::default(), 5, &dev).unwrap();
    let mut dq = DeltaQ::new(&DeltaQConfig { state_dim: 8, ..Default::default() }, 64, 64, 6, &dev).unwrap();
    let qk_norm = values(vlaq.queries()).iter().map(|x| x * x).sum::<f64>().sqrt();
    let e = t2(&rand_vec(4 * 8, 9), [4, 8], &dev);
    for alpha in [1e-4f32, 1.0, 100.0] {
        dq.alpha = Param::from_tensor(Tensor::from_floats([alpha], &dev));
        let raw = values(dq.raw(e.clone()));
        let got = values(dq.forward(e.clone(), vlaq.queries()));
        for (r, g) in raw.chunks(4096).zip(got.chunks(4096)) {
            let rn = r.iter().map(|x| x * x).sum::<f64>().sqrt() * 0.1;
            let gn = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            let cap = 0.2 * qk_norm;
            assert!(gn <= cap * (1.0 + 1e-5), "alpha {alpha}: {gn} > {cap}");
            if rn < cap {
                assert!((gn - rn).abs() <= 1e-5 * rn.max(1e-12), "an under-cap shift is only scaled by 0.1");
            } else {
                assert!((gn - cap).abs() < 1e-4 * cap, "an over-cap shift lands on the cap");
            }
        }
    }
    // NaN in the state never reaches the queries.
    dq.alpha = Param::from_tensor(Tensor::from_floats([1.0f32], &dev));
    let nan = t2(&[f64::NAN; 8], [1, 8], &dev);
    assert!(values(dq.forward(nan, vlaq.queries())).iter().all(|v| v.is_finite()));
}

#[test]
fn gem_matches_its_formula() {
    let dev = Device::flex();
    let gem = Gem::new(&GemConfig { token_dim: 3, out_dim: 2, p: 3.0, mlp: false }, 1, &dev).unwrap();
    let x = [1.0, 2.0, -1.0, 3.0, 0.5, 2.0];
    let pooled = values(gem.pool(t3(&x, [1, 2, 3], &dev), None));
    // channel 0: ((1 + 27) / 2)^(1/3); channel 2: clamp(-1) -> 1e-6, ((1e-18 + 8) / 2)^(1/3).
    let want = [(14.0f64).cbrt(), ((8.0 + 0.125) / 2.0f64).cbrt(), ((1e-18 + 8.0) / 2.0f64).cbrt()];
    for (g, w) in pooled.iter().zip(want) {
        assert!((g - w).abs() < 1e-4, "{g} vs {w}");
    }
    let masked = values(gem.pool(t3(&x, [1, 2, 3], &dev), Some(t2(&[1.0, 0.0], [1, 2], &dev))));
    assert!((masked[0] - 1.0).abs() < 1e-5 && (masked[1] - 2.0).abs() < 1e-4);
}

/// The official MLP projection, by hand from the module's own weights: pooled g ->
/// h = W1 g + b1 -> LayerNorm (eps 1e-5, gamma 1, beta 0) -> ReLU -> W2 h + b2 -> L2.
#[test]
fn gem_mlp_matches_linear_layernorm_relu_linear() {
    let dev = Device::flex();
    let gem = Gem::new(&GemConfig { token_dim: 3, out_dim: 4, p: 3.0, mlp: true }, 5, &dev).unwrap();
    let plain = Gem::new(&GemConfig { token_dim: 3, out_dim: 4, p: 3.0, mlp: false }, 5, &dev).unwrap();
    assert!(plain.mlp.is_none() && gem.mlp.is_some());
    let x = [1.0, 2.0, -1.0, 3.0, 0.5, 2.0];
    let g = values(gem.pool(t3(&x, [1, 2, 3], &dev), None));
    let mat = |l: &burn::nn::Linear| -> (Vec<f64>, Vec<f64>, usize) {
        let [_, o] = l.weight.val().dims();
        let w = values(l.weight.val());
        let b = l.bias.as_ref().map(|b| values(b.val())).unwrap();
        (w, b, o)
    };
    // burn's Linear is x W with W [in, out].
    let apply = |(w, b, o): &(Vec<f64>, Vec<f64>, usize), x: &[f64]| -> Vec<f64> {
        (0..*o).map(|j| b[j] + x.iter().enumerate().map(|(i, xi)| xi * w[i * o + j]).sum::<f64>()).collect()
    };
    let h = apply(&mat(&gem.proj), &g);
    let mean = h.iter().sum::<f64>() / h.len() as f64;
    let var = h.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / h.len() as f64;
    let h: Vec<f64> = h.iter().map(|v| ((v - mean) / (var + 1e-5).sqrt()).max(0.0)).collect();
    let y = apply(&mat(&gem.mlp.as_ref().unwrap().out), &h);
    let n = y.iter().map(|v| v * v).sum::<f64>().sqrt();
    let got = values(gem.forward(t3(&x, [1, 2, 3], &dev), None));
    for (a, b) in got.iter().zip(&y) {
        assert!((a - b / n).abs() < 1e-5, "{a} vs {}", b / n);
    }
    // The same seed draws the same first layer with or without the MLP.
    assert_eq!(values(gem.proj.weight.val()), values(plain.proj.weight.val()));
}

/// e = fusion of per-scale summaries, by loops: gamma = 0; for l = L..1: gamma = Euler(gamma + m_l).
#[test]
fn ode_fusion_matches_euler_loops() {
    let dev = Device::flex();
    let c = 4;
    let cfg = OdeFusionConfig {
        dim: c,
        image_dims: vec![c, 6],
        lidar_dims: vec![c, c],
        solver: OdeSolver::Euler,
        step: 0.1,
        detach_state: true,
    };
    let fusion = OdeFusion::new(&cfg, 3, &dev).unwrap();
    let img = [rand_vec(c, 1), rand_vec(6, 2)];
    let pts = [rand_vec(c, 3), rand_vec(c, 4)];
    let e = values(
        fusion
            .forward(
                Some(&[t2(&img[0], [1, c], &dev), t2(&img[1], [1, 6], &dev)]),
                Some(&[t2(&pts[0], [1, c], &dev), t2(&pts[1], [1, c], &dev)]),
            )
            .unwrap(),
    );
    let lin = |l: &burn::nn::Linear, x: &[f64]| -> Vec<f64> {
        let w = values(l.weight.val());
        let bias = values(l.bias.as_ref().unwrap().val());
        let (din, dout) = (x.len(), bias.len());
        (0..dout).map(|o| bias[o] + (0..din).map(|i| x[i] * w[i * dout + o]).sum::<f64>()).collect()
    };
    let mut gamma = vec![0.0; c];
    for l in (0..2).rev() {
        let hi = match &fusion.image_proj[l] {
            Some(p) => lin(p, &img[l]),
            None => img[l].clone(),
        };
        let mut x: Vec<f64> = (0..c).map(|k| gamma[k] + hi[k] + pts[l][k]).collect();
        for _ in 0..10 {
            let dx: Vec<f64> = lin(&fusion.blocks[l].func, &x).into_iter().map(|v| v.max(0.0)).collect();
            x = x.iter().zip(&dx).map(|(a, b)| a + 0.1 * b).collect();
        }
        gamma = x;
    }
    for (g, w) in e.iter().zip(&gamma) {
        assert!((g - w).abs() < 1e-4, "{g} vs {w}");
    }
    // RK4 of dx/dt = relu(Wx + b) differs from Euler but agrees with a fine Euler.
    let rk = OdeFusion::new(&OdeFusionConfig { solver: OdeSolver::Rk4, ..cfg.clone() }, 3, &dev).unwrap();
    let fine = OdeFusion::new(&OdeFusionConfig { step: 0.001, ..cfg.clone() }, 3, &dev).unwrap();
    let args = || {
        (
            vec![t2(&img[0], [1, c], &dev), t2(&img[1], [1, 6], &dev)],
            vec![t2(&pts[0], [1, c], &dev), t2(&pts[1], [1, c], &dev)],
        )
    };
    let (a, b) = args();
    let e_rk = values(rk.forward(Some(&a), Some(&b)).unwrap());
    let (a, b) = args();
    let e_fine = values(fine.forward(Some(&a), Some(&b)).unwrap());
    let err_rk: f64 = e_rk.iter().zip(&e_fine).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    let err_eu: f64 = e.iter().zip(&e_fine).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(err_rk < err_eu, "RK4 {err_rk} should beat Euler {err_eu}");
    // A missing modality contributes nothing: LiDAR only equals image zeros only where the
    // image projections are identities; check the error paths instead.
    assert!(fusion.forward(None, None).is_err());
    assert!(fusion.forward(Some(&[t2(&img[0], [1, c], &dev)]), None).is_err());
}

#[test]
fn with_queries_sets_the_values_and_keeps_the_parameter() {
    let dev = Device::flex();
    let cfg = VlaqConfig { n_queries: 2, query_dim: 3, token_dim: 4, out_dim: 5, ..Default::default() };
    let vlaq = Vlaq::new(&cfg, 1, &dev).unwrap();
    let id = vlaq.q_k.id;
    let q = [1.0f32, 2.0, 3.0, -1.0, 0.5, 0.0];
    let vlaq = vlaq.with_queries(&q).unwrap();
    assert_eq!(vlaq.q_k.id, id, "the optimiser finds the parameter by its id");
    assert_eq!(values(vlaq.queries()), q.iter().map(|v| f64::from(*v)).collect::<Vec<_>>());
    assert!(vlaq.with_queries(&q[..5]).is_err(), "wrong size");
    // Set queries still train: on an autodiff device they receive a gradient (they once
    // lost it, a tensor made from data does not require one, and k-means queries froze).
    let ad = Device::flex().autodiff();
    let vlaq = Vlaq::new(&cfg, 1, &ad).unwrap().with_queries(&q).unwrap();
    let tokens = t3(&rand_vec(2 * 5 * 4, 7), [2, 5, 4], &ad);
    let grads = vlaq.forward(tokens, None, None).unwrap().sum().backward();
    let g = vlaq.q_k.val().grad(&grads).expect("the set queries get a gradient");
    assert!(values(g).iter().any(|v| v.abs() > 0.0), "a nonzero gradient");
    // project_rows is the token projection of assign: [M, C] -> [M, D].
    let vlaq = Vlaq::new(&cfg, 1, &dev).unwrap();
    let rows = t2(&rand_vec(6 * 4, 3), [6, 4], &dev);
    assert_eq!(vlaq.project_rows(rows).unwrap().dims(), [6, 3]);
    assert!(vlaq.project_rows(t2(&rand_vec(6, 3), [2, 3], &dev)).is_err());
}

#[test]
fn a_token_prior_of_ln2_equals_the_token_twice() {
    // alpha = w exp(s) / sum w exp(s): prior mass 2 on token 0 is token 0 appearing twice.
    let dev = Device::flex();
    let (n, s, d) = (4, 3, 4);
    let cfg = VlaqConfig { n_queries: s, query_dim: d, token_dim: d, out_dim: 6, dropout: 0.0, ..Default::default() };
    let vlaq = Vlaq::new(&cfg, 5, &dev).unwrap();
    let z = rand_vec(n * d, 6);
    let prior = [2f64.ln(), 0.0, 0.0, 0.0];
    let got =
        values(vlaq.residuals_with_prior(t3(&z, [1, n, d], &dev), None, None, Some(t2(&prior, [1, n], &dev))).unwrap());
    let mut twice = z[..d].to_vec();
    twice.extend_from_slice(&z);
    let want = values(vlaq.residuals(t3(&twice, [1, n + 1, d], &dev), None, None).unwrap());
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-5, "{g} vs {w}");
    }
    // A constant prior changes nothing.
    let flat = [-3.0; 4];
    let a =
        values(vlaq.forward_with_prior(t3(&z, [1, n, d], &dev), None, None, Some(t2(&flat, [1, n], &dev))).unwrap());
    let b = values(vlaq.forward(t3(&z, [1, n, d], &dev), None, None).unwrap());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5);
    }
    assert!(vlaq.residuals_with_prior(t3(&z, [1, n, d], &dev), None, None, Some(t2(&[0.0; 3], [1, 3], &dev))).is_err());
}
