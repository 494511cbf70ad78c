//! The MAG-VLAQ head: ground / aerial / modality-only descriptors, sensor failure,
//! padding invariance, alpha = 0 equivalence with static VLAQ.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::{DeltaQConfig, VlaqConfig};
use magvlaq_model::fusion::OdeFusionConfig;
use magvlaq_model::head::{AggregatorKind, HeadConfig, MagVlaqHead, PointTokens};
use magvlaq_model::init::SeededRng;

const TOKEN: usize = 16;
const OUT: usize = 12;

fn cfg(kind: AggregatorKind) -> HeadConfig {
    HeadConfig {
        token_dim: TOKEN,
        image_dim: 8,
        aerial_dim: 10,
        lidar_dims: vec![5, 6, 7],
        map_types: 2,
        aggregator: kind,
        descriptor_dim: OUT,
        vlaq: VlaqConfig { n_queries: 4, query_dim: 4, token_dim: TOKEN, out_dim: OUT, ..Default::default() },
        deltaq: DeltaQConfig { state_dim: TOKEN, rank: 3, ..Default::default() },
        fusion: OdeFusionConfig { dim: TOKEN, ..Default::default() },
        seed: 11,
        ..Default::default()
    }
}

fn rand(shape: &[usize], seed: u64, dev: &Device) -> Vec<f32> {
    let mut r = SeededRng::new(seed);
    let _ = dev;
    (0..shape.iter().product::<usize>()).map(|_| r.normal() as f32).collect()
}

fn t3(shape: [usize; 3], seed: u64, dev: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(rand(&shape, seed, dev), shape), dev)
}

fn points(counts: &[usize], dim: usize, seed: u64, dev: &Device) -> PointTokens {
    let n: usize = counts.iter().sum();
    let mut offsets = vec![0];
    for c in counts {
        offsets.push(offsets.last().unwrap() + c);
    }
    PointTokens::new(Tensor::from_data(TensorData::new(rand(&[n, dim], seed, dev), [n, dim]), dev), offsets).unwrap()
}

fn vals(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn inputs(dev: &Device, counts: &[usize]) -> (Vec<Tensor<3>>, Vec<PointTokens>) {
    let b = counts.len();
    let img = (0..3).map(|l| t3([b, 6, 8], 100 + l as u64, dev)).collect();
    let pts = [5, 6, 7].iter().enumerate().map(|(l, d)| points(counts, *d, 200 + l as u64, dev)).collect();
    (img, pts)
}

fn assert_unit(rows: &[f32]) {
    for r in rows.chunks(OUT) {
        let n: f32 = r.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-4, "descriptor norm^2 {n}");
    }
}

#[test]
fn every_descriptor_is_unit_length_and_shaped() {
    let dev = Device::flex();
    for kind in [AggregatorKind::Gem, AggregatorKind::Vlaq, AggregatorKind::OdecVlaq] {
        let head = MagVlaqHead::new(&cfg(kind), &dev).unwrap();
        let (img, pts) = inputs(&dev, &[9, 4]);
        let g = head.ground(Some(&img), Some(&pts)).unwrap();
        assert_eq!(g.descriptor.dims(), [2, OUT]);
        assert_eq!(g.query_shift.is_some(), kind == AggregatorKind::OdecVlaq);
        assert_unit(&vals(g.descriptor));
        let a = head.aerial(&[t3([3, 5, 10], 1, &dev), t3([3, 5, 10], 2, &dev)]).unwrap();
        assert_eq!(a.dims(), [3, OUT]);
        assert_unit(&vals(a));
        assert_unit(&vals(head.image_only(img[2].clone())));
        assert_unit(&vals(head.lidar_only(&pts[2]).unwrap()));
        assert!(head.aerial(&[t3([3, 5, 10], 1, &dev)]).is_err(), "two map types configured");
    }
}

#[test]
fn alpha_zero_odec_vlaq_equals_static_vlaq() {
    let dev = Device::flex();
    let odec = MagVlaqHead::new(&cfg(AggregatorKind::OdecVlaq), &dev).unwrap();
    let stat = MagVlaqHead::new(&cfg(AggregatorKind::Vlaq), &dev).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let a = vals(odec.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    let b = vals(stat.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    assert_eq!(a, b, "alpha = 0: the ground queries are the aerial ones");
}

#[test]
fn padding_does_not_change_a_cloud_descriptor() {
    let dev = Device::flex();
    let head = MagVlaqHead::new(&cfg(AggregatorKind::OdecVlaq), &dev).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let both = vals(head.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    // Sample 1 alone (4 points, no padding) must equal its row in the padded batch.
    let img1: Vec<Tensor<3>> = img.iter().map(|t| t.clone().narrow(0, 1, 1)).collect();
    let pts1: Vec<PointTokens> =
        pts.iter().map(|p| PointTokens::new(p.feat.clone().narrow(0, 9, 4), vec![0, 4]).unwrap()).collect();
    let alone = vals(head.ground(Some(&img1), Some(&pts1)).unwrap().descriptor);
    for (x, y) in alone.iter().zip(&both[OUT..]) {
        assert!((x - y).abs() < 1e-5, "{x} vs {y}");
    }
}

#[test]
fn sensor_failure_drops_tokens_not_zero_fills() {
    let dev = Device::flex();
    let head = MagVlaqHead::new(&cfg(AggregatorKind::Vlaq), &dev).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let both = vals(head.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    let cam = vals(head.ground(Some(&img), None).unwrap().descriptor);
    let lid = vals(head.ground(None, Some(&pts)).unwrap().descriptor);
    assert_ne!(both, cam);
    assert_ne!(both, lid);
    assert_unit(&cam);
    assert_unit(&lid);
    // Camera-only = the aggregator over the projected, normed image tokens alone.
    let z = head.image_norm.as_ref().unwrap().forward(head.image_proj[2].forward(img[2].clone()));
    let manual = vals(head.aggregator.vlaq().unwrap().forward(z, None, None).unwrap());
    for (x, y) in cam.iter().zip(&manual) {
        assert!((x - y).abs() < 1e-5);
    }
    // Zero-filled LiDAR is a different thing from a failed LiDAR.
    let zeros: Vec<PointTokens> = pts.iter().map(|p| p.map(|f| f.zeros_like())).collect();
    let zero_filled = vals(head.ground(Some(&img), Some(&zeros)).unwrap().descriptor);
    assert_ne!(zero_filled, cam);
    assert!(head.ground(None, None).is_err());
    assert!(head.ground(Some(&img[..2]), None).is_err(), "three scales expected");
}

#[test]
fn paper_head_parameter_count() {
    // Paper head: DINOv2-L (1024) tokens, utonia-base stages 0, 2, 4 (54, 216, 576), one
    // map type, VLAQ S = D = 64 -> 512, DeltaQ rank 64, three ODE blocks of 256.
    let dev = Device::flex();
    let head = MagVlaqHead::new(&HeadConfig::default(), &dev).unwrap();
    let lin = |i: usize, o: usize| i * o + o;
    let want = 3 * lin(1024, 256)                         // image projectors, per scale
        + lin(54, 256) + lin(216, 256) + lin(576, 256)    // LiDAR projectors
        + lin(1024, 256)                                  // aerial projector
        + 3 * 2 * 256                                     // three token LayerNorms
        + lin(256, 64) + 64 * 64 + lin(4096, 512)         // VLAQ: token proj, queries, out
        + lin(256, 64) + lin(64, 4096) + 1                // DeltaQ + alpha
        + 3 * lin(256, 256)                               // ODE blocks
        + (1 + lin(1024, 512)) + (1 + lin(576, 512)); // image-only and LiDAR-only GeM heads
    assert_eq!(head.num_params(), want);
}

fn balanced(kind: AggregatorKind) -> HeadConfig {
    HeadConfig { modality_balance: true, ..cfg(kind) }
}

#[test]
fn modality_balance_gives_each_sensor_half_the_mass_at_equal_scores() {
    let dev = Device::flex();
    // Zero queries: every score is 0, so alpha is the prior alone.
    let zero_q = vec![0.0f32; 4 * 4];
    let mut head = MagVlaqHead::new(&balanced(AggregatorKind::Vlaq), &dev).unwrap();
    head.aggregator = head.aggregator.with_queries(&zero_q).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let t = head.ground_tokens(Some(&img), Some(&pts)).unwrap();
    assert_eq!((t.n_image, t.n_lidar), (6, 9));
    let prior = vals(t.log_prior.clone().unwrap());
    // Sample 0: 6 image tokens, 9 LiDAR; sample 1: 6 image, 4 LiDAR + 5 padding slots.
    for (i, p) in prior.iter().enumerate() {
        let (b, n) = (i / 15, i % 15);
        let want = match (b, n) {
            (_, 0..=5) => -(6f32.ln()),
            (0, _) => -(9f32.ln()),
            (1, 6..=9) => -(4f32.ln()),
            _ => 0.0,
        };
        assert!((p - want).abs() < 1e-6, "prior[{b}, {n}] = {p}, want {want}");
    }
    let vlaq = head.aggregator.vlaq().unwrap();
    let alpha = vlaq
        .attention_with_prior(t.tokens.clone(), Some(t.mask.clone()), None, t.log_prior.clone())
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    // alpha [2, 15, 4]: image tokens 1/12 each, LiDAR 1/18 (sample 0) or 1/8 (sample 1).
    for (i, a) in alpha.iter().enumerate() {
        let (b, n) = (i / 60, (i / 4) % 15);
        let want = match (b, n) {
            (_, 0..=5) => 1.0 / 12.0,
            (0, _) => 1.0 / 18.0,
            (1, 6..=9) => 1.0 / 8.0,
            _ => 0.0,
        };
        assert!((a - want).abs() < 1e-6, "alpha[{b}, {n}] = {a}, want {want}");
    }
    // Unbalanced, the same scores split by count: image 6 / 15 of sample 0's mass.
    let plain = vlaq.attention(t.tokens, Some(t.mask), None).unwrap().into_data().try_to_vec::<f32>().unwrap();
    assert!((plain[0] - 1.0 / 15.0).abs() < 1e-6);
}

#[test]
fn modality_balance_changes_only_the_two_sensor_descriptor() {
    let dev = Device::flex();
    let plain = MagVlaqHead::new(&cfg(AggregatorKind::OdecVlaq), &dev).unwrap();
    let bal = MagVlaqHead::new(&balanced(AggregatorKind::OdecVlaq), &dev).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let both = |h: &MagVlaqHead| vals(h.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    assert_ne!(both(&plain), both(&bal), "two sensors: the balance reweighs the softmax");
    // One sensor: the prior is a constant per sample, the softmax is unchanged.
    for (i, l) in [(Some(&img[..]), None), (None, Some(&pts[..]))] {
        let a = vals(plain.ground(i, l).unwrap().descriptor);
        let b = vals(bal.ground(i, l).unwrap().descriptor);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }
    // Padding stays invisible: sample 1 alone equals its row in the padded batch.
    let img1: Vec<Tensor<3>> = img.iter().map(|t| t.clone().narrow(0, 1, 1)).collect();
    let pts1: Vec<PointTokens> =
        pts.iter().map(|p| PointTokens::new(p.feat.clone().narrow(0, 9, 4), vec![0, 4]).unwrap()).collect();
    let alone = vals(bal.ground(Some(&img1), Some(&pts1)).unwrap().descriptor);
    for (x, y) in alone.iter().zip(&both(&bal)[OUT..]) {
        assert!((x - y).abs() < 1e-5, "{x} vs {y}");
    }
    // The aerial side has one token set and no prior.
    let tiles = [t3([3, 5, 10], 1, &dev), t3([3, 5, 10], 2, &dev)];
    assert_eq!(vals(plain.aerial(&tiles).unwrap()), vals(bal.aerial(&tiles).unwrap()));
}

#[test]
fn modality_balance_needs_a_vlaq_or_gem_aggregator() {
    let dev = Device::flex();
    let err = MagVlaqHead::new(&balanced(AggregatorKind::Boq), &dev).expect_err("BoQ has no token prior");
    assert!(err.to_string().contains("modality_balance"), "{err}");
}

#[test]
fn balanced_gem_weighs_each_sensor_equally() {
    let dev = Device::flex();
    let plain = MagVlaqHead::new(&cfg(AggregatorKind::Gem), &dev).unwrap();
    let bal = MagVlaqHead::new(&balanced(AggregatorKind::Gem), &dev).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let both = |h: &MagVlaqHead| vals(h.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    assert_ne!(both(&plain), both(&bal));
    for (i, l) in [(Some(&img[..]), None), (None, Some(&pts[..]))] {
        let a = vals(plain.ground(i, l).unwrap().descriptor);
        let b = vals(bal.ground(i, l).unwrap().descriptor);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "one sensor: {x} vs {y}");
        }
    }
    // The balanced pool is the mean of the two sensors' own GeM means of x^p.
    let t = bal.ground_tokens(Some(&img), Some(&pts)).unwrap();
    let gem = bal.aggregator.gem().unwrap();
    let weights = t.mask.clone() * t.log_prior.clone().unwrap().exp();
    let pooled = vals(gem.pool(t.tokens.clone(), Some(weights)));
    let p = vals(gem.p.val().unsqueeze_dim::<2>(0))[0];
    let tok = t.tokens.clone().into_data().try_to_vec::<f32>().unwrap();
    let (n, c) = (15, TOKEN);
    for (b, n_lidar) in [(0usize, 9usize), (1, 4)] {
        for ch in 0..c {
            let pow = |k: usize| tok[(b * n + k) * c + ch].max(1e-6).powf(p);
            let img_mean = (0..6).map(pow).sum::<f32>() / 6.0;
            let lid_mean = (6..6 + n_lidar).map(pow).sum::<f32>() / n_lidar as f32;
            let want = (0.5 * (img_mean + lid_mean)).powf(1.0 / p);
            let got = pooled[b * c + ch];
            assert!((got - want).abs() < 1e-4 * want.abs().max(1.0), "sample {b} channel {ch}: {got} vs {want}");
        }
    }
}

/// `pts` with positions `[N, 3]` drawn from `seed` (tens of metres).
fn with_positions(pts: Vec<PointTokens>, seed: u64, dev: &Device) -> Vec<PointTokens> {
    pts.into_iter()
        .enumerate()
        .map(|(i, p)| {
            let n = p.feat.dims()[0];
            let xyz: Vec<f32> = rand(&[n, 3], seed + i as u64, dev).into_iter().map(|v| 20.0 * v).collect();
            p.with_positions(Tensor::from_data(TensorData::new(xyz, [n, 3]), dev)).unwrap()
        })
        .collect()
}

#[test]
fn lidar_positions_widen_the_projector_and_move_the_descriptor() {
    let dev = Device::flex();
    let mut c = cfg(AggregatorKind::OdecVlaq);
    c.lidar_position_octaves = 3;
    let head = MagVlaqHead::new(&c, &dev).unwrap();
    for (proj, d) in head.lidar_proj.iter().zip([5, 6, 7]) {
        assert_eq!(proj.weight.dims(), [d + 12, TOKEN], "features + 4 channels per octave");
    }
    let (img, pts) = inputs(&dev, &[9, 4]);
    assert!(head.ground(Some(&img), Some(&pts)).is_err(), "tokens without positions are refused");
    let placed = with_positions(pts.clone(), 300, &dev);
    let a = vals(head.ground(Some(&img), Some(&placed)).unwrap().descriptor);
    assert_unit(&a);
    // The same features elsewhere around the sensor: another descriptor.
    let moved = with_positions(pts.clone(), 400, &dev);
    let b = vals(head.ground(Some(&img), Some(&moved)).unwrap().descriptor);
    let diff: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
    assert!(diff > 1e-2, "positions must reach the descriptor ({diff})");
    // Heights are not encoded: changing z alone changes nothing.
    let lifted: Vec<PointTokens> = placed
        .iter()
        .map(|p| {
            let pos = p.pos.clone().unwrap();
            let n = pos.dims()[0];
            let dz = Tensor::<2>::from_data(TensorData::new([0.0f32, 0.0, 5.0].repeat(n), [n, 3]), &dev);
            p.clone().with_positions(pos + dz).unwrap()
        })
        .collect();
    assert_eq!(vals(head.ground(Some(&img), Some(&lifted)).unwrap().descriptor), a);
    // Off (the reference): positions are ignored.
    let off = MagVlaqHead::new(&cfg(AggregatorKind::OdecVlaq), &dev).unwrap();
    assert_eq!(
        vals(off.ground(Some(&img), Some(&placed)).unwrap().descriptor),
        vals(off.ground(Some(&img), Some(&moved)).unwrap().descriptor)
    );
    // Wrongly shaped positions are refused.
    let n = pts[0].feat.dims()[0];
    assert!(pts[0].clone().with_positions(Tensor::zeros([n, 2], &dev)).is_err());
}

#[test]
fn all_scales_read_every_scales_tokens_on_the_ground_side_only() {
    let dev = Device::flex();
    let last = MagVlaqHead::new(&cfg(AggregatorKind::OdecVlaq), &dev).unwrap();
    let all = MagVlaqHead::new(&HeadConfig { ground_all_scales: true, ..cfg(AggregatorKind::OdecVlaq) }, &dev).unwrap();
    let (img, pts) = inputs(&dev, &[9, 4]);
    let t = all.ground_tokens(Some(&img), Some(&pts)).unwrap();
    // 3 scales x 6 image tokens; 3 scales x 9 LiDAR slots (sample 1 padded from 4).
    assert_eq!((t.n_image, t.n_lidar), (18, 27));
    assert_eq!(vals(t.mask.clone().sum_dim(1)), vec![45.0, 30.0], "sample 1: 18 image + 3 x 4 LiDAR");
    let t_last = last.ground_tokens(Some(&img), Some(&pts)).unwrap();
    assert_eq!((t_last.n_image, t_last.n_lidar), (6, 9));
    // A change at the first scale moves the all-scales descriptor, not the last-scale one.
    let mut img2 = img.clone();
    img2[0] = t3([2, 6, 8], 999, &dev);
    let mut pts2 = pts.clone();
    pts2[0] = points(&[9, 4], 5, 998, &dev);
    let desc =
        |h: &MagVlaqHead, i: &[Tensor<3>], p: &[PointTokens]| vals(h.ground(Some(i), Some(p)).unwrap().descriptor);
    assert_eq!(desc(&last, &img, &pts), desc(&last, &img2, &pts2), "off: only the last scale is read");
    assert_ne!(desc(&all, &img, &pts), desc(&all, &img2, &pts2), "on: the first scale is read");
    assert_unit(&desc(&all, &img, &pts));
    // Each sensor alone works too, and the aerial side is the same head's.
    assert_eq!(all.ground_tokens(None, Some(&pts)).unwrap().n_lidar, 27);
    assert_eq!(all.ground_tokens(Some(&img), None).unwrap().n_image, 18);
    let tiles = [t3([3, 5, 10], 1, &dev), t3([3, 5, 10], 2, &dev)];
    assert_eq!(vals(last.aerial(&tiles).unwrap()), vals(all.aerial(&tiles).unwrap()));
}

#[test]
fn aerial_all_scales_join_each_map_types_scales() {
    let dev = Device::flex();
    let last = MagVlaqHead::new(&cfg(AggregatorKind::OdecVlaq), &dev).unwrap();
    let all = MagVlaqHead::new(&HeadConfig { aerial_all_scales: true, ..cfg(AggregatorKind::OdecVlaq) }, &dev).unwrap();
    assert_eq!((last.aerial_proj.len(), all.aerial_proj.len()), (2, 6), "2 map types x 3 scales");
    // Type-major: map type 0's three scales, then map type 1's.
    let tiles: Vec<Tensor<3>> = (0..6).map(|i| t3([3, 5, 10], 50 + i, &dev)).collect();
    let sets = all.aerial_tokens(&tiles).unwrap();
    assert_eq!(sets.len(), 2);
    assert_eq!(sets[0].dims(), [3, 15, TOKEN], "3 scales x 5 tokens joined");
    let d = vals(all.aerial(&tiles).unwrap());
    assert_unit(&d);
    // Every scale counts: a change at map type 1's first scale moves the descriptor.
    let mut moved = tiles.clone();
    moved[3] = t3([3, 5, 10], 77, &dev);
    assert_ne!(vals(all.aerial(&moved).unwrap()), d);
    // The projectors drawn first are the default head's, so the last-scale side of
    // map type 0 is projected alike; a wrong count is an error naming types and scales.
    assert_eq!(
        vals(all.aerial_proj[0].weight.val().flatten::<1>(0, 1).unsqueeze_dim(0)),
        vals(last.aerial_proj[0].weight.val().flatten::<1>(0, 1).unsqueeze_dim(0))
    );
    let err = all.aerial(&tiles[..2]).unwrap_err().to_string();
    assert!(err.contains("2 map types x 3 scales"), "{err}");
    // The ground side is unchanged by the aerial option.
    let (img, pts) = inputs(&dev, &[9, 4]);
    let g = |h: &MagVlaqHead| vals(h.ground(Some(&img), Some(&pts)).unwrap().descriptor);
    assert_eq!(g(&last), g(&all));
}

/// The ground descriptor's gradient reaches the LiDAR and image projectors and the token
/// norms through the fused token layout (row gather, LayerNorm, GeM power mean): central
/// differences on a few weights, every scale read, both sensors balanced, with padding.
#[test]
fn ground_gradients_match_finite_differences() {
    use burn::module::Param;
    let dev = Device::flex().autodiff();
    for kind in [AggregatorKind::OdecVlaq, AggregatorKind::Gem] {
        let c = HeadConfig { ground_all_scales: true, modality_balance: true, ..cfg(kind) };
        let head = MagVlaqHead::new(&c, &dev).unwrap();
        let (img, pts) = inputs(&dev, &[9, 4]);
        let coef = t3([1, 2, OUT], 77, &dev).reshape([2, OUT]);
        let loss = |h: &MagVlaqHead| (h.ground(Some(&img), Some(&pts)).unwrap().descriptor * coef.clone()).sum();
        let grads = loss(&head).backward();
        type Get = fn(&MagVlaqHead) -> &Param<Tensor<2>>;
        type Set = fn(&mut MagVlaqHead, Param<Tensor<2>>);
        let cases: [(&str, Get, Set); 3] = [
            ("lidar_proj[0]", |h| &h.lidar_proj[0].weight, |h, p| h.lidar_proj[0].weight = p),
            ("lidar_proj[2]", |h| &h.lidar_proj[2].weight, |h, p| h.lidar_proj[2].weight = p),
            ("image_proj[1]", |h| &h.image_proj[1].weight, |h, p| h.image_proj[1].weight = p),
        ];
        for (name, get, set) in cases {
            let w = get(&head).val();
            let analytic = vals(w.grad(&grads).unwrap_or_else(|| panic!("{kind:?}: no gradient for {name}")));
            let base = vals(w.clone().detach());
            let dims = w.dims();
            for k in [0, 7, base.len() - 1] {
                let h = 1e-2f32;
                let at = |delta: f32| {
                    let mut v = base.clone();
                    v[k] += delta;
                    let mut bumped = head.clone();
                    set(&mut bumped, Param::from_tensor(Tensor::from_data(TensorData::new(v, dims), &dev)));
                    f64::from(loss(&bumped).into_scalar::<f32>())
                };
                let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
                let g = f64::from(analytic[k]);
                assert!((g - fd).abs() < 2e-3 + 3e-2 * fd.abs(), "{kind:?} {name}[{k}]: analytic {g} vs numeric {fd}");
            }
        }
        // The norms' parameters get their gradients too.
        let gamma = head.lidar_norm.as_ref().unwrap().gamma.val();
        assert!(gamma.grad(&grads).is_some(), "{kind:?}: no gradient for the LiDAR norm");
    }
}

/// Host rows x [N, I] times a burn Linear's weight [I, O] plus its bias.
fn affine(x: &[f32], n: usize, lin: &burn::nn::Linear) -> Vec<f32> {
    let [i, o] = lin.weight.dims();
    let w = lin.weight.val().into_data().try_to_vec::<f32>().unwrap();
    let b = lin.bias.as_ref().map(|b| b.val().into_data().try_to_vec::<f32>().unwrap()).unwrap_or(vec![0.0; o]);
    let mut y = vec![0.0f32; n * o];
    for r in 0..n {
        for c in 0..o {
            y[r * o + c] = b[c] + (0..i).map(|k| x[r * i + k] * w[k * o + c]).sum::<f32>();
        }
    }
    y
}

#[test]
fn lidar_planes_put_the_official_projection_before_each_chart() {
    let dev = Device::flex();
    let mut c = cfg(AggregatorKind::Vlaq);
    c.token_norm = false;
    c.lidar_planes = vec![3, 4, 9];
    let head = MagVlaqHead::new(&c, &dev).unwrap();
    for ((plane, chart), (d, p)) in head.lidar_plane_proj.iter().zip(&head.lidar_proj).zip([(5, 3), (6, 4), (7, 9)]) {
        assert_eq!((plane.weight.dims(), chart.weight.dims()), ([d, p], [p, TOKEN]));
    }
    // The LiDAR tokens the aggregator sees are chart(plane(x)), computed by hand.
    let counts = [4usize, 2];
    let (_, pts) = inputs(&dev, &counts);
    let t = head.ground_tokens(None, Some(&pts)).unwrap();
    let got = t.tokens.into_data().try_to_vec::<f32>().unwrap();
    let x = pts[2].feat.clone().into_data().try_to_vec::<f32>().unwrap();
    let want = affine(&affine(&x, 6, &head.lidar_plane_proj[2]), 6, &head.lidar_proj[2]);
    // Reference tokens: the last stage only, padded to 4 per cloud.
    let slot = |b: usize, i: usize| &got[(b * 4 + i) * TOKEN..(b * 4 + i + 1) * TOKEN];
    for (b, first) in [(0usize, 0usize), (1, 4)] {
        for i in 0..counts[b] {
            let w = &want[(first + i) * TOKEN..(first + i + 1) * TOKEN];
            let err = slot(b, i).iter().zip(w).map(|(a, e)| (a - e).abs()).fold(0.0f32, f32::max);
            assert!(err < 1e-5, "cloud {b} token {i}: {err}");
        }
    }
    // The LiDAR-only head pools the last stage's plane projection (width 9), not the raw
    // features: it equals its GeM over those rows.
    let projected = PointTokens::new(
        Tensor::from_data(TensorData::new(affine(&x, 6, &head.lidar_plane_proj[2]), [6, 9]), &dev),
        pts[2].offsets.clone(),
    )
    .unwrap();
    let (padded, mask) = projected.padded();
    let want_only = vals(head.lidar_only.forward(padded, Some(mask)));
    let got_only = vals(head.lidar_only(&pts[2]).unwrap());
    let err = got_only.iter().zip(&want_only).map(|(a, e)| (a - e).abs()).fold(0.0f32, f32::max);
    assert!(err < 1e-5, "LiDAR-only head: {err}");
    assert_unit(&got_only);
    // Off (the default): no plane projection, charts read the Utonia widths.
    let off = MagVlaqHead::new(&cfg(AggregatorKind::Vlaq), &dev).unwrap();
    assert!(off.lidar_plane_proj.is_empty());
    assert_eq!(off.lidar_proj[2].weight.dims(), [7, TOKEN]);
    // A plane list that does not match the stages is refused.
    let mut bad = cfg(AggregatorKind::Vlaq);
    bad.lidar_planes = vec![3, 4];
    assert!(MagVlaqHead::new(&bad, &dev).is_err());
    bad.lidar_planes = vec![3, 0, 4];
    assert!(MagVlaqHead::new(&bad, &dev).is_err());
}
