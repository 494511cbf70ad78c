//! Results as JSON and Markdown files, for one or several named settings.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::error::Result;
use crate::markdown::markdown_table;
use crate::recall::RecallReport;

/// A recall report under a setting name ("KITTI360-AG, satellite"). JSON: the report's
/// fields with `"setting"` beside them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedReport {
    /// Name of the evaluated setting (a row of the Markdown table).
    pub setting: String,
    /// Its recall.
    #[serde(flatten)]
    pub report: RecallReport,
}

impl NamedReport {
    /// Names a report.
    pub fn new(setting: impl Into<String>, report: RecallReport) -> Self {
        Self { setting: setting.into(), report }
    }
}

/// One report as pretty JSON: `{"recall_at": {"1": ..}, "queries": N, ...}`.
pub fn report_to_json(report: &RecallReport) -> Result<String> {
    Ok(serde_json::to_string_pretty(report)?)
}

/// Several named reports as a pretty JSON array, in the given order.
pub fn reports_to_json(reports: &[NamedReport]) -> Result<String> {
    Ok(serde_json::to_string_pretty(reports)?)
}

/// Parses what [`reports_to_json`] wrote.
pub fn reports_from_json(text: &str) -> Result<Vec<NamedReport>> {
    Ok(serde_json::from_str(text)?)
}

/// Writes [`reports_to_json`] (plus a final newline) to `path` atomically.
pub fn write_json_report(path: impl AsRef<Path>, reports: &[NamedReport]) -> Result<()> {
    let mut text = reports_to_json(reports)?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

/// Writes [`markdown_table`] to `path` atomically.
pub fn write_markdown_report(path: impl AsRef<Path>, reports: &[NamedReport]) -> Result<()> {
    write_atomic(path, markdown_table(reports).as_bytes())
}

#[cfg(test)]
mod tests {
    use serde_json::Value;

    use super::*;
    use crate::recall::{compute_recall, RecallOptions};

    pub(crate) fn sample(setting: &str, hits: usize) -> NamedReport {
        let pred: Vec<Vec<usize>> = (0..10).map(|i| vec![i, (i + 1) % 10]).collect();
        let pos: Vec<Vec<usize>> = (0..10).map(|i| if i < hits { vec![i] } else { vec![(i + 1) % 10] }).collect();
        NamedReport::new(setting, compute_recall(&pred, &pos, 10, &RecallOptions::default()).unwrap())
    }

    #[test]
    fn json_shape() {
        let r = sample("a", 6).report;
        let v: Value = serde_json::from_str(&report_to_json(&r).unwrap()).unwrap();
        assert_eq!(v["recall_at"]["1"], 60.0);
        assert_eq!(v["recall_at"]["5"], 100.0);
        assert_eq!(v["recall_at"]["1%"], 60.0);
        assert_eq!(v["queries"], 10);
        assert_eq!(v["database"], 10);
        assert_eq!(v["queries_without_positive"], 0);
        assert_eq!(v["no_positive_policy"], "count_as_miss");
        assert!(v["radius_m"].is_null());
        // Keys keep K order in the text.
        let text = report_to_json(&r).unwrap();
        let at = |k: &str| text.find(&format!("\"{k}\":")).unwrap();
        assert!(at("1") < at("5") && at("5") < at("10") && at("10") < at("20") && at("20") < at("1%"));
    }

    #[test]
    fn json_round_trip_of_several() {
        let reports = vec![sample("KITTI360-AG, satellite", 6), sample("road map", 4)];
        let text = reports_to_json(&reports).unwrap();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v[0]["setting"], "KITTI360-AG, satellite");
        assert_eq!(v[1]["recall_at"]["1"], 40.0);
        assert_eq!(reports_from_json(&text).unwrap(), reports);
    }

    #[test]
    fn writes_both_files() {
        let dir = tempfile::tempdir().unwrap();
        let reports = vec![sample("s", 3)];
        write_json_report(dir.path().join("results.json"), &reports).unwrap();
        write_markdown_report(dir.path().join("results.md"), &reports).unwrap();
        let json = std::fs::read_to_string(dir.path().join("results.json")).unwrap();
        assert_eq!(reports_from_json(&json).unwrap(), reports);
        let md = std::fs::read_to_string(dir.path().join("results.md")).unwrap();
        assert!(md.starts_with("| setting | R@1 | R@5 | R@10 | R@20 | R@1% |\n"));
        assert!(md.contains("| s | 30.0 | 100.0 | 100.0 | 100.0 | 30.0 |"));
    }
}
