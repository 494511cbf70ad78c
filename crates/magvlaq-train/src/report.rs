//! `results.json` and `results.md` of an evaluation.
//!
//! `results.json`: the report (`{"recall_at": {"1": .., "5": .., "10": .., "20": ..,
//! "1%": ..}, "queries": N, "database": M, ...}`) plus the setting (`split`, `maps`,
//! `drop`, `label`), the epoch of the model and `diagnostics` (distinct top-1 tiles,
//! hubness, descriptor spread per side, the VLAQ sensor mass; see [`crate::diagnostics`]).
//! `results.md`: the paper-shaped table and the same diagnostics in words.

use std::path::Path;

use magvlaq_io::FileError;
use magvlaq_retrieval::{markdown_table, NamedReport, RecallReport};
use serde::Serialize;

use crate::diagnostics::Diagnostics;
use crate::error::{Result, TrainError};
use crate::eval::{EvalSetting, Evaluation};

pub const RESULTS_JSON: &str = "results.json";
pub const RESULTS_MD: &str = "results.md";

/// The JSON of one evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct ResultsFile<'a> {
    #[serde(flatten)]
    pub report: &'a RecallReport,
    pub label: String,
    #[serde(flatten)]
    pub setting: EvalSetting,
    /// The epoch whose weights were evaluated (when known).
    pub epoch: Option<usize>,
    /// Collapse, hubness and sensor-mass diagnostics.
    pub diagnostics: &'a Diagnostics,
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(magvlaq_data::atomic::write_atomic(path, bytes).map_err(|e| FileError::format(path, e))?)
}

/// Writes `dir/results.json` (one object for one evaluation, an array for several) and
/// `dir/results.md`.
pub fn write_results(dir: &Path, evals: &[&Evaluation], epoch: Option<usize>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| FileError::io(dir, e))?;
    let files: Vec<ResultsFile<'_>> = evals
        .iter()
        .map(|e| ResultsFile {
            report: &e.report,
            label: e.setting.label(),
            setting: e.setting,
            epoch,
            diagnostics: &e.diagnostics,
        })
        .collect();
    let json = if files.len() == 1 { serde_json::to_vec_pretty(&files[0]) } else { serde_json::to_vec_pretty(&files) }
        .map_err(|e| TrainError::Config(e.to_string()))?;
    write(&dir.join(RESULTS_JSON), &json)?;
    let named: Vec<NamedReport> = evals.iter().map(|e| NamedReport::new(e.setting.label(), e.report.clone())).collect();
    let mut md = markdown_table(&named);
    md.push('\n');
    for e in evals {
        md.push_str(&format!(
            "\n{}: {} queries ({} without a tile within {} m), {} tiles.",
            e.setting.label(),
            e.report.queries,
            e.report.queries_without_positive,
            e.report.radius_m.unwrap_or(f64::NAN),
            e.report.database
        ));
        md.push_str(&format!(" {}", crate::diagnostics::markdown(&e.diagnostics)));
    }
    md.push('\n');
    write(&dir.join(RESULTS_MD), md.as_bytes())
}
