//! Issue 17 row 9 against the official code (tools/make_official_layer_fixtures.py runs the
//! checkout's modules with torch): the image- and LiDAR-only heads (`mm.py`: GeM -> MLP ->
//! L2), the two-layer LiDAR projection (`UtoniaFE.projs` then `Chart3D`) and Utonia's
//! stochastic depth (the rates of `utonia/model.py`, timm's per-point `DropPath`).

mod common;

use burn::module::Param;
use burn::tensor::{Device, Tensor};
use common::{load, tensor, torch_linear as linear};
use magvlaq_model::aggregate::{DeltaQConfig, Gem, VlaqConfig};
use magvlaq_model::encoders::utonia::drop_path::{block_rates, mask, Branch, DropPathDraw};
use magvlaq_model::fusion::OdeFusionConfig;
use magvlaq_model::head::{AggregatorKind, HeadConfig, MagVlaqHead, PointTokens};
use magvlaq_model::weights::state_dict::StateDict;

/// The fixture's sizes (the script's B, IMG_C, H, W, LIDAR_C, PLANE, TOKEN, OUT, COUNTS).
const B: usize = 2;
const IMG_C: usize = 8;
const HW: usize = 6;
const LIDAR_C: usize = 7;
const PLANE: usize = 9;
const TOKEN: usize = 16;
const OUT: usize = 12;
const COUNTS: [usize; 2] = [4, 2];
const TOL: f32 = 1e-5;

fn fixture() -> StateDict {
    load("head/aux.safetensors")
}

fn get<const K: usize>(sd: &StateDict, key: &str, dev: &Device) -> Tensor<K> {
    tensor(&sd[key], dev)
}

/// mm.py's `MLP` (seq.0 Linear, seq.1 LayerNorm, seq.3 Linear) into a GeM head.
fn load_mlp(gem: &mut Gem, sd: &StateDict, prefix: &str, dev: &Device) {
    gem.proj = linear(sd, &format!("{prefix}.seq.0"), dev);
    let mlp = gem.mlp.as_mut().expect("head.gem_mlp builds the MLP");
    mlp.norm.gamma = Param::from_tensor(get(sd, &format!("{prefix}.seq.1.weight"), dev));
    mlp.norm.beta = Some(Param::from_tensor(get(sd, &format!("{prefix}.seq.1.bias"), dev)));
    mlp.out = linear(sd, &format!("{prefix}.seq.3"), dev);
}

fn max_err(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
}

fn vals<const K: usize>(t: Tensor<K>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// The head of the paper preset's shape at the fixture's sizes: three LiDAR stages, the
/// last of width LIDAR_C with a plane of PLANE, GeM -> MLP heads, no token LayerNorm (the
/// official code has none).
fn head(dev: &Device) -> MagVlaqHead {
    let cfg = HeadConfig {
        token_dim: TOKEN,
        image_dim: IMG_C,
        aerial_dim: IMG_C,
        lidar_dims: vec![5, 6, LIDAR_C],
        lidar_planes: vec![3, 4, PLANE],
        token_norm: false,
        gem_mlp: true,
        aggregator: AggregatorKind::Vlaq,
        descriptor_dim: OUT,
        vlaq: VlaqConfig { n_queries: 4, query_dim: 4, token_dim: TOKEN, out_dim: OUT, ..Default::default() },
        deltaq: DeltaQConfig { state_dim: TOKEN, rank: 3, ..Default::default() },
        fusion: OdeFusionConfig { dim: TOKEN, ..Default::default() },
        seed: 3,
        ..Default::default()
    };
    MagVlaqHead::new(&cfg, dev).unwrap()
}

fn offsets() -> Vec<usize> {
    vec![0, COUNTS[0], COUNTS[0] + COUNTS[1]]
}

#[test]
fn the_auxiliary_heads_match_the_official_gem_mlp() {
    let dev = Device::flex();
    let sd = fixture();
    let mut h = head(&dev);
    load_mlp(&mut h.image_only, &sd, "image_proj", &dev);
    load_mlp(&mut h.lidar_only, &sd, "vox_proj", &dev);
    h.lidar_plane_proj[2] = linear(&sd, "projs", &dev);

    // Image-only: GeM over the [B, C, H, W] map = over its H * W patch tokens [B, N, C].
    let featmap: Tensor<4> = get(&sd, "image.featmap", &dev);
    let tokens = featmap.reshape([B, IMG_C, HW]).swap_dims(1, 2);
    let err = max_err(&vals(h.image_only(tokens)), &vals(get::<2>(&sd, "image.out", &dev)));
    assert!(err < TOL, "image-only head: {err}");

    // LiDAR-only: GeM over each cloud's plane projection, then the MLP.
    let pts = PointTokens::new(get(&sd, "lidar.feat", &dev), offsets()).unwrap();
    let err = max_err(&vals(h.lidar_only(&pts).unwrap()), &vals(get::<2>(&sd, "lidar.out", &dev)));
    assert!(err < TOL, "LiDAR-only head: {err}");

    // The official LayerNorm's affine parameters matter: with gamma 1, beta 0 it is another answer.
    let mut plain = head(&dev);
    load_mlp(&mut plain.image_only, &sd, "image_proj", &dev);
    let mlp = plain.image_only.mlp.as_mut().unwrap();
    mlp.norm.gamma = Param::from_tensor(Tensor::ones([OUT], &dev));
    mlp.norm.beta = Some(Param::from_tensor(Tensor::zeros([OUT], &dev)));
    let featmap: Tensor<4> = get(&sd, "image.featmap", &dev);
    let other = vals(plain.image_only(featmap.reshape([B, IMG_C, HW]).swap_dims(1, 2)));
    assert!(max_err(&other, &vals(get::<2>(&sd, "image.out", &dev))) > 1e-3, "the test sees the LayerNorm");
}

#[test]
fn lidar_tokens_are_the_official_projection_then_chart() {
    let dev = Device::flex();
    let sd = fixture();
    let mut h = head(&dev);
    h.lidar_plane_proj[2] = linear(&sd, "projs", &dev);
    h.lidar_proj[2] = linear(&sd, "chart", &dev);
    let dims = [5, 6, LIDAR_C];
    let n: usize = COUNTS.iter().sum();
    let pts: Vec<PointTokens> = dims
        .iter()
        .map(|&d| {
            let feat = if d == LIDAR_C { get(&sd, "lidar.feat", &dev) } else { Tensor::zeros([n, d], &dev) };
            PointTokens::new(feat, offsets()).unwrap()
        })
        .collect();
    let t = h.ground_tokens(None, Some(&pts)).unwrap();
    let got = vals(t.tokens);
    let want = vals(get::<2>(&sd, "lidar.tokens", &dev));
    // The last stage's tokens, each cloud padded to the largest (4).
    let mut first = 0;
    for (b, &count) in COUNTS.iter().enumerate() {
        for i in 0..count {
            let slot = &got[(b * COUNTS[0] + i) * TOKEN..(b * COUNTS[0] + i + 1) * TOKEN];
            let err = max_err(slot, &want[(first + i) * TOKEN..(first + i + 1) * TOKEN]);
            assert!(err < TOL, "cloud {b} token {i}: {err}");
        }
        first += count;
    }
}

#[test]
fn drop_path_follows_utonia_and_timm() {
    let dev = Device::flex();
    let sd = fixture();
    // The per-block rates of utonia/model.py for both depth lists.
    for name in ["scratch", "model_default"] {
        let depths: Vec<usize> = sd[&format!("drop_path.{name}.depths")].data.iter().map(|&d| d as usize).collect();
        let want = &sd[&format!("drop_path.{name}.rates")].data;
        let got: Vec<f32> = block_rates(0.1, &depths).into_iter().flatten().collect();
        assert_eq!(got.len(), want.len(), "{name}");
        assert!(max_err(&got, want) < 1e-7, "{name}: {got:?} vs {want:?}");
    }
    // timm's DropPath(0.3) on ones [N, 2]: per point (both channels alike), 0 or 1 / 0.7.
    let out = &sd["drop_path.out"];
    let (n, keep) = (out.shape[0], 0.7f32);
    let ours = vals(mask(DropPathDraw { seed: 5 }, 3, Branch::Mlp, 0.3, n, &dev));
    let mut kept = [0usize; 2];
    for (i, row) in out.data.chunks(2).enumerate() {
        assert_eq!(row[0], row[1], "timm drops whole points");
        for (k, v) in [row[0], ours[i]].into_iter().enumerate() {
            assert!(v == 0.0 || (v - 1.0 / keep).abs() < 1e-6, "value {v}");
            kept[k] += usize::from(v > 0.0);
        }
    }
    // Both keep ~70 % of the points (binomial sd 0.7 %; 4 sd).
    for (who, k) in ["timm", "ours"].iter().zip(kept) {
        let share = k as f64 / n as f64;
        assert!((share - 0.7).abs() < 0.03, "{who} keeps {share}");
    }
}
