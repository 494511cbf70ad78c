//! Results as a Markdown table: `| setting | R@1 | R@5 | R@10 | R@20 | R@1% |`, one row
//! per named report, values in percent with one decimal, `-` where a report lacks a K.

use crate::error::{Result, RetrievalError};
use crate::recall::ONE_PERCENT_LABEL;
use crate::report::NamedReport;

/// First header cell.
const SETTING_HEADER: &str = "setting";
/// Prefix of the recall columns' headers.
const RECALL_PREFIX: &str = "R@";
/// Cell of a value a report does not have.
const MISSING: &str = "-";

/// One parsed table row: the setting and, per column label ("1", "5", ..., "1%"), the
/// value (`None` for `-`).
#[derive(Debug, Clone, PartialEq)]
pub struct MarkdownRow {
    pub setting: String,
    pub values: Vec<(String, Option<f64>)>,
}

/// Column labels of a set of reports: numeric K ascending, then "1%".
fn columns(reports: &[NamedReport]) -> Vec<String> {
    let mut ks: Vec<usize> = Vec::new();
    let mut pct = false;
    for (label, _) in reports.iter().flat_map(|r| r.report.recall_at.iter()) {
        match label.parse::<usize>() {
            Ok(k) if !ks.contains(&k) => ks.push(k),
            Ok(_) => {}
            Err(_) => pct |= label == ONE_PERCENT_LABEL,
        }
    }
    ks.sort_unstable();
    let mut out: Vec<String> = ks.iter().map(usize::to_string).collect();
    if pct {
        out.push(ONE_PERCENT_LABEL.to_string());
    }
    out
}

fn escape(cell: &str) -> String {
    cell.replace('|', "\\|").replace('\n', " ")
}

/// The reports as a Markdown table (header, alignment row, one row per report; ends
/// with a newline).
pub fn markdown_table(reports: &[NamedReport]) -> String {
    let cols = columns(reports);
    let mut out = format!("| {SETTING_HEADER} |");
    for c in &cols {
        out.push_str(&format!(" {RECALL_PREFIX}{c} |"));
    }
    out.push_str("\n|---|");
    out.push_str(&"---:|".repeat(cols.len()));
    out.push('\n');
    for r in reports {
        out.push_str(&format!("| {} |", escape(&r.setting)));
        for c in &cols {
            match r.report.recall_at.get(c) {
                Some(v) => out.push_str(&format!(" {v:.1} |")),
                None => out.push_str(&format!(" {MISSING} |")),
            }
        }
        out.push('\n');
    }
    out
}

/// Splits `| a | b \| c |` into trimmed, unescaped cells.
fn cells(line: &str) -> Option<Vec<String>> {
    let inner = line.trim().strip_prefix('|')?.strip_suffix('|')?;
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut chars = inner.chars().peekable();
    while let Some(ch) = chars.next() {
        match ch {
            '\\' if chars.peek() == Some(&'|') => {
                cur.push('|');
                chars.next();
            }
            '|' => out.push(std::mem::take(&mut cur).trim().to_string()),
            _ => cur.push(ch),
        }
    }
    out.push(cur.trim().to_string());
    Some(out)
}

/// Parses a table written by [`markdown_table`] (values with the printed precision).
pub fn parse_markdown_table(text: &str) -> Result<Vec<MarkdownRow>> {
    let bad = |line: usize, reason: String| RetrievalError::Markdown { line, reason };
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l)).filter(|(_, l)| !l.trim().is_empty());
    let (hline, header) = lines.next().ok_or_else(|| bad(1, "empty table".into()))?;
    let header = cells(header).ok_or_else(|| bad(hline, "header is not a table row".into()))?;
    if header.first().map(String::as_str) != Some(SETTING_HEADER) {
        return Err(bad(hline, format!("first column must be `{SETTING_HEADER}`")));
    }
    let labels: Vec<String> = header[1..]
        .iter()
        .map(|h| {
            h.strip_prefix(RECALL_PREFIX)
                .map(str::to_string)
                .ok_or_else(|| bad(hline, format!("column `{h}` is not R@K")))
        })
        .collect::<Result<_>>()?;
    let (sline, sep) = lines.next().ok_or_else(|| bad(hline + 1, "missing alignment row".into()))?;
    let sep = cells(sep).ok_or_else(|| bad(sline, "alignment row is not a table row".into()))?;
    if sep.len() != header.len() || !sep.iter().all(|c| !c.is_empty() && c.chars().all(|ch| ch == '-' || ch == ':')) {
        return Err(bad(sline, "bad alignment row".into()));
    }
    let mut rows = Vec::new();
    for (n, line) in lines {
        let c = cells(line).ok_or_else(|| bad(n, "not a table row".into()))?;
        if c.len() != header.len() {
            return Err(bad(n, format!("{} cells, header has {}", c.len(), header.len())));
        }
        let values = labels
            .iter()
            .zip(&c[1..])
            .map(|(l, v)| {
                let value = if v == MISSING {
                    None
                } else {
                    Some(v.parse::<f64>().map_err(|_| bad(n, format!("`{v}` is not a number")))?)
                };
                Ok((l.clone(), value))
            })
            .collect::<Result<_>>()?;
        rows.push(MarkdownRow { setting: c[0].clone(), values });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recall::{RecallAt, RecallReport};

    fn report(setting: &str, entries: &[(&str, f64)]) -> NamedReport {
        let mut recall_at = RecallAt::default();
        for (l, v) in entries {
            recall_at.insert(*l, *v);
        }
        let report = RecallReport {
            recall_at,
            queries: 1,
            evaluated: 1,
            database: 1,
            queries_without_positive: 0,
            no_positive_policy: Default::default(),
            radius_m: Some(25.0),
            one_percent_k: None,
        };
        NamedReport::new(setting, report)
    }

    #[test]
    fn format_is_exact() {
        let t = markdown_table(&[
            report("KITTI360-AG, satellite", &[("1", 61.1), ("5", 77.8), ("10", 83.0), ("20", 88.04), ("1%", 90.06)]),
            report("a | b", &[("1", 42.64), ("5", 63.15)]),
        ]);
        let want = "| setting | R@1 | R@5 | R@10 | R@20 | R@1% |\n\
                    |---|---:|---:|---:|---:|---:|\n\
                    | KITTI360-AG, satellite | 61.1 | 77.8 | 83.0 | 88.0 | 90.1 |\n\
                    | a \\| b | 42.6 | 63.1 | - | - | - |\n";
        assert_eq!(t, want);
    }

    #[test]
    fn round_trip() {
        let reports = [report("x | y", &[("1", 12.25), ("20", 50.0), ("1%", 60.0)]), report("z", &[("5", 99.94)])];
        let rows = parse_markdown_table(&markdown_table(&reports)).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].setting, "x | y");
        let labels: Vec<&str> = rows[0].values.iter().map(|(l, _)| l.as_str()).collect();
        assert_eq!(labels, ["1", "5", "20", "1%"]);
        assert_eq!(rows[0].values[0].1, Some(12.2));
        assert_eq!(rows[0].values[1].1, None);
        assert_eq!(rows[1].values[1].1, Some(99.9));
    }

    #[test]
    fn parse_errors_name_the_line() {
        assert!(matches!(parse_markdown_table(""), Err(RetrievalError::Markdown { .. })));
        let e = parse_markdown_table("| setting | R@1 |\n|---|---:|\n| a | x |\n").unwrap_err();
        assert!(matches!(e, RetrievalError::Markdown { line: 3, .. }));
        let e = parse_markdown_table("| setting | R@1 |\n|---|---:|\n| a |\n").unwrap_err();
        assert!(matches!(e, RetrievalError::Markdown { line: 3, .. }));
        let e = parse_markdown_table("| name | R@1 |\n").unwrap_err();
        assert!(matches!(e, RetrievalError::Markdown { line: 1, .. }));
    }
}
