//! The training losses: hand-computed values, an f64 brute-force re-implementation on
//! random inputs, and autodiff gradients against central differences of that f64
//! re-implementation.

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_geo::MiningRadii;
use magvlaq_model::init::SeededRng;
use magvlaq_train::losses::{
    bce_targets, cdist, contrastive_loss, distance_consistency, multi_domain_consistency, pairwise_distance,
    query_shift_penalty, triplet_loss, AuxInputs, CDIST_TINY, DEFAULT_AUX_WEIGHT, PAIRWISE_EPS,
};

/// Step of the central differences (on the f64 reference).
const FD_H: f64 = 1e-5;
/// Relative / absolute tolerance of f32 autodiff vs f64 finite differences.
const GRAD_RTOL: f64 = 1e-3;
const GRAD_ATOL: f64 = 2e-5;
/// Tolerance of f32 values vs the f64 reference.
const VALUE_TOL: f64 = 2e-5;

type Rows = Vec<Vec<f64>>;

fn rows(n: usize, d: usize, seed: u64) -> Rows {
    let mut r = SeededRng::new(seed);
    (0..n).map(|_| (0..d).map(|_| r.normal()).collect()).collect()
}

fn t2(x: &Rows, dev: &Device) -> Tensor<2> {
    let (n, d) = (x.len(), x[0].len());
    let flat: Vec<f32> = x.iter().flatten().map(|&v| v as f32).collect();
    Tensor::from_data(TensorData::new(flat, [n, d]), dev)
}

fn t3(x: &[Rows], dev: &Device) -> Tensor<3> {
    let (b, k, d) = (x.len(), x[0].len(), x[0][0].len());
    let flat: Vec<f32> = x.iter().flatten().flatten().map(|&v| v as f32).collect();
    Tensor::from_data(TensorData::new(flat, [b, k, d]), dev)
}

/// The f32 values the tensors hold, back in f64 (so the reference sees the same inputs).
fn f32_rows(x: &Rows) -> Rows {
    x.iter().map(|r| r.iter().map(|&v| f64::from(v as f32)).collect()).collect()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f64::from).collect()
}

fn scalar(t: Tensor<1>) -> f64 {
    values(t)[0]
}

fn grad_of<const D: usize>(t: &Tensor<D>, grads: &burn::tensor::Gradients) -> Vec<f64> {
    values(t.grad(grads).expect("a gradient"))
}

fn close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() <= tol * want.abs().max(1.0), "{what}: got {got}, want {want}");
}

fn grad_close(auto: &[f64], fd: &[f64], what: &str) {
    assert_eq!(auto.len(), fd.len(), "{what}");
    for (i, (&a, &f)) in auto.iter().zip(fd).enumerate() {
        assert!(a.is_finite(), "{what}[{i}] is not finite: {a}");
        assert!((a - f).abs() <= GRAD_RTOL * f.abs() + GRAD_ATOL, "{what}[{i}]: autodiff {a} vs finite difference {f}");
    }
}

/// Central differences of `f` with respect to every entry of `x`.
fn fd_grad(x: &Rows, mut f: impl FnMut(&Rows) -> f64) -> Vec<f64> {
    let mut out = Vec::new();
    for i in 0..x.len() {
        for j in 0..x[i].len() {
            let mut plus = x.clone();
            plus[i][j] += FD_H;
            let mut minus = x.clone();
            minus[i][j] -= FD_H;
            out.push((f(&plus) - f(&minus)) / (2.0 * FD_H));
        }
    }
    out
}

// ---- f64 references ----------------------------------------------------------------

fn ref_pairwise(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y + f64::from(PAIRWISE_EPS)).powi(2)).sum::<f64>().sqrt()
}

fn ref_triplet(q: &Rows, p: &Rows, n: &[Rows], margin: f64) -> f64 {
    let mut total = 0.0;
    let mut count = 0.0;
    for b in 0..q.len() {
        let dp = ref_pairwise(&q[b], &p[b]);
        for neg in &n[b] {
            total += (dp - ref_pairwise(&q[b], neg) + margin).max(0.0);
            count += 1.0;
        }
    }
    total / count
}

fn ref_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
}

fn ref_cdist(a: &Rows, b: &Rows) -> Rows {
    a.iter().map(|x| b.iter().map(|y| ref_dist(x, y)).collect()).collect()
}

fn ref_bce(x: f64, t: f64) -> f64 {
    x.max(0.0) - x * t + (-x.abs()).exp().ln_1p()
}

fn geo(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn ref_consistency(fa: &Rows, pa: &[[f64; 2]], fb: &Rows, pb: &[[f64; 2]]) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for (x, &p) in fa.iter().zip(pa) {
        for (y, &q) in fb.iter().zip(pb) {
            let g = geo(p, q);
            let t = if g < 10.0 {
                0.0
            } else if g > 25.0 {
                1.0
            } else {
                continue;
            };
            sum += ref_bce(ref_dist(x, y), t);
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

fn radii() -> MiningRadii {
    MiningRadii::default()
}

// ---- hand-computed values ----------------------------------------------------------

#[test]
fn pairwise_distance_by_hand() {
    let dev = Device::flex();
    let a = Tensor::<2>::from_floats([[3.0, 4.0], [1.0, 1.0]], &dev);
    let b = Tensor::<2>::from_floats([[0.0, 0.0], [1.0, 1.0]], &dev);
    let d = values(pairwise_distance(a, b).unwrap());
    let eps = f64::from(PAIRWISE_EPS);
    // ||(3 + eps, 4 + eps)|| and ||(eps, eps)|| = eps * sqrt(2).
    close(d[0], ((3.0 + eps).powi(2) + (4.0 + eps).powi(2)).sqrt(), 1e-7, "3-4-5");
    close(d[1], eps * 2f64.sqrt(), 1e-7, "equal rows");
    let bad = pairwise_distance(Tensor::zeros([2, 3], &dev), Tensor::zeros([2, 2], &dev));
    assert!(bad.is_err());
}

#[test]
fn triplet_loss_by_hand() {
    let dev = Device::flex();
    // Query 0: positive at 5 (3-4-5), negatives at 10 (6-8-10, inactive) and 5.05
    // (active: 5 - 5.05 + 0.1 = 0.05). Query 1: positive at ~0, negatives at 5
    // (inactive) and 0.05 (active: 0 - 0.05 + 0.1 = 0.05). Mean over the 4 pairs: 0.025.
    let q = Tensor::<2>::from_floats([[0.0, 0.0], [1.0, 1.0]], &dev);
    let p = Tensor::<2>::from_floats([[3.0, 4.0], [1.0, 1.0]], &dev);
    let n = Tensor::<3>::from_floats([[[6.0, 8.0], [0.0, 5.05]], [[4.0, 5.0], [1.0, 1.05]]], &dev);
    let loss = scalar(triplet_loss(q, p, n, 0.1).unwrap());
    close(loss, 0.025, 1e-5, "triplet");
    // No negative is an error, not a NaN.
    let none =
        triplet_loss(Tensor::zeros([2, 2], &dev), Tensor::zeros([2, 2], &dev), Tensor::zeros([2, 0, 2], &dev), 0.1);
    assert!(none.is_err());
    let mis =
        triplet_loss(Tensor::zeros([2, 2], &dev), Tensor::zeros([3, 2], &dev), Tensor::zeros([2, 1, 2], &dev), 0.1);
    assert!(mis.is_err());
}

#[test]
fn cdist_by_hand() {
    let dev = Device::flex();
    let a = Tensor::<2>::from_floats([[0.0, 0.0], [3.0, 4.0]], &dev);
    let b = Tensor::<2>::from_floats([[0.0, 0.0], [6.0, 8.0], [3.0, 0.0]], &dev);
    let d = values(cdist(a, b).unwrap());
    let tiny = f64::from(CDIST_TINY).sqrt();
    let want = [tiny, 10.0, 3.0, 5.0, 5.0, 4.0];
    for (i, (&g, &w)) in d.iter().zip(&want).enumerate() {
        close(g, w, 1e-6, &format!("cdist[{i}]"));
    }
}

#[test]
fn bce_targets_by_hand() {
    // Distances from the origin: 0 (self, positive), 5 (positive), 10 (masked: not < 10),
    // 15 (masked), 25 (masked: not > 25), 30 (negative).
    let a = [[0.0, 0.0]];
    let b = [[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [9.0, 12.0], [15.0, 20.0], [18.0, 24.0]];
    let t = bce_targets(&a, &b, radii()).unwrap();
    assert_eq!((t.rows, t.cols, t.kept), (1, 6, 3));
    assert_eq!(t.weight, vec![1.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(t.target, vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    assert!(bce_targets(&[[f64::NAN, 0.0]], &b, radii()).is_err());
    assert!(bce_targets(&a, &b, MiningRadii { positive_m: 30.0, negative_m: 10.0 }).is_err());
}

#[test]
fn distance_consistency_by_hand() {
    let dev = Device::flex();
    // Descriptor distances 5 (geo positive, target 0) and 10 (geo negative, target 1),
    // one masked pair (geo 15 m) with descriptor distance 3.
    let fa = Tensor::<2>::from_floats([[0.0, 0.0]], &dev);
    let fb = Tensor::<2>::from_floats([[3.0, 4.0], [6.0, 8.0], [3.0, 0.0]], &dev);
    let pa = [[0.0, 0.0]];
    let pb = [[1.0, 0.0], [100.0, 0.0], [15.0, 0.0]];
    let loss = scalar(distance_consistency(fa, &pa, fb, &pb, radii()).unwrap().unwrap());
    let want = (ref_bce(5.0, 0.0) + ref_bce(10.0, 1.0)) / 2.0;
    close(loss, want, 1e-6, "bce");
}

#[test]
fn query_shift_penalty_by_hand() {
    let dev = Device::flex();
    // ||[3, 4]||^2 = 25 and ||[0, 1]||^2 = 1: mean 13.
    let dq = Tensor::<3>::from_floats([[[3.0, 4.0]], [[0.0, 1.0]]], &dev);
    close(scalar(query_shift_penalty(dq)), 13.0, 1e-7, "L_q");
}

// ---- random inputs vs the f64 reference ------------------------------------------------

#[test]
fn triplet_matches_f64_reference() {
    let dev = Device::flex();
    let (b, k, d) = (4, 5, 8);
    let q = f32_rows(&rows(b, d, 1));
    let p = f32_rows(&rows(b, d, 2));
    let n: Vec<Rows> = (0..b).map(|i| f32_rows(&rows(k, d, 10 + i as u64))).collect();
    for margin in [0.1, 0.5, 3.0] {
        let got = scalar(triplet_loss(t2(&q, &dev), t2(&p, &dev), t3(&n, &dev), margin as f32).unwrap());
        close(got, ref_triplet(&q, &p, &n, margin), VALUE_TOL, &format!("margin {margin}"));
    }
}

#[test]
fn cdist_matches_f64_reference() {
    let dev = Device::flex();
    let a = f32_rows(&rows(7, 6, 3));
    let b = f32_rows(&rows(5, 6, 4));
    let got = values(cdist(t2(&a, &dev), t2(&b, &dev)).unwrap());
    let want: Vec<f64> = ref_cdist(&a, &b).into_iter().flatten().collect();
    for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
        close(g, w, VALUE_TOL, &format!("cdist[{i}]"));
    }
    assert!(cdist(t2(&a, &dev), t2(&rows(2, 5, 1), &dev)).is_err());
}

/// Positions on a line so that the pairs mix positives, negatives and masked ones.
fn line_positions(xs: &[f64]) -> Vec<[f64; 2]> {
    xs.iter().map(|&x| [500_000.0 + x, 4_000_000.0]).collect()
}

#[test]
fn distance_consistency_matches_f64_reference() {
    let dev = Device::flex();
    let fa = f32_rows(&rows(5, 4, 5));
    let fb = f32_rows(&rows(6, 4, 6));
    let pa = line_positions(&[0.0, 3.0, 17.0, 40.0, 80.0]);
    let pb = line_positions(&[1.0, 9.0, 20.0, 33.0, 60.0, 81.0]);
    let got = scalar(distance_consistency(t2(&fa, &dev), &pa, t2(&fb, &dev), &pb, radii()).unwrap().unwrap());
    close(got, ref_consistency(&fa, &pa, &fb, &pb).unwrap(), VALUE_TOL, "consistency");
    let short = distance_consistency(t2(&fa, &dev), &pa[..4], t2(&fb, &dev), &pb, radii());
    assert!(short.is_err(), "position count must match the rows");
}

// ---- gradients vs finite differences -------------------------------------------------------

#[test]
fn triplet_gradients_match_finite_differences() {
    let ad = Device::flex().autodiff();
    let (b, k, d) = (2, 3, 4);
    let margin = 1.5;
    let q = f32_rows(&rows(b, d, 21));
    let p = f32_rows(&rows(b, d, 22));
    let n: Vec<Rows> = (0..b).map(|i| f32_rows(&rows(k, d, 30 + i as u64))).collect();
    // Keep away from the hinge, where the derivative jumps.
    for i in 0..b {
        for neg in &n[i] {
            let h = ref_pairwise(&q[i], &p[i]) - ref_pairwise(&q[i], neg) + margin;
            assert!(h.abs() > 1e-3, "test inputs sit on the hinge: {h}");
        }
    }
    let (tq, tp, tn) = (t2(&q, &ad).require_grad(), t2(&p, &ad).require_grad(), t3(&n, &ad).require_grad());
    let grads = triplet_loss(tq.clone(), tp.clone(), tn.clone(), margin as f32).unwrap().backward();
    grad_close(&grad_of(&tq, &grads), &fd_grad(&q, |x| ref_triplet(x, &p, &n, margin)), "dq");
    grad_close(&grad_of(&tp, &grads), &fd_grad(&p, |x| ref_triplet(&q, x, &n, margin)), "dp");
    let flat_n: Rows = n.iter().flatten().cloned().collect();
    let fd_n = fd_grad(&flat_n, |x| {
        let nn: Vec<Rows> = x.chunks(k).map(|c| c.to_vec()).collect();
        ref_triplet(&q, &p, &nn, margin)
    });
    grad_close(&grad_of(&tn, &grads), &fd_n, "dn");
}

/// sum(W * D) for fixed weights W, the scalar the cdist checks differentiate.
fn weighted_sum(d: &Rows, w: &Rows) -> f64 {
    d.iter().flatten().zip(w.iter().flatten()).map(|(a, b)| a * b).sum()
}

#[test]
fn cdist_gradients_match_finite_differences_with_a_self_pair() {
    let ad = Device::flex().autodiff();
    let a = f32_rows(&rows(3, 4, 41));
    let mut b = f32_rows(&rows(4, 4, 42));
    b[2] = a[1].clone(); // a self pair at (1, 2): distance 0
    let w = rows(3, 4, 43);
    let (ta, tb) = (t2(&a, &ad).require_grad(), t2(&b, &ad).require_grad());
    let tw = t2(&w, &ad);
    let grads = (cdist(ta.clone(), tb.clone()).unwrap() * tw).sum().backward();
    let (ga, gb) = (grad_of(&ta, &grads), grad_of(&tb, &grads));
    // A central difference of |h| is 0: the self pair contributes nothing, as in torch.
    grad_close(&ga, &fd_grad(&a, |x| weighted_sum(&ref_cdist(x, &b), &w)), "da");
    grad_close(&gb, &fd_grad(&b, |x| weighted_sum(&ref_cdist(&a, x), &w)), "db");

    // The self pair alone: a finite, exactly zero gradient.
    let (ta, tb) = (t2(&a, &ad).require_grad(), t2(&b, &ad).require_grad());
    let d = cdist(ta.clone(), tb.clone()).unwrap();
    let grads = d.narrow(0, 1, 1).narrow(1, 2, 1).sum().backward();
    assert!(grad_of(&ta, &grads).iter().all(|&g| g == 0.0));
    assert!(grad_of(&tb, &grads).iter().all(|&g| g == 0.0));
}

#[test]
fn cdist_of_a_tensor_with_itself_has_consistent_gradients() {
    let ad = Device::flex().autodiff();
    let x = f32_rows(&rows(4, 3, 51));
    let w = rows(4, 4, 52);
    let tx = t2(&x, &ad).require_grad();
    let d = cdist(tx.clone(), tx.clone()).unwrap();
    let diag = values(d.clone().inner());
    for i in 0..4 {
        close(diag[i * 4 + i], f64::from(CDIST_TINY).sqrt(), 1e-9, "diagonal");
    }
    let grads = (d * t2(&w, &ad)).sum().backward();
    grad_close(&grad_of(&tx, &grads), &fd_grad(&x, |y| weighted_sum(&ref_cdist(y, y), &w)), "dx");
}

#[test]
fn distance_consistency_gradients_match_finite_differences() {
    let ad = Device::flex().autodiff();
    let fa = f32_rows(&rows(4, 3, 61));
    let fb = f32_rows(&rows(5, 3, 62));
    let pa = line_positions(&[0.0, 4.0, 18.0, 50.0]);
    let pb = line_positions(&[2.0, 15.0, 30.0, 49.0, 90.0]);
    let (ta, tb) = (t2(&fa, &ad).require_grad(), t2(&fb, &ad).require_grad());
    let loss = distance_consistency(ta.clone(), &pa, tb.clone(), &pb, radii()).unwrap().unwrap();
    let grads = loss.backward();
    let fd_a = fd_grad(&fa, |x| ref_consistency(x, &pa, &fb, &pb).unwrap());
    let fd_b = fd_grad(&fb, |x| ref_consistency(&fa, &pa, x, &pb).unwrap());
    grad_close(&grad_of(&ta, &grads), &fd_a, "dfeat_a");
    grad_close(&grad_of(&tb, &grads), &fd_b, "dfeat_b");
}

// ---- masking and missing modalities -----------------------------------------------------

#[test]
fn masked_pairs_contribute_nothing() {
    let dev = Device::flex();
    let mut fa = f32_rows(&rows(3, 4, 71));
    let fb = f32_rows(&rows(3, 4, 72));
    // Row 2 of a lies 12-20 m from every row of b: all its pairs are masked.
    let pa = line_positions(&[0.0, 40.0, 200.0]);
    let pb = line_positions(&[185.0, 188.0, 212.0]);
    let t = bce_targets(&pa, &pb, radii()).unwrap();
    assert_eq!(&t.weight[6..9], &[0.0, 0.0, 0.0]);
    let before = scalar(distance_consistency(t2(&fa, &dev), &pa, t2(&fb, &dev), &pb, radii()).unwrap().unwrap());
    fa[2] = vec![50.0, -30.0, 7.0, 1e3];
    let after = scalar(distance_consistency(t2(&fa, &dev), &pa, t2(&fb, &dev), &pb, radii()).unwrap().unwrap());
    assert_eq!(before.to_bits(), after.to_bits(), "a masked row changed the loss");

    // Its gradient is zero too.
    let ad = Device::flex().autodiff();
    let ta = t2(&fa, &ad).require_grad();
    let grads = distance_consistency(ta.clone(), &pa, t2(&fb, &ad), &pb, radii()).unwrap().unwrap().backward();
    assert!(grad_of(&ta, &grads)[8..12].iter().all(|&g| g == 0.0));

    // Every pair masked: no term.
    let all_masked = distance_consistency(t2(&fa[2..].to_vec(), &dev), &pa[2..], t2(&fb, &dev), &pb, radii()).unwrap();
    assert!(all_masked.is_none());
}

#[test]
fn multi_domain_terms_and_missing_modalities() {
    let dev = Device::flex();
    let (b, m, d) = (3, 5, 4);
    let ground = f32_rows(&rows(b, d, 81));
    let image = f32_rows(&rows(b, d, 82));
    let aerial = f32_rows(&rows(m, d, 83));
    let gp = line_positions(&[0.0, 30.0, 70.0]);
    let ap = line_positions(&[2.0, 14.0, 31.0, 60.0, 120.0]);
    let inputs = |img: bool, lidar: bool| AuxInputs {
        ground: t2(&ground, &dev),
        image_only: img.then(|| t2(&image, &dev)),
        lidar_only: lidar.then(|| t2(&ground, &dev)),
        aerial: t2(&aerial, &dev),
        ground_pos: &gp,
        aerial_pos: &ap,
    };
    let terms = multi_domain_consistency(inputs(true, false), radii()).unwrap();
    assert!(terms.lidar.is_none(), "dropped LiDAR gives no term");
    let aa = ref_consistency(&aerial, &ap, &aerial, &ap).unwrap();
    let cat = |g: &Rows| aerial.iter().chain(g).cloned().collect::<Rows>();
    let cat_pos: Vec<[f64; 2]> = ap.iter().chain(&gp).copied().collect();
    let gg = ref_consistency(&ground, &gp, &cat(&ground), &cat_pos).unwrap();
    let ii = ref_consistency(&image, &gp, &cat(&image), &cat_pos).unwrap();
    close(scalar(terms.aerial_aerial.clone().unwrap()), aa, VALUE_TOL, "aerial-aerial");
    close(scalar(terms.ground.clone().unwrap()), gg, VALUE_TOL, "ground");
    close(scalar(terms.image.clone().unwrap()), ii, VALUE_TOL, "image");
    let names: Vec<&str> = terms.named().into_iter().map(|(n, _)| n).collect();
    assert_eq!(names, ["aerial_aerial", "ground", "image"]);
    let total = scalar(terms.total(DEFAULT_AUX_WEIGHT).unwrap());
    close(total, f64::from(DEFAULT_AUX_WEIGHT) * (aa + gg + ii), VALUE_TOL, "total");

    let both = multi_domain_consistency(inputs(false, true), radii()).unwrap();
    assert!(both.image.is_none() && both.lidar.is_some());
    close(scalar(both.lidar.unwrap()), gg, VALUE_TOL, "lidar term (same rows as ground)");

    // Ground rows and positions must agree.
    let mut bad = inputs(true, true);
    bad.ground_pos = &gp[..2];
    assert!(multi_domain_consistency(bad, radii()).is_err());
}

// ---- contrastive (multi-positive InfoNCE) ----------------------------------------------

/// f64 reference: per query, logsumexp over positives and negatives minus logsumexp over
/// positives of `q . a / tau`; mean over the queries that have both.
fn ref_contrastive(q: &Rows, qp: &[[f64; 2]], a: &Rows, ap: &[[f64; 2]], tau: f64) -> Option<f64> {
    let r = radii();
    let (mut sum, mut n) = (0.0, 0);
    for (qi, &pq) in q.iter().zip(qp) {
        let (mut all, mut pos) = (Vec::new(), Vec::new());
        for (ai, &pa) in a.iter().zip(ap) {
            let s = qi.iter().zip(ai).map(|(x, y)| x * y).sum::<f64>() / tau;
            let g = geo(pq, pa);
            if g < r.positive_m {
                pos.push(s);
                all.push(s);
            } else if g > r.negative_m {
                all.push(s);
            }
        }
        if pos.is_empty() || pos.len() == all.len() {
            continue;
        }
        let lse = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
        sum += lse(&all) - lse(&pos);
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

#[test]
fn contrastive_loss_by_hand() {
    let dev = Device::flex();
    // One query at x = 0; tiles at 2 m (positive), 15 m (between the radii: left out) and
    // 40 m (negative). q . a = 1, 0.5, 0; tau = 0.5 -> logits 2, (1), 0.
    let q = vec![vec![1.0, 0.0]];
    let a = vec![vec![1.0, 0.0], vec![0.5, 0.0], vec![0.0, 1.0]];
    let (qp, ap) = (line_positions(&[0.0]), line_positions(&[2.0, 15.0, 40.0]));
    let got = scalar(contrastive_loss(t2(&q, &dev), &qp, t2(&a, &dev), &ap, radii(), 0.5).unwrap().unwrap());
    // -log(e^2 / (e^2 + e^0)) = log(1 + e^-2)
    close(got, (1.0 + (-2.0f64).exp()).ln(), 1e-6, "one positive, one negative");
    // Two positives: L = log(e^2 + e^1 + e^0) - log(e^2 + e^1).
    let ap2 = line_positions(&[2.0, 5.0, 40.0]);
    let got = scalar(contrastive_loss(t2(&q, &dev), &qp, t2(&a, &dev), &ap2, radii(), 0.5).unwrap().unwrap());
    let (e0, e1, e2) = (1.0f64, 1f64.exp(), 2f64.exp());
    close(got, ((e2 + e1 + e0) / (e2 + e1)).ln(), 1e-6, "two positives");
    // No negative in the step (every tile near): nothing to contrast.
    let near = line_positions(&[2.0, 5.0, 8.0]);
    assert!(contrastive_loss(t2(&q, &dev), &qp, t2(&a, &dev), &near, radii(), 0.5).unwrap().is_none());
    // A bad temperature or mismatched positions are errors.
    assert!(contrastive_loss(t2(&q, &dev), &qp, t2(&a, &dev), &ap, radii(), 0.0).is_err());
    assert!(contrastive_loss(t2(&q, &dev), &qp, t2(&a, &dev), &ap[..2], radii(), 0.5).is_err());
}

#[test]
fn contrastive_loss_matches_f64_reference_and_its_gradients() {
    let ad = Device::flex().autodiff();
    let unit = |x: Rows| -> Rows {
        x.into_iter()
            .map(|r| {
                let n = r.iter().map(|v| v * v).sum::<f64>().sqrt();
                r.into_iter().map(|v| v / n).collect()
            })
            .collect()
    };
    let q = f32_rows(&unit(rows(3, 4, 61)));
    let a = f32_rows(&unit(rows(6, 4, 62)));
    // Query 2 has no positive among the tiles: it is left out of the mean.
    let qp = line_positions(&[0.0, 30.0, 200.0]);
    let ap = line_positions(&[1.0, 6.0, 18.0, 29.0, 33.0, 90.0]);
    let tau = 0.1;
    let want = ref_contrastive(&q, &qp, &a, &ap, tau).unwrap();
    let (tq, ta) = (t2(&q, &ad).require_grad(), t2(&a, &ad).require_grad());
    let loss = contrastive_loss(tq.clone(), &qp, ta.clone(), &ap, radii(), tau as f32).unwrap().unwrap();
    close(scalar(loss.clone().inner()), want, 1e-5, "contrastive");
    let grads = loss.backward();
    grad_close(&grad_of(&tq, &grads), &fd_grad(&q, |x| ref_contrastive(x, &qp, &a, &ap, tau).unwrap()), "dq");
    grad_close(&grad_of(&ta, &grads), &fd_grad(&a, |x| ref_contrastive(&q, &qp, x, &ap, tau).unwrap()), "da");
}
