//! Neural-ODE fusion of RGB and LiDAR (REFERENCE 2.1, from AGPlace):
//!
//! For each scale l: m_l = h_l^I(mean(Z^I_l)) + h_l^P(mean(Z^P_l)).
//! Deep to shallow: gamma = 0; for l = L..1: gamma = ODEBlock_l(gamma + m_l), where an
//! ODEBlock integrates dx/dt = ReLU(W x + b) on t in [0, 1] (fixed-step Euler, step 0.1,
//! or RK4) and keeps the final state. e_fuse = the final gamma. Backpropagation runs
//! through the solver steps (discretise-then-optimise, like torchdiffeq's `odeint`).

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::init::{linear, SeededRng};

/// The fixed-step solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OdeSolver {
    /// Explicit Euler (the reference's `odeint_method: euler`).
    #[default]
    Euler,
    /// Classic fourth-order Runge-Kutta.
    Rk4,
}

/// Fusion hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OdeFusionConfig {
    /// State width (256).
    pub dim: usize,
    /// Per-scale input widths of the image and LiDAR summaries (identity where == dim).
    pub image_dims: Vec<usize>,
    pub lidar_dims: Vec<usize>,
    pub solver: OdeSolver,
    /// Integration step on [0, 1] (0.1 -> 10 steps).
    pub step: f64,
    /// Detach e_fuse before it conditions the queries (the reference does).
    pub detach_state: bool,
}

impl Default for OdeFusionConfig {
    fn default() -> Self {
        Self {
            dim: 256,
            image_dims: vec![256; 3],
            lidar_dims: vec![256; 3],
            solver: OdeSolver::Euler,
            step: 0.1,
            detach_state: true,
        }
    }
}

/// dx/dt = ReLU(W x + b), no time input.
#[derive(Module, Debug)]
pub struct OdeBlock {
    pub func: Linear,
    pub steps: usize,
    pub rk4: bool,
}

impl OdeBlock {
    fn f(&self, x: Tensor<2>) -> Tensor<2> {
        relu(self.func.forward(x))
    }

    /// Integrates from t = 0 to 1. x: [B, C] -> [B, C]
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let h = 1.0 / self.steps as f64;
        let mut x = x;
        for _ in 0..self.steps {
            x = if self.rk4 {
                let k1 = self.f(x.clone());
                let k2 = self.f(x.clone() + k1.clone().mul_scalar(h / 2.0));
                let k3 = self.f(x.clone() + k2.clone().mul_scalar(h / 2.0));
                let k4 = self.f(x.clone() + k3.clone().mul_scalar(h));
                x + (k1 + k2.mul_scalar(2.0) + k3.mul_scalar(2.0) + k4).mul_scalar(h / 6.0)
            } else {
                let dx = self.f(x.clone());
                x + dx.mul_scalar(h)
            };
        }
        x
    }
}

/// The deep-to-shallow ODE fusion.
#[derive(Module, Debug)]
pub struct OdeFusion {
    /// h_l^I per scale (None = identity).
    pub image_proj: Vec<Option<Linear>>,
    /// h_l^P per scale.
    pub lidar_proj: Vec<Option<Linear>>,
    /// One ODE block per scale, separate weights.
    pub blocks: Vec<OdeBlock>,
    pub dim: usize,
    pub detach_state: bool,
}

impl OdeFusion {
    pub fn new(cfg: &OdeFusionConfig, seed: u64, device: &Device) -> Result<Self> {
        let scales = cfg.image_dims.len();
        if scales == 0 || cfg.lidar_dims.len() != scales {
            return Err(ModelError::Config(format!(
                "ODE fusion needs the same number (> 0) of image and LiDAR scales, got {} and {}",
                scales,
                cfg.lidar_dims.len()
            )));
        }
        if !(cfg.step > 0.0 && cfg.step <= 1.0) {
            return Err(ModelError::Config(format!("ODE step {} must be in (0, 1]", cfg.step)));
        }
        let steps = (1.0 / cfg.step).round().max(1.0) as usize;
        let mut rng = SeededRng::new(seed);
        let proj = |d: usize, rng: &mut SeededRng| (d != cfg.dim).then(|| linear(d, cfg.dim, rng, device));
        let image_proj = cfg.image_dims.iter().map(|d| proj(*d, &mut rng)).collect();
        let lidar_proj = cfg.lidar_dims.iter().map(|d| proj(*d, &mut rng)).collect();
        let blocks = (0..scales)
            .map(|_| OdeBlock {
                func: linear(cfg.dim, cfg.dim, &mut rng, device),
                steps,
                rk4: cfg.solver == OdeSolver::Rk4,
            })
            .collect();
        Ok(Self { image_proj, lidar_proj, blocks, dim: cfg.dim, detach_state: cfg.detach_state })
    }

    /// Number of scales.
    pub fn scales(&self) -> usize {
        self.blocks.len()
    }

    /// The fused state from per-scale summaries (shallow first). A missing modality
    /// contributes no term (sensor failure), never zeros through a projection.
    /// image: L x [B, C_l^I], lidar: L x [B, C_l^P] -> e_fuse [B, dim]
    pub fn forward(&self, image: Option<&[Tensor<2>]>, lidar: Option<&[Tensor<2>]>) -> Result<Tensor<2>> {
        let l = self.scales();
        for (name, v) in [("image", image), ("lidar", lidar)] {
            if let Some(v) = v {
                if v.len() != l {
                    return Err(ModelError::shape(format!("{l} {name} scales"), v.len()));
                }
            }
        }
        let b = image
            .or(lidar)
            .and_then(|v| v.first())
            .map(|t| t.dims()[0])
            .ok_or_else(|| ModelError::Input("ODE fusion needs at least one modality".into()))?;
        let device = image
            .or(lidar)
            .and_then(|v| v.first())
            .map(|t| t.device())
            .ok_or_else(|| ModelError::Input("ODE fusion needs at least one modality".into()))?;
        let apply = |p: &Option<Linear>, x: Tensor<2>| match p {
            Some(p) => p.forward(x),
            None => x,
        };
        let mut gamma = Tensor::<2>::zeros([b, self.dim], &device);
        for i in (0..l).rev() {
            let mut m = Tensor::<2>::zeros([b, self.dim], &device);
            if let Some(img) = image {
                m = m + apply(&self.image_proj[i], img[i].clone());
            }
            if let Some(pts) = lidar {
                m = m + apply(&self.lidar_proj[i], pts[i].clone());
            }
            let [mb, md] = m.dims();
            if [mb, md] != [b, self.dim] {
                return Err(ModelError::shape([b, self.dim], [mb, md]));
            }
            gamma = self.blocks[i].forward(gamma + m);
        }
        Ok(if self.detach_state { gamma.detach() } else { gamma })
    }
}
