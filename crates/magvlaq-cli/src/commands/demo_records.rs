//! `magvlaq demo --records DIR`: finished runs kept as small records outside the output
//! folder, so that a table too long for one sitting (the `--full` table: hours on 2
//! cores) is gathered over several, on other machines and builds. A record is the
//! [`FinishedRun`] of one (ablation, seed), `DIR/<ablation>-seed<N>.json`.
//!
//! A record stands in for a run when its config, read by this build, is this demo's and
//! its data are this demo's (the world's folder aside: the demo's world follows from the
//! preset and the seed). The default model (ODE-C VLAQ) is never taken from a record: the
//! unseen world and the pictures need its checkpoint. It trains here, and where a record
//! of it exists the two must agree to the last digit, or the demo stops: a build that
//! trains differently cannot share a table with the records.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use magvlaq_train::{DataSpec, RunConfig};

use super::demo_reuse::{read_finished, FinishedRun};
use super::demo_table::Scored;

/// A record's file: `DIR/<ablation>-seed<N>.json`.
pub fn record_path(dir: &Path, run_name: &str) -> PathBuf {
    dir.join(format!("{run_name}.json"))
}

/// A record looked up for a run.
pub enum Recorded {
    /// No record of this run.
    None,
    /// A record that does not stand for this run (why).
    Stale(String),
    /// A record whose config and data are this run's.
    Matching(Box<FinishedRun>),
}

/// `spec` without the folder of the world.
fn placeless(spec: &DataSpec) -> DataSpec {
    DataSpec { root: PathBuf::new(), ..spec.clone() }
}

/// The record of `run_name` in `dir`, checked against this run's resolved `config` and
/// `data`. A record's config is parsed and written again by this build, so keys added
/// since (with their defaults) do not make it differ.
pub fn lookup(dir: &Path, run_name: &str, config: &str, data: &DataSpec) -> Result<Recorded> {
    let path = record_path(dir, run_name);
    let found = match read_finished(&path)? {
        None => return Ok(Recorded::None),
        Some(Err(why)) => return Ok(Recorded::Stale(why)),
        Some(Ok(f)) => f,
    };
    let theirs = match RunConfig::from_toml(&found.config, &path.display().to_string(), &[]) {
        Ok(c) => c.to_toml()?,
        Err(e) => return Ok(Recorded::Stale(format!("its config does not parse here ({e})"))),
    };
    Ok(if theirs != config {
        Recorded::Stale("its config differs".into())
    } else if placeless(&found.data) != placeless(data) {
        Recorded::Stale("its data differ".into())
    } else {
        Recorded::Matching(Box::new(found))
    })
}

/// Writes (or replaces) the record of `run_name` atomically.
pub fn write(dir: &Path, run_name: &str, run: &FinishedRun) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = record_path(dir, run_name);
    let json = serde_json::to_vec_pretty(run)?;
    magvlaq_data::atomic::write_atomic(&path, &json).with_context(|| format!("writing {}", path.display()))
}

/// Why two results of the same config differ, or None when they agree to the last digit
/// (every recall the reports hold, and the distinct top-1 tiles).
pub fn disagreement(here: &Scored, record: &Scored) -> Option<String> {
    let (a, b) = (&here.report.recall_at, &record.report.recall_at);
    for (k, v) in a.iter() {
        let w = b.get(k).unwrap_or(f64::NAN);
        if v.to_bits() != w.to_bits() {
            return Some(format!("R@{k} {v} here, {w} in the record"));
        }
    }
    if a.len() != b.len() {
        return Some(format!("recall at {} K here, {} in the record", a.len(), b.len()));
    }
    if here.distinct_top1 != record.distinct_top1 {
        return Some(format!(
            "{:?} distinct top-1 tiles here, {:?} in the record",
            here.distinct_top1, record.distinct_top1
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use magvlaq_data::{DatasetKind, MapSelection};

    const TINY: &str = magvlaq_train::presets::TINY_TOML;

    fn scored(r1: f64, distinct: usize) -> Scored {
        serde_json::from_value(serde_json::json!({
            "report": {
                "recall_at": {"1": r1, "5": 50.0},
                "queries": 4, "evaluated": 4, "database": 9, "queries_without_positive": 0,
                "no_positive_policy": "count_as_miss", "radius_m": 25.0, "one_percent_k": 1
            },
            "distinct_top1": distinct
        }))
        .expect("scored")
    }

    fn run(config: &str, root: &str) -> FinishedRun {
        FinishedRun {
            build: "another build".into(),
            config: config.into(),
            data: DataSpec::new(DatasetKind::Kitti360Ag, root, MapSelection::Satellite),
            test: scored(12.5, 7),
            failures: Vec::new(),
            csls: None,
        }
    }

    #[test]
    fn a_record_stands_for_a_run_of_the_same_config_and_data_wherever_its_world_was() {
        let dir = tempfile::tempdir().expect("tmp");
        let cfg = RunConfig::from_toml(TINY, "tiny.toml", &["train.seed=1".into()]).expect("tiny");
        let text = cfg.to_toml().expect("toml");
        let here = DataSpec::new(DatasetKind::Kitti360Ag, "/here/world", MapSelection::Satellite);
        assert!(matches!(lookup(dir.path(), "gem-seed1", &text, &here).expect("lookup"), Recorded::None));
        // Written from another folder and by another build: it still matches.
        write(dir.path(), "gem-seed1", &run(&text, "/elsewhere/world")).expect("write");
        match lookup(dir.path(), "gem-seed1", &text, &here).expect("lookup") {
            Recorded::Matching(f) => assert_eq!(f.test.report.recall_at.get("1"), Some(12.5)),
            _ => panic!("the record should match"),
        }
        // A key the record's build did not write (its default) does not make it differ.
        let without: String = text.lines().filter(|l| !l.starts_with("panels")).collect::<Vec<_>>().join("\n");
        assert_ne!(without, text, "the resolved config lists image.panels");
        write(dir.path(), "gem-seed1", &run(&without, "/elsewhere/world")).expect("write");
        assert!(matches!(lookup(dir.path(), "gem-seed1", &text, &here).expect("lookup"), Recorded::Matching(_)));
        // Another seed, another dataset selection, or garbage: not this run, saying why.
        let other = RunConfig::from_toml(TINY, "tiny.toml", &["train.seed=2".into()]).expect("tiny");
        write(dir.path(), "gem-seed1", &run(&other.to_toml().expect("toml"), "/x")).expect("write");
        let why = |r: Recorded| match r {
            Recorded::Stale(w) => w,
            _ => panic!("should be stale"),
        };
        assert_eq!(why(lookup(dir.path(), "gem-seed1", &text, &here).expect("lookup")), "its config differs");
        write(dir.path(), "gem-seed1", &run(&text, "/x")).expect("write");
        let roadmap = DataSpec { maps: MapSelection::Roadmap, ..here.clone() };
        assert_eq!(why(lookup(dir.path(), "gem-seed1", &text, &roadmap).expect("lookup")), "its data differ");
        std::fs::write(record_path(dir.path(), "gem-seed1"), "{").expect("write");
        assert!(why(lookup(dir.path(), "gem-seed1", &text, &here).expect("lookup")).contains("does not parse"));
    }

    #[test]
    fn results_agree_only_to_the_last_digit() {
        assert_eq!(disagreement(&scored(12.5, 7), &scored(12.5, 7)), None);
        assert!(disagreement(&scored(12.5, 7), &scored(12.500001, 7)).is_some_and(|w| w.contains("R@1")));
        assert!(disagreement(&scored(12.5, 7), &scored(12.5, 8)).is_some_and(|w| w.contains("distinct")));
    }
}
