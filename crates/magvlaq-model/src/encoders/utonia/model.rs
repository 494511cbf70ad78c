//! The Utonia encoder: stem, then stages of (grid pooling,) blocks; features of selected
//! stages with their coordinates and per-cloud offsets.

use crate::encoders::FrozenPrecision;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor, TensorData};

use super::block::Block;
use super::config::UtoniaConfig;
use super::drop_path::{block_rates, DropPathDraw};
use super::fast::{FastBlock, RopeTable, Workspace};
use super::geometry::{StageGeometry, UtoniaBatch};
use super::pooling::GridPooling;
use crate::error::{ModelError, Result};
use crate::init::{linear, SeededRng};
use crate::kernels::autodiff::on_flex;
use crate::kernels::dense::tensor_values;
use crate::kernels::needs_grad;

/// The stem: `Linear(9 -> C0) -> LN -> GELU` (state-dict `embedding.stem.{linear,norm}`).
#[derive(Module, Debug)]
pub struct Embedding {
    /// Linear 9 -> C0.
    pub linear: Linear,
    /// LayerNorm over C0.
    pub norm: LayerNorm,
    /// `[1, C0]` masked-modelling token of the released weights (unused by the encoder).
    pub mask_token: Option<Param<Tensor<2>>>,
}

impl Embedding {
    /// x: [N, 9] -> [N, C0]
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        gelu(self.norm.forward(self.linear.forward(x)))
    }
}

/// One stage: grid pooling (stages 1..) and blocks (state-dict `enc.enc{s}`).
#[derive(Module, Debug)]
pub struct Stage {
    /// Pooling from the previous stage.
    pub down: Option<GridPooling>,
    /// Blocks.
    pub blocks: Vec<Block>,
}

/// Features of one stage.
#[derive(Debug, Clone)]
pub struct StageOutput {
    /// Stage index.
    pub stage: usize,
    /// `[N_s, C_s]` features, cloud after cloud, in the stage's voxel order.
    pub feat: Tensor<2>,
    /// `[N_s]` scaled coordinates (pooled stages: mean of the merged input points).
    pub coord: Vec<[f32; 3]>,
    /// `[N_s]` voxel coordinates at this stage's resolution.
    pub grid: Vec<[u32; 3]>,
    /// Cumulative ends of the clouds in `feat` (Pointcept's `offset`).
    pub offsets: Vec<usize>,
}

impl StageOutput {
    /// Row range of cloud `b` in `feat`.
    pub fn cloud_range(&self, b: usize) -> std::ops::Range<usize> {
        let start = if b == 0 { 0 } else { self.offsets[b - 1] };
        start..self.offsets[b]
    }
}

/// Utonia / PTv3 mode 3, encoder only.
#[derive(Module, Debug)]
pub struct Utonia {
    /// Stem.
    pub embedding: Embedding,
    /// Stages.
    pub stages: Vec<Stage>,
    /// The architecture.
    #[module(skip)]
    pub config: UtoniaConfig,
    /// The arithmetic of frozen blocks on the fused path (f32 unless set).
    #[module(skip)]
    pub frozen_precision: FrozenPrecision,
}

impl Utonia {
    /// A randomly initialised encoder of `config`, its weights drawn from `seed` (the same
    /// seed gives the same model).
    pub fn new(config: &UtoniaConfig, seed: u64, device: &Device) -> Result<Self> {
        config.validate()?;
        let mut rng = SeededRng::new(seed);
        let rng = &mut rng;
        let c0 = config.channels[0];
        let embedding = Embedding {
            linear: linear(config.in_channels, c0, rng, device),
            norm: LayerNormConfig::new(c0).with_epsilon(config.layer_norm_eps).init(device),
            mask_token: config.mask_token.then(|| Initializer::Zeros.init([1, c0], device)),
        };
        let mut stages = Vec::with_capacity(config.stages());
        for s in 0..config.stages() {
            let down = (s > 0).then(|| {
                GridPooling::new(config.channels[s - 1], config.channels[s], config.layer_norm_eps, rng, device)
            });
            let blocks = (0..config.depths[s]).map(|i| Block::new(config, s, i, rng, device)).collect();
            stages.push(Stage { down, blocks });
        }
        Ok(Self { embedding, stages, config: config.clone(), frozen_precision: FrozenPrecision::default() })
    }

    /// The encoder with its frozen blocks' dense layers computing in `precision`.
    pub fn with_frozen_precision(mut self, precision: FrozenPrecision) -> Self {
        self.frozen_precision = precision;
        self
    }

    /// Errors unless `out_stages` is a non-empty list of stages of this model.
    pub fn check_stages(&self, out_stages: &[usize]) -> Result<()> {
        let n = self.stages.len();
        if out_stages.is_empty() || out_stages.iter().any(|&s| s >= n) {
            return Err(ModelError::Config(format!("output stages {out_stages:?} must be a non-empty list below {n}")));
        }
        Ok(())
    }

    /// Runs stage `s` (its pooling, then its blocks) on the voxels of `geo`.
    /// x: [N_{s-1}, C_{s-1}] (stage 0: [N_0, C_0] from the stem) -> [N_s, C_s]
    pub fn run_stage(&self, s: usize, x: Tensor<2>, geo: &StageGeometry) -> Result<Tensor<2>> {
        self.run_stage_dropping(s, x, geo, None)
    }

    /// As [`run_stage`](Self::run_stage) in a training forward with stochastic depth:
    /// `drop` = (the draw, the rate at the last block; see [`super::drop_path`]).
    /// x: [N_{s-1}, C_{s-1}] -> [N_s, C_s]
    pub fn run_stage_dropping(
        &self,
        s: usize,
        x: Tensor<2>,
        geo: &StageGeometry,
        drop: Option<(DropPathDraw, f32)>,
    ) -> Result<Tensor<2>> {
        let stage = &self.stages[s];
        let mut x = match (&stage.down, &geo.pooled_from) {
            (Some(down), Some(clusters)) => down.forward(x, clusters)?,
            (None, None) => x,
            _ => return Err(ModelError::Internal(format!("stage {s}: pooling and geometry disagree"))),
        };
        let [n, c] = x.dims();
        if n != geo.len() || c != self.config.channels[s] {
            return Err(ModelError::shape([geo.len(), self.config.channels[s]], [n, c]));
        }
        let dropping = drop.filter(|(_, rate)| *rate > 0.0);
        if x.is_tracked() || !on_flex(&x) || needs_grad(&stage.blocks) || dropping.is_some() {
            let first_block: usize = self.config.depths[..s].iter().sum();
            let rates = dropping.map(|(_, rate)| block_rates(rate, &self.config.depths));
            for (i, block) in stage.blocks.iter().enumerate() {
                let b = dropping.zip(rates.as_ref()).map(|((draw, _), r)| (draw, first_block + i, r[s][i]));
                x = block.forward_dropping(x, geo, b);
            }
            return Ok(x);
        }
        // Nothing to differentiate: the fused path on plain buffers.
        let device = x.device();
        let mut values = tensor_values(x)?;
        let mut rope: Option<(Vec<f32>, RopeTable)> = None;
        let mut workspace = Workspace::default();
        for block in &stage.blocks {
            let inv_freq = tensor_values(block.attn.rope.inv_freq.val())?;
            if rope.as_ref().is_none_or(|(f, _)| *f != inv_freq) {
                rope = Some((inv_freq.clone(), RopeTable::new(&geo.coord, &inv_freq)));
            }
            if let Some((_, table)) = &rope {
                FastBlock::new(block, self.config.layer_norm_eps, self.frozen_precision)?.forward(
                    &mut values,
                    geo,
                    table,
                    &mut workspace,
                );
            }
        }
        Ok(Tensor::from_data(TensorData::new(values, [n, c]), &device))
    }

    /// Stage outputs of `out_stages` (in that order) for a batch whose geometry covers
    /// the last of them.
    pub fn forward(&self, batch: &UtoniaBatch, out_stages: &[usize]) -> Result<Vec<StageOutput>> {
        self.check_stages(out_stages)?;
        let last = out_stages.iter().copied().max().unwrap_or(0);
        Ok(self.forward_from(batch, 0, self.embedding.forward(batch.feat.clone()), out_stages, last)?.0)
    }

    /// Continues a forward pass: `x` is the input of stage `first` (the stem output when
    /// `first` is 0, else the output of stage `first - 1`); runs stages `first..=last` and
    /// returns the outputs of `out_stages` inside that range and the output of stage `last`.
    pub fn forward_from(
        &self,
        batch: &UtoniaBatch,
        first: usize,
        x: Tensor<2>,
        out_stages: &[usize],
        last: usize,
    ) -> Result<(Vec<StageOutput>, Tensor<2>)> {
        self.forward_from_dropping(batch, first, x, out_stages, last, None)
    }

    /// As [`forward_from`](Self::forward_from) in a training forward with stochastic
    /// depth (`drop`: the draw and the rate at the last block).
    pub fn forward_from_dropping(
        &self,
        batch: &UtoniaBatch,
        first: usize,
        mut x: Tensor<2>,
        out_stages: &[usize],
        last: usize,
        drop: Option<(DropPathDraw, f32)>,
    ) -> Result<(Vec<StageOutput>, Tensor<2>)> {
        if last >= batch.stages.len() || last >= self.stages.len() {
            return Err(ModelError::Input(format!(
                "stage {last} requested; the batch has geometry for {} stages",
                batch.stages.len()
            )));
        }
        let mut kept = Vec::new();
        for s in first..=last {
            let geo = &batch.stages[s];
            x = self.run_stage_dropping(s, x, geo, drop)?;
            if out_stages.contains(&s) {
                kept.push(StageOutput {
                    stage: s,
                    feat: x.clone(),
                    coord: geo.coord.clone(),
                    grid: geo.grid.clone(),
                    offsets: geo.offsets.clone(),
                });
            }
        }
        let ordered = out_stages.iter().filter_map(|s| kept.iter().find(|o| o.stage == *s).cloned()).collect();
        Ok((ordered, x))
    }
}
