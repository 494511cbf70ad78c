//! Finished demo runs. Each (ablation, seed) run that completes leaves `demo-run.json`
//! beside its model: the build that trained it, its resolved config, its data and its
//! scores. A later `magvlaq demo` with the same `--out` reuses a run whose build, config
//! and data all match, so an interrupted demo (the `--full` table takes hours) resumes
//! where it stopped; anything else is trained again, saying why.

use std::path::Path;

use anyhow::{Context, Result};
use magvlaq_model::embed::SensorDrop;
use magvlaq_train::DataSpec;
use serde::{Deserialize, Serialize};

use super::demo_table::Scored;

/// The record of a finished run, in its run directory.
pub const FINISHED_FILE: &str = "demo-run.json";

/// What a finished run gave.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinishedRun {
    /// [`build_identity`] of the binary that trained it.
    pub build: String,
    /// The run's resolved config (TOML).
    pub config: String,
    pub data: DataSpec,
    pub test: Scored,
    pub failures: Vec<(SensorDrop, Scored)>,
    pub csls: Option<Scored>,
}

/// This binary: its version, size and modification time (a rebuilt binary may train
/// differently, so it never reuses another build's runs). None when the executable cannot
/// be read (then nothing is reused).
pub fn build_identity() -> Option<String> {
    let exe = std::env::current_exe().ok()?;
    let meta = std::fs::metadata(&exe).ok()?;
    let modified = meta.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?;
    Some(format!("magvlaq {} ({} bytes, modified {} s)", env!("CARGO_PKG_VERSION"), meta.len(), modified.as_secs()))
}

/// A previous run in `dir`: reusable, or why not.
pub enum Previous {
    /// Nothing finished there.
    None,
    /// Finished, but not by this build, config and data (the reason).
    Stale(String),
    Reusable(Box<FinishedRun>),
}

/// The finished run recorded at `path`: None when there is no file, `Some(Err(why))` when
/// it does not parse (a torn or foreign file is a stale record, not an error).
pub fn read_finished(path: &Path) -> Result<Option<std::result::Result<FinishedRun, String>>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Some(serde_json::from_str(&text).map_err(|e| format!("{} does not parse ({e})", path.display()))))
}

/// Reads `dir`'s record and checks it against this run (`model` is the run's best model).
pub fn previous(dir: &Path, model: &Path, build: Option<&str>, config: &str, data: &DataSpec) -> Result<Previous> {
    let found = match read_finished(&dir.join(FINISHED_FILE))? {
        None => return Ok(Previous::None),
        Some(Err(why)) => return Ok(Previous::Stale(why)),
        Some(Ok(f)) => f,
    };
    let why = if build != Some(found.build.as_str()) {
        Some(format!("trained by {}, this is {}", found.build, build.unwrap_or("an unreadable executable")))
    } else if found.config != config {
        Some("its config differs".to_string())
    } else if &found.data != data {
        Some("its data differ".to_string())
    } else if !model.is_file() {
        Some(format!("its model {} is missing", model.display()))
    } else {
        None
    };
    Ok(match why {
        Some(reason) => Previous::Stale(reason),
        None => Previous::Reusable(Box::new(found)),
    })
}

/// Records a finished run (atomically: a crash leaves the old record or none).
pub fn record(dir: &Path, run: &FinishedRun) -> Result<()> {
    let path = dir.join(FINISHED_FILE);
    let json = serde_json::to_vec_pretty(run)?;
    magvlaq_data::atomic::write_atomic(&path, &json).with_context(|| format!("writing {}", path.display()))
}
