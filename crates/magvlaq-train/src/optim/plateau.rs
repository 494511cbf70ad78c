//! ReduceLROnPlateau with torch semantics (relative threshold): after more than
//! `patience` epochs without improvement, every group's rate becomes
//! `max(lr * factor, min_lr)` (changes smaller than `eps` are skipped), then `cooldown`
//! epochs pass before bad epochs count again.

use serde::{Deserialize, Serialize};

use super::adam::GroupedAdam;
use super::exact_f64;
use crate::error::{Result, TrainError};

/// Whether larger (validation recall) or smaller (a loss) metrics are better.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlateauMode {
    #[default]
    Max,
    Min,
}

/// ReduceLROnPlateau settings (REFERENCE section 3: factor 0.5, patience 3; torch
/// defaults otherwise; mode "max" since validation recall is monitored).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlateauSettings {
    pub mode: PlateauMode,
    pub factor: f64,
    pub patience: usize,
    /// Relative improvement needed: `metric > best * (1 + threshold)` in mode max.
    pub threshold: f64,
    pub cooldown: usize,
    pub min_lr: f64,
    /// Rate changes smaller than this are not applied.
    pub eps: f64,
}

impl Default for PlateauSettings {
    fn default() -> Self {
        Self { mode: PlateauMode::Max, factor: 0.5, patience: 3, threshold: 1e-4, cooldown: 0, min_lr: 0.0, eps: 1e-8 }
    }
}

impl PlateauSettings {
    /// 0 < factor < 1; threshold, min_lr and eps non-negative and finite.
    pub fn validate(&self) -> Result<()> {
        if !(self.factor > 0.0 && self.factor < 1.0) {
            return Err(TrainError::Config(format!("plateau factor must lie in (0, 1), got {}", self.factor)));
        }
        for (name, x) in [("threshold", self.threshold), ("min_lr", self.min_lr), ("eps", self.eps)] {
            if !(x.is_finite() && x >= 0.0) {
                return Err(TrainError::Config(format!("plateau {name} must be non-negative and finite, got {x}")));
            }
        }
        Ok(())
    }
}

/// The scheduler and its state (serialisable into the run state; `best` is written as
/// an exact string since it starts at -inf).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReduceLrOnPlateau {
    config: PlateauSettings,
    #[serde(with = "exact_f64")]
    best: f64,
    num_bad_epochs: usize,
    cooldown_counter: usize,
    last_epoch: u64,
}

impl ReduceLrOnPlateau {
    /// The reference's scheduler: mode max, the given factor and patience, torch defaults
    /// otherwise (threshold 1e-4 relative, cooldown 0, min_lr 0).
    pub fn new(factor: f64, patience: usize) -> Result<Self> {
        Self::with_settings(PlateauSettings { factor, patience, ..PlateauSettings::default() })
    }

    pub fn with_settings(config: PlateauSettings) -> Result<Self> {
        config.validate()?;
        let best = match config.mode {
            PlateauMode::Max => f64::NEG_INFINITY,
            PlateauMode::Min => f64::INFINITY,
        };
        Ok(Self { config, best, num_bad_epochs: 0, cooldown_counter: 0, last_epoch: 0 })
    }

    pub fn settings(&self) -> &PlateauSettings {
        &self.config
    }

    /// The best metric so far (-inf / +inf before the first step).
    pub fn best(&self) -> f64 {
        self.best
    }

    pub fn num_bad_epochs(&self) -> usize {
        self.num_bad_epochs
    }

    /// Epochs stepped so far.
    pub fn last_epoch(&self) -> u64 {
        self.last_epoch
    }

    fn is_better(&self, metric: f64) -> bool {
        match self.config.mode {
            PlateauMode::Max => metric > self.best * (self.config.threshold + 1.0),
            PlateauMode::Min => metric < self.best * (1.0 - self.config.threshold),
        }
    }

    /// Records one epoch's metric; true when the rates are due for a reduction (then
    /// apply it with [`apply`](Self::apply), or use [`step_adam`](Self::step_adam)). A NaN
    /// metric counts as no improvement.
    pub fn step(&mut self, metric: f64) -> bool {
        self.last_epoch += 1;
        if self.is_better(metric) {
            self.best = metric;
            self.num_bad_epochs = 0;
        } else {
            self.num_bad_epochs += 1;
        }
        if self.cooldown_counter > 0 {
            self.cooldown_counter -= 1;
            self.num_bad_epochs = 0;
        }
        if self.num_bad_epochs > self.config.patience {
            self.cooldown_counter = self.config.cooldown;
            self.num_bad_epochs = 0;
            return true;
        }
        false
    }

    /// Reduces every group's rate to `max(lr * factor, min_lr)` where that changes it by
    /// more than `eps`; true when some rate changed.
    pub fn apply(&self, adam: &mut GroupedAdam) -> Result<bool> {
        let rates: Vec<(String, f64)> = adam.groups().iter().map(|g| (g.name.clone(), g.lr)).collect();
        let mut changed = false;
        for (name, old) in rates {
            let new = (old * self.config.factor).max(self.config.min_lr);
            if old - new > self.config.eps {
                adam.set_lr(&name, new)?;
                changed = true;
            }
        }
        Ok(changed)
    }

    /// [`step`](Self::step), then [`apply`](Self::apply) when due; true when it reduced.
    pub fn step_adam(&mut self, metric: f64, adam: &mut GroupedAdam) -> Result<bool> {
        if self.step(metric) {
            self.apply(adam)
        } else {
            Ok(false)
        }
    }
}
