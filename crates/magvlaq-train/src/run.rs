//! The run directory: resolved config, dataset, `metrics.jsonl`, per-epoch checkpoints and
//! the state that lets `--resume` continue exactly where the last finished epoch left off.
//!
//! ```text
//! RUN/config.toml          the resolved RunConfig
//! RUN/data.json            the DataSpec
//! RUN/metrics.jsonl        one line per step and per epoch
//! RUN/state.json           the last finished epoch (written last, atomically)
//! RUN/checkpoint/epoch-E/  model.safetensors + model.json, optim.safetensors (+ .json)
//! RUN/best/                model.safetensors + model.json of the best validation epoch
//! RUN/results.json|md      the final test evaluation
//! ```

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::data::DataSpec;
use crate::error::{Result, TrainError};

pub const CONFIG_FILE: &str = "config.toml";
pub const DATA_FILE: &str = "data.json";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const STATE_FILE: &str = "state.json";
pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIM_FILE: &str = "optim.safetensors";
/// The weight average of an epoch checkpoint (`train.ema_decay > 0`).
pub const EMA_FILE: &str = "ema.safetensors";
pub const BEST_DIR: &str = "best";
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// One validation result in the history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub val: Option<BTreeMap<String, f64>>,
    pub score: Option<f64>,
    /// Collapse diagnostics of the validation retrieval (absent in older runs).
    #[serde(default)]
    pub val_diagnostics: Option<crate::diagnostics::Diagnostics>,
}

/// What `state.json` holds after each finished epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished (the next epoch to run).
    pub epochs_done: usize,
    /// Optimisation steps taken.
    pub steps_done: u64,
    pub best_score: Option<f64>,
    pub best_epoch: Option<usize>,
    pub epochs_since_best: usize,
    pub plateau: crate::optim::ReduceLrOnPlateau,
    pub history: Vec<EpochRecord>,
    /// Set when training ended (epochs reached or early stop).
    pub finished: bool,
    /// Why it ended.
    pub stop_reason: Option<String>,
}

/// Paths of a run.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    magvlaq_data::atomic::write_atomic(path, bytes).map_err(|e| TrainError::format(path, e))
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }
    pub fn epoch_dir(&self, epoch: usize) -> PathBuf {
        self.root.join(CHECKPOINT_DIR).join(format!("epoch-{epoch:04}"))
    }
    pub fn best_model(&self) -> PathBuf {
        self.root.join(BEST_DIR).join(MODEL_FILE)
    }

    /// Creates a new run: refuses a folder that already holds one.
    pub fn create(&self, cfg: &RunConfig, data: &DataSpec) -> Result<()> {
        if self.path(CONFIG_FILE).exists() || self.path(STATE_FILE).exists() {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run: pass --resume to continue it, or choose another --run",
                self.root.display()
            )));
        }
        std::fs::create_dir_all(&self.root).map_err(|e| TrainError::io(&self.root, e))?;
        write_atomic(&self.path(CONFIG_FILE), cfg.to_toml()?.as_bytes())?;
        let json = serde_json::to_vec_pretty(data).map_err(|e| TrainError::Config(e.to_string()))?;
        write_atomic(&self.path(DATA_FILE), &json)
    }

    /// The run's resolved config and dataset.
    pub fn load_setup(&self) -> Result<(RunConfig, DataSpec)> {
        let cfg = RunConfig::load(&self.path(CONFIG_FILE), &[])?;
        let path = self.path(DATA_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| TrainError::io(&path, e))?;
        let data = serde_json::from_str(&text).map_err(|e| TrainError::format(&path, e))?;
        Ok((cfg, data))
    }

    pub fn load_state(&self) -> Result<Option<RunState>> {
        let path = self.path(STATE_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| TrainError::io(&path, e))?;
        serde_json::from_str(&text).map(Some).map_err(|e| TrainError::format(&path, e))
    }

    pub fn save_state(&self, state: &RunState) -> Result<()> {
        let json = serde_json::to_vec_pretty(state).map_err(|e| TrainError::Config(e.to_string()))?;
        write_atomic(&self.path(STATE_FILE), &json)
    }

    /// Removes checkpoints other than `keep` (after the state names `keep`).
    pub fn prune_checkpoints(&self, keep: usize) -> Result<()> {
        let dir = self.root.join(CHECKPOINT_DIR);
        let Ok(entries) = std::fs::read_dir(&dir) else { return Ok(()) };
        let keep_dir = self.epoch_dir(keep);
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() && p != keep_dir {
                std::fs::remove_dir_all(&p).map_err(|err| TrainError::io(&p, err))?;
            }
        }
        Ok(())
    }

    /// Removes every epoch checkpoint (the resume state) of a finished run; `best/`, the
    /// results and the history stay. For runs nobody will resume (the demo's): a checkpoint
    /// of the demo model is ~170 MB.
    pub fn remove_checkpoints(&self) -> Result<()> {
        let dir = self.root.join(CHECKPOINT_DIR);
        match std::fs::remove_dir_all(&dir) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(TrainError::io(&dir, e)),
            _ => Ok(()),
        }
    }

    /// Keeps only the metric lines of finished epochs (a resumed run rewrites the partial
    /// epoch's step lines). Rewritten atomically.
    pub fn truncate_metrics(&self, epochs_done: usize) -> Result<()> {
        let path = self.path(METRICS_FILE);
        let Ok(text) = std::fs::read_to_string(&path) else { return Ok(()) };
        let mut kept = String::new();
        for line in text.lines() {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
            if v.get("epoch").and_then(|e| e.as_u64()).is_some_and(|e| (e as usize) < epochs_done) {
                kept.push_str(line);
                kept.push('\n');
            }
        }
        write_atomic(&path, kept.as_bytes())
    }
}

/// Appends JSON lines to `metrics.jsonl`, flushed after each line.
pub struct MetricsLog {
    file: std::fs::File,
    path: PathBuf,
}

impl MetricsLog {
    pub fn open(path: PathBuf) -> Result<Self> {
        let file =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| TrainError::io(&path, e))?;
        Ok(Self { file, path })
    }

    pub fn write(&mut self, value: &serde_json::Value) -> Result<()> {
        let mut line = serde_json::to_string(value).map_err(|e| TrainError::Config(e.to_string()))?;
        line.push('\n');
        self.file.write_all(line.as_bytes()).map_err(|e| TrainError::io(&self.path, e))?;
        self.file.flush().map_err(|e| TrainError::io(&self.path, e))
    }
}
