//! The LiDAR encoder used by the model: Utonia with an adaptation mode and a list of output
//! stages. Stages before the first trainable one run without a graph.

use burn::module::Module;
use burn::tensor::Device;
use magvlaq_data::lidar::UtoniaInput;
use serde::{Deserialize, Serialize};

use super::config::MAGVLAQ_OUT_STAGES;
use super::drop_path::{check_rate, DropPathDraw};
use super::geometry::UtoniaBatch;
use super::model::{StageOutput, Utonia};
use crate::error::{ModelError, Result};

/// Stages trained in MAG-VLAQ's default setting.
pub const DEFAULT_TRAINABLE_STAGES: usize = 1;

/// Which parameters of a pretrained Utonia train. The RoPE frequencies (a buffer in the
/// reference) never train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UtoniaAdapt {
    /// Nothing trains.
    Frozen,
    /// The last k stages (their pooling and blocks) train; the default is k = 1.
    LastStages(usize),
    /// Everything trains.
    Full,
}

impl Default for UtoniaAdapt {
    fn default() -> Self {
        UtoniaAdapt::LastStages(DEFAULT_TRAINABLE_STAGES)
    }
}

impl UtoniaAdapt {
    /// The first stage with trainable parameters (`stages` when none); the stem trains only
    /// in [`UtoniaAdapt::Full`].
    pub fn first_trainable_stage(&self, stages: usize) -> usize {
        match self {
            UtoniaAdapt::Frozen => stages,
            UtoniaAdapt::LastStages(k) => stages.saturating_sub(*k),
            UtoniaAdapt::Full => 0,
        }
    }

    /// Freezes `model`, then unfreezes what this mode trains.
    pub fn apply(&self, model: Utonia) -> Result<Utonia> {
        let n = model.stages.len();
        if let UtoniaAdapt::LastStages(k) = self {
            if *k > n {
                return Err(ModelError::Config(format!("last {k} of {n} stages")));
            }
        }
        let first = self.first_trainable_stage(n);
        let mut model = model.no_grad();
        if matches!(self, UtoniaAdapt::Full) {
            model.embedding = model.embedding.set_require_grad(true);
        }
        let stages = std::mem::take(&mut model.stages);
        model.stages = stages
            .into_iter()
            .enumerate()
            .map(|(s, st)| if s >= first { st.set_require_grad(true) } else { st })
            .collect();
        for stage in &mut model.stages {
            for block in &mut stage.blocks {
                block.attn.rope = block.attn.rope.clone().no_grad();
            }
        }
        Ok(model)
    }
}

/// Utonia + adaptation + output stages.
#[derive(Module, Debug)]
pub struct UtoniaEncoder {
    /// The network (parameters frozen per `mode`).
    pub model: Utonia,
    /// Stages whose features are returned, in order.
    #[module(skip)]
    pub out_stages: Vec<usize>,
    /// The adaptation mode applied.
    #[module(skip)]
    pub mode: UtoniaAdapt,
    /// Whether the stem (the input embedding) trains too (`lidar.train_stem`; the
    /// official `UtoniaFE` always unfreezes it): the whole network then runs with a graph.
    #[module(skip)]
    pub train_stem: bool,
    /// Stochastic depth at the last block in training forwards (`lidar.drop_path`; the
    /// official 0.1), applied in the stages that run with a graph.
    #[module(skip)]
    pub drop_path: f32,
}

impl UtoniaEncoder {
    /// Applies `mode`; `out_stages` defaults to MAG-VLAQ's (0, 2, 4), clipped to the
    /// model's stages when it has fewer than five.
    pub fn new(model: Utonia, mode: UtoniaAdapt, out_stages: Option<Vec<usize>>) -> Result<Self> {
        let n = model.stages.len();
        let out_stages = out_stages.unwrap_or_else(|| {
            let s: Vec<usize> = MAGVLAQ_OUT_STAGES.iter().copied().filter(|&s| s < n).collect();
            if s.is_empty() {
                vec![n - 1]
            } else {
                s
            }
        });
        model.check_stages(&out_stages)?;
        let model = mode.apply(model)?;
        Ok(Self { model, out_stages, mode, train_stem: false, drop_path: 0.0 })
    }

    /// With the stem trainable (`train_stem`) and stochastic depth `drop_path` (the rate at
    /// the last block, in [0, 1)) in training forwards.
    pub fn with_training(mut self, train_stem: bool, drop_path: f32) -> Result<Self> {
        self.drop_path = check_rate(drop_path)?;
        self.train_stem = train_stem;
        if train_stem {
            self.model.embedding = self.model.embedding.set_require_grad(true);
        }
        Ok(self)
    }

    /// Stages `0..frozen_prefix()` have no trainable parameters and nothing trainable
    /// before them (a trainable stem makes it 0).
    pub fn frozen_prefix(&self) -> usize {
        if self.train_stem {
            return 0;
        }
        let last = self.out_stages.iter().copied().max().unwrap_or(0);
        self.mode.first_trainable_stage(self.model.stages.len()).min(last + 1)
    }

    /// Batches `inputs` and encodes them; see [`UtoniaEncoder::encode`].
    pub fn tokens(&self, inputs: &[UtoniaInput], device: &Device) -> Result<Vec<StageOutput>> {
        self.tokens_dropping(inputs, device, None)
    }

    /// As [`tokens`](Self::tokens); `draw` makes it a training forward with this
    /// encoder's stochastic depth (None: an evaluation forward).
    pub fn tokens_dropping(
        &self,
        inputs: &[UtoniaInput],
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<Vec<StageOutput>> {
        let last = self.out_stages.iter().copied().max().unwrap_or(0);
        let batch = UtoniaBatch::new(inputs, &self.model.config, last + 1, device)?;
        self.encode_dropping(&batch, draw)
    }

    /// Features of the output stages, each `[N_s, C_s]` with coordinates and offsets. The
    /// frozen prefix runs first and its result is detached, so no graph is kept for it.
    pub fn encode(&self, batch: &UtoniaBatch) -> Result<Vec<StageOutput>> {
        self.encode_dropping(batch, None)
    }

    /// As [`encode`](Self::encode); `draw` drops points of the residual branches of the
    /// stages that run with a graph (the frozen prefix runs without, as evaluation).
    pub fn encode_dropping(&self, batch: &UtoniaBatch, draw: Option<DropPathDraw>) -> Result<Vec<StageOutput>> {
        let last = self.out_stages.iter().copied().max().unwrap_or(0);
        let prefix = self.frozen_prefix();
        let drop = draw.filter(|_| self.drop_path > 0.0).map(|d| (d, self.drop_path));
        let stem = self.model.embedding.forward(batch.feat.clone());
        if prefix == 0 {
            return Ok(self.model.forward_from_dropping(batch, 0, stem, &self.out_stages, last, drop)?.0);
        }
        let (mut frozen, x) = self.model.forward_from(batch, 0, stem.detach(), &self.out_stages, prefix - 1)?;
        for o in &mut frozen {
            o.feat = o.feat.clone().detach();
        }
        let rest = if prefix <= last {
            self.model.forward_from_dropping(batch, prefix, x.detach(), &self.out_stages, last, drop)?.0
        } else {
            Vec::new()
        };
        Ok(self
            .out_stages
            .iter()
            .filter_map(|s| frozen.iter().chain(rest.iter()).find(|o| o.stage == *s).cloned())
            .collect())
    }
}
