//! The records of a run's `metrics.jsonl`: one JSON object a line, told apart by `kind`,
//! written by the trainer and read by `magvlaq report` (the CLI's plots) with these same
//! types. A number written as `null` (serde_json's NaN) reads back as NaN; fields added
//! after a run was written read as absent (their defaults).

use std::collections::BTreeMap;

use magvlaq_model::embed::SensorDrop;
use serde::{Deserialize, Deserializer, Serialize};

use crate::diagnostics::Diagnostics;

/// One line of `metrics.jsonl`.
// Built one at a time to be written or split into the two lists at once on reading, so the
// epoch variant's size costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MetricsLine {
    /// After each optimisation step.
    Step(StepLine),
    /// After each finished epoch.
    Epoch(EpochLine),
}

/// The `kind` values [`MetricsLine`] knows (a reader skips other kinds).
pub const KINDS: [&str; 2] = ["step", "epoch"];

/// One optimisation step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepLine {
    pub epoch: usize,
    /// Steps taken in the run so far, this one included.
    pub step: u64,
    /// Total loss.
    #[serde(deserialize_with = "nan_if_null")]
    pub loss: f64,
    /// Loss terms by name (a dropped modality's terms are missing).
    #[serde(default, deserialize_with = "map_nan_if_null")]
    pub terms: BTreeMap<String, f64>,
    /// Learning rate per parameter group.
    #[serde(default, deserialize_with = "map_nan_if_null")]
    pub lr: BTreeMap<String, f64>,
    #[serde(default)]
    pub samples_per_s: Option<f64>,
    /// Cores kept busy during the step (process CPU seconds / wall seconds; 2.0: both
    /// cores of a 2-core machine all the time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cores_busy: Option<f64>,
    /// Global gradient norm before clipping (when clipping is on).
    #[serde(default)]
    pub grad_norm: Option<f64>,
    /// The sensor dropped for this step (modality dropout), if any.
    #[serde(default)]
    pub dropped: Option<SensorDrop>,
}

/// One finished epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLine {
    pub epoch: usize,
    /// Mean loss of the epoch's steps (NaN without steps).
    #[serde(default = "nan", deserialize_with = "nan_if_null")]
    pub train_loss: f64,
    /// Validation Recall@K in percent by label ("1", "5", ...; absent without a
    /// validation split).
    #[serde(default, deserialize_with = "opt_map_nan_if_null")]
    pub val: Option<BTreeMap<String, f64>>,
    /// The selection score of the validation (absent without one).
    #[serde(default)]
    pub score: Option<f64>,
    #[serde(default)]
    pub val_diagnostics: Option<Diagnostics>,
    #[serde(default, deserialize_with = "map_nan_if_null")]
    pub lr: BTreeMap<String, f64>,
    /// Wall time of the epoch and of its parts.
    #[serde(default)]
    pub seconds: Option<f64>,
    #[serde(default)]
    pub mining_s: Option<f64>,
    #[serde(default)]
    pub steps_s: Option<f64>,
    #[serde(default)]
    pub validation_s: Option<f64>,
}

impl EpochLine {
    /// The validation recalls whose label is a K, by K (labels such as "1%" left out);
    /// empty without a validation.
    pub fn recall_by_k(&self) -> BTreeMap<usize, f64> {
        self.val.iter().flatten().filter_map(|(k, v)| Some((k.parse::<usize>().ok()?, *v))).collect()
    }
}

fn nan() -> f64 {
    f64::NAN
}

fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn map_nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
    Ok(opt_map_nan_if_null(d)?.unwrap_or_default())
}

fn opt_map_nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<Option<BTreeMap<String, f64>>, D::Error> {
    let m = Option::<BTreeMap<String, Option<f64>>>::deserialize(d)?;
    Ok(m.map(|m| m.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step() -> StepLine {
        StepLine {
            epoch: 1,
            step: 12,
            loss: 0.25,
            terms: BTreeMap::from([("triplet".to_string(), 0.125)]),
            lr: BTreeMap::from([("head".to_string(), 1e-5)]),
            samples_per_s: Some(3.5),
            cores_busy: Some(1.5),
            grad_norm: None,
            dropped: Some(SensorDrop::Camera),
        }
    }

    #[test]
    fn lines_round_trip_with_their_kind() {
        let s = MetricsLine::Step(step());
        let text = serde_json::to_string(&s).expect("json");
        assert!(text.starts_with("{\"kind\":\"step\",\"epoch\":1,\"step\":12,\"loss\":0.25"), "{text}");
        assert_eq!(serde_json::from_str::<MetricsLine>(&text).expect("parse"), s);
        let e = MetricsLine::Epoch(EpochLine {
            epoch: 0,
            train_loss: 0.5,
            val: Some(BTreeMap::from([("1".to_string(), 12.5), ("1%".to_string(), 30.0), ("5".to_string(), 40.0)])),
            score: Some(26.25),
            val_diagnostics: None,
            lr: BTreeMap::new(),
            seconds: Some(31.0),
            mining_s: Some(1.0),
            steps_s: Some(20.0),
            validation_s: Some(10.0),
        });
        let text = serde_json::to_string(&e).expect("json");
        assert!(text.starts_with("{\"kind\":\"epoch\""), "{text}");
        let back = serde_json::from_str::<MetricsLine>(&text).expect("parse");
        assert_eq!(back, e);
        let MetricsLine::Epoch(back) = back else { panic!("an epoch line") };
        assert_eq!(back.recall_by_k(), BTreeMap::from([(1, 12.5), (5, 40.0)]));
    }

    #[test]
    fn nan_is_written_as_null_and_read_back_as_nan() {
        let mut s = step();
        s.loss = f64::NAN;
        s.terms.insert("aux".into(), f64::NAN);
        let text = serde_json::to_string(&MetricsLine::Step(s)).expect("json");
        assert!(text.contains("\"loss\":null") && text.contains("\"aux\":null"), "{text}");
        let MetricsLine::Step(back) = serde_json::from_str(&text).expect("parse") else { panic!("a step line") };
        assert!(back.loss.is_nan() && back.terms["aux"].is_nan());
        // Older lines without the later fields read with their defaults.
        let old: MetricsLine = serde_json::from_str("{\"kind\":\"epoch\",\"epoch\":2}").expect("old line");
        let MetricsLine::Epoch(old) = old else { panic!("an epoch line") };
        assert!(old.train_loss.is_nan() && old.val.is_none() && old.recall_by_k().is_empty());
    }
}
