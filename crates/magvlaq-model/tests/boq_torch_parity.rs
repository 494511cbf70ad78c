//! BoQ against the official Bag-of-Queries PyTorch module (tools/make_boq_fixture.py; its
//! Conv3x3 has only the centre tap, which equals magvlaq's per-token Linear).

use std::path::Path;

use burn::module::Param;
use burn::nn::attention::MultiHeadAttention;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::{Boq, BoqConfig};
use magvlaq_model::weights::state_dict::{read_safetensors, StateDict};

const D: usize = 64;

fn get<const K: usize>(sd: &StateDict, key: &str, dev: &Device) -> Tensor<K> {
    let t = &sd[key];
    let shape: [usize; K] = t.shape.clone().try_into().unwrap();
    Tensor::from_data(TensorData::new(t.data.clone(), shape), dev)
}

/// torch [out, in] weight + bias -> burn Linear [in, out].
fn linear_from(w: Tensor<2>, b: Tensor<1>) -> Linear {
    Linear { weight: Param::from_tensor(w.transpose()), bias: Some(Param::from_tensor(b)) }
}

fn linear(sd: &StateDict, p: &str, dev: &Device) -> Linear {
    linear_from(get(sd, &format!("{p}.weight"), dev), get(sd, &format!("{p}.bias"), dev))
}

fn norm(ln: &mut LayerNorm, sd: &StateDict, p: &str, dev: &Device) {
    ln.gamma = Param::from_tensor(get(sd, &format!("{p}.weight"), dev));
    ln.beta = Some(Param::from_tensor(get(sd, &format!("{p}.bias"), dev)));
}

/// torch MultiheadAttention's packed in_proj [3d, d] -> burn's query/key/value.
fn mha(m: &mut MultiHeadAttention, sd: &StateDict, p: &str, dev: &Device) {
    let w: Tensor<2> = get(sd, &format!("{p}.in_proj_weight"), dev);
    let b: Tensor<1> = get(sd, &format!("{p}.in_proj_bias"), dev);
    let part = |k: usize| linear_from(w.clone().narrow(0, k * D, D), b.clone().narrow(0, k * D, D));
    m.query = part(0);
    m.key = part(1);
    m.value = part(2);
    m.output = linear(sd, &format!("{p}.out_proj"), dev);
}

#[test]
fn boq_matches_the_official_module() {
    let dev = Device::flex();
    let sd =
        read_safetensors(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/head/boq.safetensors")).unwrap();
    let cfg = BoqConfig { token_dim: 12, dim: D, n_queries: 3, n_blocks: 2, row_dim: 2 };
    let mut boq = Boq::new(&cfg, 0, &dev).unwrap();
    boq.proj = linear(&sd, "proj", &dev);
    norm(&mut boq.norm_input, &sd, "norm_input", &dev);
    boq.fc = linear(&sd, "fc", &dev);
    for (i, blk) in boq.blocks.iter_mut().enumerate() {
        let p = format!("blocks.{i}");
        let layer = &mut blk.encoder.layers[0];
        mha(&mut layer.mha, &sd, &format!("{p}.enc_attn"), &dev);
        layer.pwff.linear_inner = linear(&sd, &format!("{p}.linear1"), &dev);
        layer.pwff.linear_outer = linear(&sd, &format!("{p}.linear2"), &dev);
        // Post-norm: torch norm1 follows attention (burn norm_1), norm2 the feed-forward.
        norm(&mut layer.norm_1, &sd, &format!("{p}.norm1"), &dev);
        norm(&mut layer.norm_2, &sd, &format!("{p}.norm2"), &dev);
        mha(&mut blk.self_attn, &sd, &format!("{p}.self_attn"), &dev);
        mha(&mut blk.cross_attn, &sd, &format!("{p}.cross_attn"), &dev);
        norm(&mut blk.norm_q, &sd, &format!("{p}.norm_q"), &dev);
        norm(&mut blk.norm_out, &sd, &format!("{p}.norm_out"), &dev);
        blk.queries = Param::from_tensor(get(&sd, &format!("{p}.queries"), &dev));
    }
    // [B, C, H, W] -> tokens [B, H*W, C], row-major over the grid as torch's flatten(2).
    let x: Tensor<4> = get(&sd, "x", &dev);
    let tokens = x.reshape([2, 12, 6]).swap_dims(1, 2);
    let got = boq.forward(tokens, None).unwrap().into_data().try_to_vec::<f32>().unwrap();
    let want = get::<2>(&sd, "out", &dev).into_data().try_to_vec::<f32>().unwrap();
    assert_eq!(got.len(), want.len());
    let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(err < 1e-5, "max abs error {err}");
}
