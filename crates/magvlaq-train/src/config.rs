//! The run configuration: the model (`magvlaq_model::config::ModelConfig`, every table but
//! `[train]`) plus the training settings (`[train]`), from one TOML preset. Overrides
//! (`key.path=value`, the CLI's `--set`) address either part; unknown keys are errors.

use std::collections::BTreeMap;
use std::path::Path;

use magvlaq_data::lidar::augment::LidarAugment;
use magvlaq_io::FileError;
pub use magvlaq_model::config::TRAIN_TABLE;
use magvlaq_model::config::{merge_missing, set_key, ModelConfig};
use magvlaq_model::embed::SensorDrop;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::optim::{PlateauSettings, ReduceLrOnPlateau};
use crate::run::EpochRecord;

/// Temperature of the contrastive term: 0.07, MoCo's and SupCon's default.
pub const DEFAULT_TEMPERATURE: f32 = 0.07;

/// Loss weights: `L = triplet * L_tri + aux * sum(L_aux terms) + query_shift * L_q
/// + contrastive * L_nce`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    pub triplet: f32,
    /// Weight of each of the four distance-consistency terms (reference: 0.01).
    pub aux: f32,
    /// lambda_q of the query-shift penalty. The paper gives no value; 0.01 is our choice.
    pub query_shift: f32,
    /// Weight of the multi-positive InfoNCE of the ground descriptors against every
    /// aerial tile of the step (`losses::contrastive_loss`). 0 = off (the reference).
    pub contrastive: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { triplet: 1.0, aux: 0.01, query_shift: 0.01, contrastive: 0.0 }
    }
}

/// Learning rate per parameter group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroupLrs {
    /// The ground DINOv2 (trainable blocks, LoRA, adapters).
    pub image: f64,
    /// The aerial DINOv2.
    pub aerial: f64,
    /// Utonia.
    pub lidar: f64,
    /// Projectors, fusion, aggregation (everything in the head not in a group below).
    pub head: f64,
    /// DeltaQ and its alpha (`head.deltaq`); None: the head's rate. The official code
    /// trains it at 1e-4 (`lrodecq`, `lit/module.py`), ten times the head's.
    pub deltaq: Option<f64>,
    /// The head's LiDAR side: its projections and charts, token LayerNorm and the
    /// LiDAR-only head (`head.lidar_plane_proj`, `head.lidar_proj`, `head.lidar_norm`,
    /// `head.lidar_only`); None: the head's rate.
    /// The official code trains the LiDAR projectors, charts and LiDAR-only head at 1e-4
    /// (`lrpc`).
    pub lidar_head: Option<f64>,
}

impl GroupLrs {
    /// The module paths of the head's LiDAR side (the `lidar_head` group).
    pub const LIDAR_HEAD_PREFIXES: [&'static str; 4] =
        ["head.lidar_plane_proj", "head.lidar_proj", "head.lidar_norm", "head.lidar_only"];
    /// The module path of DeltaQ (the `deltaq` group).
    pub const DELTAQ_PREFIX: &'static str = "head.deltaq";
}

impl Default for GroupLrs {
    /// MAG-VLAQ: 1e-6 for the trainable DINOv2 blocks and Utonia; 1e-5 for the rest (AGPlace's
    /// `lr`); DeltaQ and the LiDAR side at the head's rate unless set (the paper preset
    /// sets the official 1e-4).
    fn default() -> Self {
        Self { image: 1e-6, aerial: 1e-6, lidar: 1e-6, head: 1e-5, deltaq: None, lidar_head: None }
    }
}

/// The validation number the LR plateau watches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlateauMonitor {
    /// R@1 + R@5 + R@10, the model-selection score (ours; the default).
    #[default]
    Score,
    /// R@1 alone (the official code's `val/R@1`).
    R1,
}

impl PlateauMonitor {
    /// The monitored number of one epoch's validation recall (percent per K, keyed "1",
    /// "5", ...) and selection score.
    pub fn of(self, recall: Option<&BTreeMap<String, f64>>, score: Option<f64>) -> Option<f64> {
        match self {
            PlateauMonitor::Score => score,
            PlateauMonitor::R1 => recall.and_then(|r| r.get("1").copied()),
        }
    }
}

/// ReduceLROnPlateau on a validation number (mode max).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlateauConfig {
    pub factor: f64,
    pub patience: usize,
    /// What it watches: `"score"` (R@1 + R@5 + R@10) or `"r1"` (the official code).
    pub monitor: PlateauMonitor,
    /// The scheduler steps only from the first epoch whose monitored number reached
    /// this (0: from the first epoch). The official code waits for R@1 >= 50
    /// (`r1_schedule_threshold`, `lit/module.py`).
    pub start_at: f64,
    /// No group's rate falls below this (official: 1e-7; torch's default 0).
    pub min_lr: f64,
}

impl Default for PlateauConfig {
    fn default() -> Self {
        Self { factor: 0.5, patience: 3, monitor: PlateauMonitor::Score, start_at: 0.0, min_lr: 0.0 }
    }
}

impl PlateauConfig {
    /// The number the scheduler steps on after the epoch `current` (None: no validation,
    /// or the monitored number has not yet reached `start_at` in this or an earlier epoch
    /// of `history`).
    pub fn metric(&self, history: &[EpochRecord], current: &EpochRecord) -> Option<f64> {
        let of = |r: &EpochRecord| self.monitor.of(r.val.as_ref(), r.score);
        let now = of(current)?;
        let started = history.iter().chain(std::iter::once(current)).filter_map(of).any(|m| m >= self.start_at);
        started.then_some(now)
    }

    /// A fresh scheduler with these settings (mode max, torch's threshold, cooldown and eps).
    pub fn scheduler(&self) -> Result<ReduceLrOnPlateau> {
        ReduceLrOnPlateau::with_settings(PlateauSettings {
            factor: self.factor,
            patience: self.patience,
            min_lr: self.min_lr,
            ..PlateauSettings::default()
        })
    }
}

/// Which ground sensors a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sensors {
    /// Camera and LiDAR (the reference).
    #[default]
    Both,
    /// The camera alone (the LiDAR is dropped everywhere).
    Camera,
    /// The LiDAR alone (the camera is dropped everywhere).
    Lidar,
}

impl Sensors {
    /// The sensor dropped at every step and evaluation.
    pub fn dropped(self) -> Option<SensorDrop> {
        match self {
            Sensors::Both => None,
            Sensors::Camera => Some(SensorDrop::Lidar),
            Sensors::Lidar => Some(SensorDrop::Camera),
        }
    }
}

/// Everything about training that is not the architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub seed: u64,
    pub epochs: usize,
    /// Queries per forward pass (a micro-batch: its losses are computed over it alone).
    pub batch: usize,
    /// Micro-batches whose gradients are averaged into one optimiser step: the effective
    /// batch is `batch * accumulate` (the official code: 3 queries per GPU on 4 GPUs, each
    /// GPU's losses over its own 3, gradients averaged: batch 3, accumulate 4).
    pub accumulate: usize,
    /// Queries drawn per epoch (capped at the training queries).
    pub queries_per_epoch: usize,
    /// Mining cache refreshed every this many queries.
    pub cache_refresh: usize,
    /// Random tiles sampled as negative candidates at each refresh.
    pub neg_samples: usize,
    /// Negatives kept per query.
    pub negs_per_query: usize,
    /// Which candidates become the negatives: `"hardest"` (the reference), `"semi-hard"` or
    /// `"random"` (no embedding pass).
    pub negative_mining: crate::mining::NegativeMining,
    /// Train positives within this radius (metres).
    pub positive_radius: f64,
    /// Train negatives beyond this radius (metres); also the validation/test radius.
    pub negative_radius: f64,
    pub margin: f32,
    /// Temperature of the contrastive term (cosine similarities divided by it).
    pub temperature: f32,
    pub weights: LossWeights,
    pub lr: GroupLrs,
    /// Clip the global gradient norm to this (0: no clipping, the reference default).
    pub grad_clip: f64,
    pub plateau: PlateauConfig,
    /// Stop after this many epochs without a better validation score (0: never).
    pub early_stop: usize,
    /// LiDAR augmentation of training scans.
    pub augment: LidarAugment,
    /// Probability that a training sample loses its camera (half of it) or its LiDAR
    /// (the other half): sensor-failure robustness. 0 = off (the reference).
    pub modality_dropout: f32,
    /// Decay of an exponential moving average of the trained weights (Polyak averaging),
    /// folded after every optimiser step; validation, the best checkpoint and the test
    /// use the average, training the live weights. 0 = off (the reference). Ours: the
    /// demo's one-epoch runs wander (validation R@10 33-57% between checkpoints 67 steps
    /// apart), the average of the last ~1 / (1 - d) steps does not.
    pub ema_decay: f64,
    /// The ground sensors a model trains, mines, validates and tests with: `"both"` (the
    /// reference), `"camera"` (a camera-only model) or `"lidar"` (a LiDAR-only model).
    pub sensors: Sensors,
    /// Serve the frozen DINOv2 blocks from the prefix cache.
    pub prefix_cache: bool,
    /// Checkpoints leave out the frozen tensors of branches loaded from pretrained
    /// weights and record the files' sha256 instead (loading finds them in the weights
    /// cache); off: every tensor in every checkpoint (self-contained, 177 MB for the demo
    /// preset instead of its trained part).
    pub compact_checkpoints: bool,
    /// Batch size of descriptor computation (mining, validation, test).
    pub eval_batch: usize,
    /// Recall@K values reported.
    pub recall_at: Vec<usize>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            epochs: 40,
            batch: 3,
            accumulate: 1,
            queries_per_epoch: 16000,
            cache_refresh: 4000,
            neg_samples: 1000,
            negs_per_query: 10,
            negative_mining: crate::mining::NegativeMining::Hardest,
            positive_radius: 10.0,
            negative_radius: 25.0,
            margin: 0.1,
            temperature: DEFAULT_TEMPERATURE,
            weights: LossWeights::default(),
            lr: GroupLrs::default(),
            grad_clip: 0.0,
            plateau: PlateauConfig::default(),
            early_stop: 10,
            augment: LidarAugment::default(),
            modality_dropout: 0.0,
            ema_decay: 0.0,
            sensors: Sensors::Both,
            prefix_cache: true,
            compact_checkpoints: true,
            eval_batch: 8,
            recall_at: vec![1, 5, 10, 20],
        }
    }
}

impl TrainConfig {
    /// The numbers must make sense together.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if self.epochs == 0 {
            // With no epoch there is no model to save: the run ended with an I/O error on
            // best/model.json.
            return bad("train.epochs is 0: a run trains at least one epoch".into());
        }
        if self.batch == 0
            || self.accumulate == 0
            || self.cache_refresh == 0
            || self.eval_batch == 0
            || self.queries_per_epoch == 0
        {
            return bad("train.batch, accumulate, cache_refresh, eval_batch and queries_per_epoch must be >= 1".into());
        }
        if self.negs_per_query == 0 || self.neg_samples < self.negs_per_query {
            return bad(format!(
                "train.negs_per_query ({}) must be >= 1 and <= train.neg_samples ({})",
                self.negs_per_query, self.neg_samples
            ));
        }
        if !(self.positive_radius > 0.0 && self.negative_radius >= self.positive_radius) {
            return bad(format!(
                "train.positive_radius {} must be > 0 and <= negative_radius {}",
                self.positive_radius, self.negative_radius
            ));
        }
        if !(self.temperature > 0.0 && self.temperature.is_finite()) {
            return bad(format!("train.temperature {} must be > 0", self.temperature));
        }
        let w = &self.weights;
        if [w.triplet, w.aux, w.query_shift, w.contrastive].iter().any(|x| !(*x >= 0.0 && x.is_finite())) {
            return bad(format!("train.weights must be finite and >= 0: {w:?}"));
        }
        let l = &self.lr;
        let rates = [
            ("image", Some(l.image)),
            ("aerial", Some(l.aerial)),
            ("lidar", Some(l.lidar)),
            ("head", Some(l.head)),
            ("deltaq", l.deltaq),
            ("lidar_head", l.lidar_head),
        ];
        if let Some((name, x)) =
            rates.iter().find_map(|(n, x)| x.filter(|x| !(*x >= 0.0 && x.is_finite())).map(|x| (n, x)))
        {
            return bad(format!("train.lr.{name} {x} must be finite and >= 0"));
        }
        if self.grad_clip < 0.0 || !self.grad_clip.is_finite() {
            return bad(format!("train.grad_clip {} must be >= 0", self.grad_clip));
        }
        if !(0.0..=1.0).contains(&self.modality_dropout) {
            return bad(format!("train.modality_dropout {} must be in [0, 1]", self.modality_dropout));
        }
        if !(self.ema_decay == 0.0 || (self.ema_decay > 0.0 && self.ema_decay < 1.0)) {
            return bad(format!("train.ema_decay {} must be 0 (off) or in (0, 1)", self.ema_decay));
        }
        if self.recall_at.is_empty() || self.recall_at.contains(&0) {
            return bad("train.recall_at must list K values >= 1".into());
        }
        if !(self.plateau.factor > 0.0 && self.plateau.factor < 1.0) {
            return bad(format!("train.plateau.factor {} must be in (0, 1)", self.plateau.factor));
        }
        for (name, x) in [("start_at", self.plateau.start_at), ("min_lr", self.plateau.min_lr)] {
            if !(x >= 0.0 && x.is_finite()) {
                return bad(format!("train.plateau.{name} {x} must be finite and >= 0"));
            }
        }
        Ok(())
    }
}

/// `[train]` keys that are absent when unset (None), so the defaults do not list them;
/// an override may still set them.
const OPTIONAL_TRAIN_KEYS: [(&str, &str); 2] = [("lr", "deltaq"), ("lr", "lidar_head")];

/// A placeholder for an optional key that the override `assignment` (`key = value`
/// inside `[train]`) sets, so that the override finds it.
fn allow_optional_key(train: &mut toml::Table, assignment: &str) {
    let key = assignment.split_once('=').map_or(assignment, |(k, _)| k).trim();
    let Some((table, name)) = key.split_once('.') else { return };
    if OPTIONAL_TRAIN_KEYS.contains(&(table, name)) {
        if let Some(toml::Value::Table(t)) = train.get_mut(table) {
            t.entry(name).or_insert(toml::Value::Float(0.0));
        }
    }
}

/// Model + training, as one preset file holds them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    pub model: ModelConfig,
    pub train: TrainConfig,
}

impl RunConfig {
    /// Parses a preset: `[train]` (defaults for missing keys) and the model tables.
    /// `origin` names the source in errors.
    pub fn from_toml(text: &str, origin: &str, overrides: &[String]) -> Result<Self> {
        let mut table: toml::Table =
            text.parse().map_err(|e: toml::de::Error| FileError::format(origin, e.to_string()))?;
        let mut train = match table.remove(TRAIN_TABLE) {
            None => toml::Table::new(),
            Some(toml::Value::Table(t)) => t,
            Some(_) => return Err(FileError::format(origin, "[train] must be a table").into()),
        };
        // Fill the defaults so that every key can be overridden.
        let defaults = toml::Table::try_from(TrainConfig::default()).map_err(|e| TrainError::Config(e.to_string()))?;
        merge_missing(&mut train, &defaults);
        let mut model_overrides = Vec::new();
        for o in overrides {
            match o.trim_start().strip_prefix("train.") {
                Some(rest) => {
                    allow_optional_key(&mut train, rest);
                    let mut wrapper = toml::Table::new();
                    wrapper.insert(TRAIN_TABLE.into(), toml::Value::Table(std::mem::take(&mut train)));
                    let r = set_key(&mut wrapper, &format!("{TRAIN_TABLE}.{rest}"));
                    if let Some(toml::Value::Table(t)) = wrapper.remove(TRAIN_TABLE) {
                        train = t;
                    }
                    r?;
                }
                None => model_overrides.push(o.clone()),
            }
        }
        let model_text = toml::to_string(&table).map_err(|e| TrainError::Config(e.to_string()))?;
        let model = ModelConfig::from_toml(&model_text, origin, &model_overrides)?;
        let train: TrainConfig = toml::Value::Table(train)
            .try_into()
            .map_err(|e: toml::de::Error| FileError::format(origin, format!("[train]: {e}")))?;
        train.validate()?;
        Ok(Self { model, train })
    }

    /// Reads a preset file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, e))?;
        Self::from_toml(&text, &path.display().to_string(), overrides)
    }

    /// The resolved config as one TOML document (model tables and `[train]`).
    pub fn to_toml(&self) -> Result<String> {
        let mut table = toml::Table::try_from(&self.model).map_err(|e| TrainError::Config(e.to_string()))?;
        let train = toml::Table::try_from(&self.train).map_err(|e| TrainError::Config(e.to_string()))?;
        table.insert(TRAIN_TABLE.into(), toml::Value::Table(train));
        toml::to_string_pretty(&table).map_err(|e| TrainError::Config(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = include_str!("../configs/tiny.toml");

    fn epoch(r1: f64, score: f64) -> EpochRecord {
        let val = [("1".to_string(), r1), ("5".to_string(), score - r1)].into_iter().collect();
        EpochRecord { epoch: 0, train_loss: 0.0, val: Some(val), score: Some(score), val_diagnostics: None }
    }

    #[test]
    fn the_plateau_watches_r1_only_once_it_reached_the_start() {
        // The official gate: R@1, stepping from the first epoch with R@1 >= 50 on.
        let official = PlateauConfig { monitor: PlateauMonitor::R1, start_at: 50.0, ..PlateauConfig::default() };
        let (a, b, c) = (epoch(10.0, 90.0), epoch(55.0, 150.0), epoch(40.0, 120.0));
        assert_eq!(official.metric(&[], &a), None, "R@1 10 < 50: not yet");
        assert_eq!(official.metric(std::slice::from_ref(&a), &b), Some(55.0), "crossed: steps on R@1");
        assert_eq!(official.metric(&[a.clone(), b.clone()], &c), Some(40.0), "stays on once started");
        // The default: the selection score, from the first epoch.
        let ours = PlateauConfig::default();
        assert_eq!(ours.metric(&[], &a), Some(90.0));
        let no_val = EpochRecord { val: None, score: None, ..a };
        assert_eq!(official.metric(&[b], &no_val), None, "no validation, no step");
        let bad = RunConfig::from_toml(TINY, "tiny.toml", &["train.plateau.min_lr=-1".into()]);
        assert!(format!("{:?}", bad.err()).contains("train.plateau.min_lr"));
    }

    #[test]
    fn the_paper_preset_trains_as_the_official_code() {
        let cfg = RunConfig::from_toml(include_str!("../configs/paper.toml"), "paper.toml", &[]).expect("paper");
        let t = &cfg.train;
        assert_eq!((t.lr.image, t.lr.aerial, t.lr.lidar, t.lr.head), (1e-6, 1e-6, 1e-6, 1e-5));
        assert_eq!((t.lr.deltaq, t.lr.lidar_head), (Some(1e-4), Some(1e-4)));
        assert_eq!((t.plateau.monitor, t.plateau.start_at, t.plateau.min_lr), (PlateauMonitor::R1, 50.0, 1e-7));
        assert_eq!((t.plateau.factor, t.plateau.patience, t.early_stop), (0.5, 3, 0));
        assert_eq!(t.augment.scale_law, magvlaq_data::lidar::augment::ScaleLaw::LogUniformAnisotropic);
        assert_eq!((t.augment.scale_jitter, t.augment.drop_rgb), (0.1, 0.3));
        assert_eq!(
            (t.batch, t.accumulate, t.queries_per_epoch, t.cache_refresh, t.negs_per_query),
            (3, 4, 16000, 4000, 10)
        );
        // The resolved config keeps them (saved beside every run, read on resume).
        let back = RunConfig::from_toml(&cfg.to_toml().expect("toml"), "round trip", &[]).expect("back");
        assert_eq!(back, cfg);
    }

    #[test]
    fn train_table_defaults_overrides_and_round_trip() {
        let cfg = RunConfig::from_toml(TINY, "tiny.toml", &["train.epochs=2".into(), "head.margin_free=1".into()]);
        assert!(cfg.is_err(), "unknown model key must be refused");
        let cfg = RunConfig::from_toml(TINY, "tiny.toml", &["train.epochs=2".into(), "train.lr.head=0.5".into()])
            .expect("config");
        assert_eq!(cfg.train.epochs, 2);
        assert_eq!(cfg.train.lr.head, 0.5);
        assert_eq!(cfg.train.batch, TrainConfig::default().batch);
        let err = RunConfig::from_toml(TINY, "tiny.toml", &["train.nope=1".into()]).expect_err("unknown");
        assert!(err.to_string().contains("nope"), "{err}");
        let text = cfg.to_toml().expect("toml");
        let back = RunConfig::from_toml(&text, "resolved", &[]).expect("reparse");
        assert_eq!(back, cfg);
        let err = RunConfig::from_toml(TINY, "tiny.toml", &["train.epochs=0".into()]).expect_err("epochs 0");
        assert!(err.to_string().contains("train.epochs is 0"), "{err}");
        let err = RunConfig::from_toml(TINY, "tiny.toml", &["train.batch=0".into()]).expect_err("batch 0");
        assert!(err.to_string().contains("batch"), "{err}");
        for bad in ["train.temperature=0.0", "train.temperature=-1.0", "train.weights.contrastive=-0.5"] {
            let err = RunConfig::from_toml(TINY, "tiny.toml", &[bad.into()]).expect_err(bad);
            let key = if bad.contains("temperature") { "temperature" } else { "weights" };
            assert!(err.to_string().contains(key), "{bad}: {err}");
        }
        let on = RunConfig::from_toml(TINY, "tiny.toml", &["train.weights.contrastive=0.5".into()]).expect("on");
        assert_eq!((on.train.weights.contrastive, on.train.temperature), (0.5, DEFAULT_TEMPERATURE));
    }

    #[test]
    fn sensors_and_mining_settings() {
        let cfg = RunConfig::from_toml(
            TINY,
            "tiny.toml",
            &["train.sensors=\"camera\"".into(), "train.negative_mining=\"semi-hard\"".into()],
        )
        .expect("config");
        assert_eq!(cfg.train.sensors.dropped(), Some(SensorDrop::Lidar));
        assert_eq!(cfg.train.negative_mining, crate::mining::NegativeMining::SemiHard);
        assert_eq!(Sensors::Lidar.dropped(), Some(SensorDrop::Camera));
        assert_eq!(TrainConfig::default().sensors.dropped(), None);
        let back = RunConfig::from_toml(&cfg.to_toml().expect("toml"), "resolved", &[]).expect("reparse");
        assert_eq!(back, cfg);
        assert!(RunConfig::from_toml(TINY, "tiny.toml", &["train.sensors=\"radar\"".into()]).is_err());
    }
}
