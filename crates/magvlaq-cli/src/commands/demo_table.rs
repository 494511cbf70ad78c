//! The demo's table: rows of Recall@K per seed (mean ± std), chance, Markdown.

use std::path::Path;

use anyhow::Result;
use magvlaq_train::eval::chance_recall;
use serde::{Deserialize, Serialize};

/// The K reported in the table.
pub const TABLE_KS: [usize; 3] = [1, 5, 10];

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// A recall report with the number of distinct top-1 tiles (None where not measured).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scored {
    pub report: magvlaq_retrieval::RecallReport,
    pub distinct_top1: Option<usize>,
}

impl Scored {
    pub fn of(e: magvlaq_train::Evaluation) -> Self {
        Self { distinct_top1: Some(e.diagnostics.collapse.distinct_top1), report: e.report }
    }
}

/// One row of the table: recall per K, one value per seed.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    setting: String,
    /// K -> one value per seed.
    recall_at: Vec<(usize, Vec<f64>)>,
    /// Distinct top-1 tiles, one value per seed (empty where not measured).
    distinct_top1: Vec<usize>,
    runs: Vec<String>,
}

impl Row {
    pub fn new(setting: &str) -> Self {
        Self {
            setting: setting.into(),
            recall_at: TABLE_KS.iter().map(|&k| (k, Vec::new())).collect(),
            distinct_top1: Vec::new(),
            runs: Vec::new(),
        }
    }

    pub fn add(&mut self, s: &Scored, run: Option<&Path>) {
        for (k, v) in &mut self.recall_at {
            v.push(s.report.recall_at.get(&k.to_string()).unwrap_or(f64::NAN));
        }
        self.distinct_top1.extend(s.distinct_top1);
        if let Some(r) = run {
            self.runs.push(r.display().to_string());
        }
    }

    fn cells(&self) -> Vec<String> {
        let fmt = |v: &[f64]| {
            let (m, s) = mean_std(v);
            if v.len() > 1 {
                format!("{m:.1} ± {s:.1}")
            } else {
                format!("{m:.1}")
            }
        };
        let mut cells: Vec<String> = self.recall_at.iter().map(|(_, v)| fmt(v)).collect();
        let d: Vec<f64> = self.distinct_top1.iter().map(|&x| x as f64).collect();
        cells.push(if d.is_empty() { "-".into() } else { fmt(&d) });
        cells
    }
}

pub fn table(rows: &[Row], seeds: u64, tiles: usize) -> String {
    let mut out = format!(
        "| setting (test split, {seeds} seeds: mean ± std) | R@1 | R@5 | R@10 | distinct top-1 (of {tiles} tiles) |\n|---|---:|---:|---:|---:|\n"
    );
    for r in rows {
        out.push_str(&format!("| {} | {} |\n", r.setting, r.cells().join(" | ")));
    }
    out
}

/// Recall of a random ranking of `view`'s tiles.
pub fn chance_row(label: &str, view: &magvlaq_data::SplitView, radius: f64) -> Result<Row> {
    let mut row = Row::new(label);
    let c = chance_recall(view, &TABLE_KS, radius)?;
    for (k, v) in &mut row.recall_at {
        v.push(c.iter().find(|(kk, _)| kk == k).map_or(f64::NAN, |x| x.1));
    }
    Ok(row)
}
