//! Patch embedding, CLS and register tokens, and the resized position embedding.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

use super::bicubic::{resize_bicubic, resize_bicubic_antialias};
use super::config::{Dinov2Config, PosInterpolation};
use super::TokenGrid;
use crate::error::{ModelError, Result};
use crate::init::{normal_tensor, tensor, uniform_values, SeededRng};

/// Input channels (RGB).
pub const IN_CHANNELS: usize = 3;
/// Std of the truncated-normal-like init of tokens and position embeddings.
const TOKEN_INIT_STD: f64 = 0.02;

/// The embedding stage: patches -> tokens, plus CLS, registers and positions.
#[derive(Module, Debug)]
pub struct Embeddings {
    /// Patch projection as a matrix: `[3 * p * p, C]`, rows in PyTorch's conv-weight order
    /// (channel, row, column).
    pub patch_weight: Param<Tensor<2>>,
    /// Patch projection bias `[C]`.
    pub patch_bias: Param<Tensor<1>>,
    /// `[1, 1, C]`.
    pub cls_token: Param<Tensor<3>>,
    /// `[1, R, C]` (only when R > 0).
    pub register_tokens: Option<Param<Tensor<3>>>,
    /// `[1, 1 + G * G, C]` for the stored G x G grid.
    pub position_embeddings: Param<Tensor<3>>,
    /// Patch side.
    pub patch_size: usize,
    /// Stored grid side G.
    pub pos_grid: usize,
    /// Position resize rule.
    #[module(skip)]
    pub interpolation: PosInterpolation,
}

impl Embeddings {
    /// Random initialisation drawn from `rng` (weights are normally loaded afterwards).
    pub fn new(config: &Dinov2Config, rng: &mut SeededRng, device: &Device) -> Self {
        let c = config.dim;
        let p = config.patch_size;
        let fan_in = IN_CHANNELS * p * p;
        let bound = 1.0 / (fan_in as f64).sqrt();
        let positions = 1 + config.pos_grid * config.pos_grid;
        let patch_weight = tensor(uniform_values(fan_in * c, bound, rng), [fan_in, c], device);
        let cls_token = normal_tensor([1, 1, c], TOKEN_INIT_STD, rng, device);
        let register_tokens = (config.num_registers > 0)
            .then(|| normal_tensor([1, config.num_registers, c], TOKEN_INIT_STD, rng, device));
        Self {
            patch_weight: Param::from_tensor(patch_weight),
            patch_bias: Param::from_tensor(Tensor::zeros([c], device)),
            cls_token: Param::from_tensor(cls_token),
            register_tokens: register_tokens.map(Param::from_tensor),
            position_embeddings: Param::from_tensor(normal_tensor([1, positions, c], TOKEN_INIT_STD, rng, device)),
            patch_size: p,
            pos_grid: config.pos_grid,
            interpolation: config.pos_interpolation,
        }
    }

    /// The grid of an input image, or a shape error when H or W is not a multiple of the
    /// patch size.
    pub fn grid(&self, dims: [usize; 4], prefix: usize) -> Result<TokenGrid> {
        let [_, channels, h, w] = dims;
        let p = self.patch_size;
        if channels != IN_CHANNELS || h == 0 || w == 0 || h.checked_rem(p) != Some(0) || w.checked_rem(p) != Some(0) {
            return Err(ModelError::Shape {
                expected: format!("[B, {IN_CHANNELS}, H, W] with H, W positive multiples of {p}"),
                found: format!("{dims:?}"),
            });
        }
        Ok(TokenGrid { prefix, h: h / p, w: w / p })
    }

    /// Position embeddings of the patch grid, resized bicubically.
    /// -> [h * w, C]
    pub fn patch_positions(&self, gh: usize, gw: usize) -> Tensor<2> {
        let pos = self.position_embeddings.val();
        let [_, n, c] = pos.dims();
        let g = self.pos_grid;
        let grid = pos.narrow(1, 1, n - 1).reshape([g, g, c]);
        if gh == g && gw == g {
            return grid.reshape([g * g, c]);
        }
        let grid = grid.permute([2, 0, 1]);
        let resized = match self.interpolation {
            PosInterpolation::Size => resize_bicubic(grid, [gh, gw], [g as f64 / gh as f64, g as f64 / gw as f64]),
            PosInterpolation::ScaleOffset(offset) => {
                let steps = [g as f64 / (gh as f64 + offset), g as f64 / (gw as f64 + offset)];
                resize_bicubic(grid, [gh, gw], steps)
            }
            PosInterpolation::SizeAntialias => resize_bicubic_antialias(grid, [gh, gw]),
        };
        resized.reshape([c, gh * gw]).transpose()
    }

    /// images: [B, 3, H, W] -> [B, 1 + R + h * w, C] (CLS, registers, patches)
    pub fn forward(&self, images: Tensor<4>, grid: TokenGrid) -> Tensor<3> {
        let [b, _, _, _] = images.dims();
        let p = self.patch_size;
        let (gh, gw) = (grid.h, grid.w);
        // [B, 3, gh, p, gw, p] -> [B, gh, gw, 3, p, p] -> [B, N, 3pp]
        let patches = images.reshape([b, IN_CHANNELS, gh, p, gw, p]).permute([0, 2, 4, 1, 3, 5]).reshape([
            b,
            gh * gw,
            IN_CHANNELS * p * p,
        ]);
        let weight = self.patch_weight.val().unsqueeze::<3>();
        let bias = self.patch_bias.val().unsqueeze::<3>();
        let pos = self.position_embeddings.val();
        let c = pos.dims()[2];
        let cls_pos = pos.narrow(1, 0, 1);
        let patch_pos = self.patch_positions(gh, gw).unsqueeze::<3>();
        let tokens = patches.matmul(weight) + bias + patch_pos;
        let cls = (self.cls_token.val() + cls_pos).expand([b, 1, c]);
        let mut parts = vec![cls];
        if let Some(registers) = &self.register_tokens {
            let r = registers.val();
            let n = r.dims()[1];
            parts.push(r.expand([b, n, c]));
        }
        parts.push(tokens);
        Tensor::cat(parts, 1)
    }
}
