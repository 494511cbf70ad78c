//! Shared test helpers: fixtures and tiny models.
#![allow(dead_code)]

use std::path::PathBuf;

use magvlaq_model::burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::encoders::dinov2::{Dinov2, Dinov2Config, FfnKind, PosInterpolation};
use magvlaq_model::weights::state_dict::{read_safetensors, RawTensor, StateDict};

/// Fixture grid of the tiny models (image_size 98).
pub const TINY_POS_GRID: usize = 7;

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

pub fn load(name: &str) -> StateDict {
    read_safetensors(&fixture(name)).expect("fixture readable")
}

pub fn tensor<const D: usize>(t: &RawTensor, device: &Device) -> Tensor<D> {
    let shape: [usize; D] = t.shape.clone().try_into().expect("rank");
    Tensor::from_data(TensorData::new(t.data.clone(), shape), device)
}

/// A torch `nn.Linear` of a fixture (`{prefix}.weight` `[out, in]`, `{prefix}.bias`) as a
/// burn Linear (`[in, out]`).
pub fn torch_linear(sd: &StateDict, prefix: &str, device: &Device) -> magvlaq_model::burn::nn::Linear {
    use magvlaq_model::burn::module::Param;
    let w: Tensor<2> = tensor(&sd[&format!("{prefix}.weight")], device);
    magvlaq_model::burn::nn::Linear {
        weight: Param::from_tensor(w.transpose()),
        bias: Some(Param::from_tensor(tensor(&sd[&format!("{prefix}.bias")], device))),
    }
}

pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32")
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// The fixture families' architecture.
pub fn tiny_config(family: &str) -> Dinov2Config {
    let ffn = if family == "swiglu" { FfnKind::SwiGlu } else { FfnKind::Mlp };
    let mut c = Dinov2Config::custom(24, 3, 2, ffn);
    c.pos_grid = TINY_POS_GRID;
    if family == "reg4" {
        c.num_registers = 4;
        c.pos_interpolation = PosInterpolation::SizeAntialias;
    }
    c
}

/// A random tiny model (no fixture) with the given width and depth.
pub fn random_model(depth: usize, device: &Device) -> Dinov2 {
    let mut c = Dinov2Config::custom(16, depth, 2, FfnKind::Mlp);
    c.pos_grid = 4;
    // Seeds the random inputs and perturbations the caller draws next; the weights follow
    // the seed argument of the constructor.
    device.seed(7);
    Dinov2::new(&c, 7, device).expect("valid config")
}

/// A deterministic structured image batch [B, 3, H, W] (gradients and a disc), roughly
/// ImageNet-normalised.
pub fn structured_batch(b: usize, h: usize, w: usize, device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(b * 3 * h * w);
    for n in 0..b {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
                    let disc = (fx - 0.6 - 0.1 * n as f32).powi(2) + (fy - 0.4).powi(2) < 0.04;
                    let base = match c {
                        0 => fx,
                        1 => fy,
                        _ => 0.5 + 0.5 * (x as f32 / 5.0).sin() * (y as f32 / 7.0).cos(),
                    };
                    let val = if disc { [0.95, 0.1, 0.15][c] } else { base };
                    v.push((val - 0.45) / 0.226);
                }
            }
        }
    }
    Tensor::from_data(TensorData::new(v, [b, 3, h, w]), device)
}

/// Writes a little-endian f32 C-order .npy file.
pub fn write_npy(path: &std::path::Path, shape: &[usize], data: &[f32]) {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let tuple = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {tuple}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, out).expect("write npy");
}

/// Reads a little-endian f32 .npy file (v1 header) written by numpy.
pub fn read_npy(path: &std::path::Path) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).expect("read npy");
    let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + hlen]).expect("utf8 header");
    assert!(header.contains("'<f4'"), "f32 npy expected: {header}");
    let shape_txt = header.split("'shape': (").nth(1).and_then(|s| s.split(')').next()).expect("shape");
    let shape = shape_txt.split(',').filter_map(|s| s.trim().parse().ok()).collect();
    let data = bytes[10 + hlen..].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    (shape, data)
}

/// A small head (8-wide tokens, two LiDAR stages, a 10-wide descriptor, ODE-C VLAQ) for
/// checkpoint and error tests.
pub fn small_head_config(seed: u64) -> magvlaq_model::head::HeadConfig {
    use magvlaq_model::aggregate::{DeltaQConfig, VlaqConfig};
    use magvlaq_model::fusion::OdeFusionConfig;
    magvlaq_model::head::HeadConfig {
        token_dim: 8,
        image_dim: 6,
        aerial_dim: 6,
        lidar_dims: vec![4, 5],
        descriptor_dim: 10,
        vlaq: VlaqConfig { n_queries: 3, query_dim: 4, token_dim: 8, out_dim: 10, ..Default::default() },
        deltaq: DeltaQConfig { state_dim: 8, rank: 2, ..Default::default() },
        fusion: OdeFusionConfig { dim: 8, ..Default::default() },
        seed,
        ..Default::default()
    }
}
