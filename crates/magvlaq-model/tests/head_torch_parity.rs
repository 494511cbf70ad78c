//! VLAQ, DeltaQ (+ the scale-and-clamp), the ODE fusion and GeM against fixtures produced
//! by the official MAG-VLAQ PyTorch modules (tools/make_head_fixtures.py).

mod common;

use burn::module::Param;
use burn::tensor::{Device, Tensor};
use common::{load, tensor, torch_linear as linear};
use magvlaq_model::aggregate::{DeltaQ, DeltaQConfig, Gem, GemConfig, Vlaq, VlaqConfig};
use magvlaq_model::fusion::{OdeFusion, OdeFusionConfig};
use magvlaq_model::weights::state_dict::StateDict;

const B: usize = 2;
const N: usize = 5;
const C: usize = 6;
const S: usize = 4;
const D: usize = 4;
const OUT: usize = 5;
const R: usize = 3;
const TOL: f32 = 1e-5;

fn fixture() -> StateDict {
    load("head/head.safetensors")
}

fn get<const K: usize>(sd: &StateDict, key: &str, dev: &Device) -> Tensor<K> {
    tensor(&sd[key], dev)
}

fn assert_close<const K: usize>(got: Tensor<K>, want: Tensor<K>, what: &str) {
    assert_eq!(got.dims(), want.dims(), "{what}");
    let g = got.into_data().try_to_vec::<f32>().unwrap();
    let w = want.into_data().try_to_vec::<f32>().unwrap();
    let err = g.iter().zip(&w).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(err < TOL, "{what}: max abs error {err}");
}

fn vlaq(sd: &StateDict, dev: &Device) -> Vlaq {
    let cfg = VlaqConfig {
        n_queries: S,
        query_dim: D,
        token_dim: C,
        out_dim: OUT,
        dropout: 0.0,
        intra_norm: true,
        ..Default::default()
    };
    let mut v = Vlaq::new(&cfg, 0, dev).unwrap();
    v.token_proj = Some(linear(sd, "vlaq.token_proj", dev));
    v.q_k = Param::from_tensor(get(sd, "vlaq.q_k", dev));
    v.out_proj = linear(sd, "vlaq.out_proj", dev);
    v
}

#[test]
fn vlaq_matches_the_official_module() {
    let dev = Device::flex();
    let sd = fixture();
    let v = vlaq(&sd, &dev);
    let tokens: Tensor<3> = get(&sd, "vlaq.tokens", &dev);
    let bias: Tensor<3> = get(&sd, "vlaq.q_bias", &dev);
    assert_eq!(tokens.dims(), [B, N, C]);
    assert_close(v.forward(tokens.clone(), None, Some(bias)).unwrap(), get(&sd, "vlaq.out", &dev), "VLAQ with q_bias");
    assert_close(v.forward(tokens, None, None).unwrap(), get(&sd, "vlaq.out_nobias", &dev), "VLAQ");
}

#[test]
fn deltaq_and_clamp_match_the_official_module() {
    let dev = Device::flex();
    let sd = fixture();
    let v = vlaq(&sd, &dev);
    let cfg = DeltaQConfig { state_dim: C, rank: R, alpha_init: 0.5, ..Default::default() };
    let mut dq = DeltaQ::new(&cfg, S, D, 0, &dev).unwrap();
    dq.w_down = linear(&sd, "deltaq.w_down", &dev);
    dq.w_up_q = linear(&sd, "deltaq.w_up_q", &dev);
    let e: Tensor<2> = get(&sd, "deltaq.e_fuse", &dev);
    assert_close(dq.raw(e.clone()), get(&sd, "deltaq.raw", &dev), "DeltaQ raw");
    assert_close(dq.forward(e.clone(), v.queries()), get(&sd, "deltaq.out", &dev), "scaled shift");
    dq.alpha = Param::from_tensor(Tensor::from_floats([50.0f32], &dev));
    assert_close(dq.forward(e, v.queries()), get(&sd, "deltaq.out_big", &dev), "clamped shift");
}

#[test]
fn ode_fusion_matches_the_official_module() {
    let dev = Device::flex();
    let sd = fixture();
    let cfg = OdeFusionConfig { dim: C, image_dims: vec![C; 3], lidar_dims: vec![C; 3], ..Default::default() };
    let mut f = OdeFusion::new(&cfg, 0, &dev).unwrap();
    for (i, b) in f.blocks.iter_mut().enumerate() {
        b.func = linear(&sd, &format!("fusion.blocks.{i}"), &dev);
    }
    // The official forward_state takes m_l = image + LiDAR summaries; give it as image only.
    let m: Vec<Tensor<2>> = (0..3).map(|i| get(&sd, &format!("fusion.m{i}"), &dev)).collect();
    assert_close(f.forward(Some(&m), None).unwrap(), get(&sd, "fusion.out", &dev), "ODE fusion");
}

#[test]
fn gem_matches_the_official_module() {
    let dev = Device::flex();
    let sd = fixture();
    let gem = Gem::new(&GemConfig { token_dim: C, out_dim: 2, p: 3.0, mlp: false }, 0, &dev).unwrap();
    let grid: Tensor<4> = get(&sd, "gem.grid", &dev);
    let tokens = grid.reshape([B, C, 6]).swap_dims(1, 2);
    assert_close(gem.pool(tokens, None), get(&sd, "gem.out", &dev), "GeM");
}
