//! The paper preset's image branch against the official `ImageFE.forward_dino`
//! (network_mm/image_fe.py) over torch-hub's DinoVisionTransformer, run by
//! tools/make_official_layer_fixtures.py on the tiny weights of mlp.hub.pth: with
//! `pos_resize = torch_hub` (the hub's scale-factor resize of the position grid) and
//! `final_norm = last_block` (only the network's last block final-normed), magvlaq's patch
//! tokens of every block are the official ones; HF's grid resize is another answer.

mod common;

use common::*;
use magvlaq_model::adapt::AdaptMode;
use magvlaq_model::burn::tensor::{Device, Tensor};
use magvlaq_model::encoders::dinov2::{Dinov2, FinalNorm, PosResize};
use magvlaq_model::encoders::ImageEncoder;
use magvlaq_model::weights::load_dinov2;
use magvlaq_model::weights::state_dict::read_pth;

const TOL: f32 = 1e-4;

fn encoder(pos: PosResize, out_blocks: Vec<usize>, device: &Device) -> ImageEncoder {
    let mut config = tiny_config("mlp");
    config.pos_interpolation = pos.interpolation(false);
    let vit = Dinov2::new(&config, 0, device).expect("config");
    let vit = load_dinov2(vit, read_pth(&fixture("mlp.hub.pth"), None).expect("pth")).expect("weights");
    ImageEncoder::new(vit, AdaptMode::Frozen, Some(out_blocks), 0, device)
        .expect("encoder")
        .with_final_norm(FinalNorm::LastBlock)
}

#[test]
fn the_image_branch_is_the_official_image_fe() {
    let device = Device::flex();
    let official = load("official_image_fe.safetensors");
    let x: Tensor<4> = tensor(&official["pixel_values"], &device);
    let tokens = encoder(PosResize::TorchHub, vec![0, 1, 2], &device).tokens(x.clone()).expect("tokens");
    for (i, t) in tokens.into_iter().enumerate() {
        assert_eq!(t.dims(), [2, 6, 24], "block {i}: 2 x 3 patches");
        let err = max_abs_diff(&values(t), &official[&format!("block.{i}")].data);
        assert!(err < TOL, "block {i}: {err}");
    }
    // HF's resize of the 7 x 7 grid to 2 x 3 is another position embedding.
    let hf = encoder(PosResize::Hf, vec![0, 1, 2], &device).tokens(x.clone()).expect("tokens");
    let err = max_abs_diff(&values(hf[0].clone()), &official["block.0"].data);
    assert!(err > 1e-2, "the grid rule matters here: {err}");
    // Without the network's last block, the official code norms none of the kept ones.
    let shallow = encoder(PosResize::TorchHub, vec![0, 1], &device).tokens(x).expect("tokens");
    for (i, t) in shallow.into_iter().enumerate() {
        let err = max_abs_diff(&values(t), &official[&format!("block.{i}")].data);
        assert!(err < TOL, "block {i} alone: {err}");
    }
}
