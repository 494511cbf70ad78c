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
//! RUN/best.new/            the next best/ while it is swapped in (see RunDir::publish_best)
//! RUN/results.json|md      the final test evaluation
//! ```

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use magvlaq_io::FileError;
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::data::DataSpec;
use crate::error::{Result, TrainError};

pub const CONFIG_FILE: &str = "config.toml";
pub const DATA_FILE: &str = "data.json";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const STATE_FILE: &str = "state.json";
pub use magvlaq_model::checkpoint::{BEST_DIR, BEST_STAGING_DIR, MODEL_FILE};
pub const OPTIM_FILE: &str = "optim.safetensors";
/// The weight average of an epoch checkpoint (`train.ema_decay > 0`).
pub const EMA_FILE: &str = "ema.safetensors";
/// Where the previous `best/` waits during the swap.
pub const BEST_OLD_DIR: &str = "best.old";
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
    Ok(magvlaq_data::atomic::write_atomic(path, bytes).map_err(|e| FileError::format(path, e))?)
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
    /// The best model's weights: `best/model.safetensors`, or, when a crash cut
    /// [`Self::publish_best`] between its two renames (no `best/`), the complete staged
    /// copy in `best.new/`.
    pub fn best_model(&self) -> PathBuf {
        magvlaq_model::checkpoint::best_model(&self.root)
    }

    /// Replaces `best/` by the model that `write` puts at the path it is given (weights and
    /// the JSON beside them), so that a crash at any moment leaves one complete pair
    /// readable through [`Self::best_model`]: the pair is written into `best.new/`, then
    /// `best/` is renamed to `best.old/`, `best.new/` to `best/`, and `best.old/` removed.
    /// A swap cut short by a crash is finished first.
    pub fn publish_best(&self, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
        let best = self.path(BEST_DIR);
        let staged = self.path(BEST_STAGING_DIR);
        let old = self.path(BEST_OLD_DIR);
        // A crash between the two renames left no best/ and a complete best.new/.
        if !best.exists() && staged.join(MODEL_FILE).is_file() {
            rename(&staged, &best)?;
        }
        remove_dir_if_present(&staged)?;
        remove_dir_if_present(&old)?;
        std::fs::create_dir_all(&staged).map_err(|e| FileError::io(&staged, e))?;
        write(&staged.join(MODEL_FILE))?;
        if best.exists() {
            rename(&best, &old)?;
        }
        rename(&staged, &best)?;
        remove_dir_if_present(&old)
    }

    /// Creates a new run: refuses a folder that already holds one.
    pub fn create(&self, cfg: &RunConfig, data: &DataSpec) -> Result<()> {
        if self.path(CONFIG_FILE).exists() || self.path(STATE_FILE).exists() {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run: pass --resume to continue it, or choose another --run",
                self.root.display()
            )));
        }
        std::fs::create_dir_all(&self.root).map_err(|e| FileError::io(&self.root, e))?;
        write_atomic(&self.path(CONFIG_FILE), cfg.to_toml()?.as_bytes())?;
        let json = serde_json::to_vec_pretty(data).map_err(|e| TrainError::Config(e.to_string()))?;
        write_atomic(&self.path(DATA_FILE), &json)
    }

    /// The run's resolved config and dataset.
    pub fn load_setup(&self) -> Result<(RunConfig, DataSpec)> {
        let cfg = RunConfig::load(&self.path(CONFIG_FILE), &[])?;
        let path = self.path(DATA_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| FileError::io(&path, e))?;
        let data = serde_json::from_str(&text).map_err(|e| FileError::format(&path, e))?;
        Ok((cfg, data))
    }

    pub fn load_state(&self) -> Result<Option<RunState>> {
        let path = self.path(STATE_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| FileError::io(&path, e))?;
        Ok(serde_json::from_str(&text).map(Some).map_err(|e| FileError::format(&path, e))?)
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
                std::fs::remove_dir_all(&p).map_err(|err| FileError::io(&p, err))?;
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
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(FileError::io(&dir, e).into()),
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

/// Renames a folder, naming it in the error.
fn rename(from: &Path, to: &Path) -> Result<()> {
    Ok(std::fs::rename(from, to).map_err(|e| FileError::io(from, e))?)
}

/// Removes a folder and what it holds; nothing to do when it is not there.
fn remove_dir_if_present(dir: &Path) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(FileError::io(dir, e).into()),
        _ => Ok(()),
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
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| FileError::io(&path, e))?;
        Ok(Self { file, path })
    }

    /// Appends one record.
    pub fn write(&mut self, record: &crate::metrics::MetricsLine) -> Result<()> {
        let mut line = serde_json::to_string(record).map_err(|e| TrainError::Config(e.to_string()))?;
        line.push('\n');
        self.file.write_all(line.as_bytes()).map_err(|e| FileError::io(&self.path, e))?;
        Ok(self.file.flush().map_err(|e| FileError::io(&self.path, e))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes a fake "model" pair (weights + JSON) holding `tag`.
    fn fake_pair(weights: &Path, tag: &str) -> Result<()> {
        write_atomic(weights, tag.as_bytes())?;
        write_atomic(&weights.with_extension("json"), tag.as_bytes())
    }

    fn read(p: &Path) -> String {
        std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    }

    #[test]
    fn publish_best_replaces_the_pair_and_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        run.publish_best(|w| fake_pair(w, "epoch 1")).unwrap();
        run.publish_best(|w| fake_pair(w, "epoch 2")).unwrap();
        assert_eq!(run.best_model(), dir.path().join(BEST_DIR).join(MODEL_FILE));
        assert_eq!(read(&run.best_model()), "epoch 2");
        assert_eq!(read(&run.best_model().with_extension("json")), "epoch 2");
        let mut names: Vec<String> =
            std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into()).collect();
        names.sort();
        assert_eq!(names, vec![BEST_DIR.to_string()]);
    }

    #[test]
    fn every_crash_point_leaves_a_complete_pair() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        run.publish_best(|w| fake_pair(w, "old")).unwrap();
        // Crash while writing the staged pair (weights written, JSON not): best/ still reads.
        let failed = run.publish_best(|w| {
            write_atomic(w, b"new")?;
            Err(TrainError::Invalid("crash".into()))
        });
        assert!(failed.is_err());
        assert_eq!(read(&run.best_model()), "old");
        assert_eq!(read(&run.best_model().with_extension("json")), "old");
        // Crash between the two renames: no best/, the staged pair is complete.
        fake_pair(&run.path(BEST_STAGING_DIR).join(MODEL_FILE), "new").unwrap();
        std::fs::rename(run.path(BEST_DIR), run.path(BEST_OLD_DIR)).unwrap();
        assert_eq!(read(&run.best_model()), "new");
        assert_eq!(read(&run.best_model().with_extension("json")), "new");
        // The next publish finishes the swap first, then replaces it.
        run.publish_best(|w| fake_pair(w, "newer")).unwrap();
        assert_eq!(read(&run.best_model()), "newer");
        assert!(!run.path(BEST_STAGING_DIR).exists() && !run.path(BEST_OLD_DIR).exists());
    }
}
