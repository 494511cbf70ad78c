//! The whole model's configuration: both DINOv2 branches, Utonia, the head. Presets live
//! in `configs/*.toml`; any key can be overridden with `key.path=value` strings (the CLI's
//! `--set`). Unknown keys are errors that name the key.

use std::path::Path;

use serde::{Deserialize, Serialize};

use magvlaq_data::lidar::{UtoniaInputConfig, UTONIA_VOXEL_M};

use crate::adapt::AdaptMode;
use crate::encoders::dinov2::Dinov2Preset;
use crate::encoders::utonia::{PatchRule, UtoniaAdapt, UtoniaPreset};
use crate::error::{ModelError, Result};
use crate::head::HeadConfig;
use crate::preprocess::{Normalization, Preprocess};

/// The training table of a preset file, which the model config skips.
pub const TRAIN_TABLE: &str = "train";

/// One DINOv2 branch (ground camera or aerial tiles).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageBranchConfig {
    pub preset: Dinov2Preset,
    /// Four register tokens (the reg4 checkpoints).
    #[serde(default)]
    pub registers: bool,
    /// Weights: a name known to `magvlaq weights get` or a file path; none = random.
    #[serde(default)]
    pub weights: Option<String>,
    pub adapt: AdaptMode,
    /// Blocks whose patch tokens are the scales (shallow first).
    pub out_blocks: Vec<usize>,
    /// Square input size in pixels (a multiple of 14).
    pub input_size: usize,
    /// Channel normalisation: `"ImageNet"` (the default) or `"MagVlaqLoader"` (mean 0.5,
    /// std 0.22: the official KITTI360-AG loader, both branches).
    #[serde(default)]
    pub normalization: Normalization,
    /// torchvision `CenterCrop` side in pixels before the resize; 0 = none (the default).
    /// The official KITTI360-AG loader crops the 320 px tiles to 256.
    #[serde(default)]
    pub center_crop: usize,
    /// Which output blocks pass DINOv2's final LayerNorm: `every_block` (the default;
    /// torch-hub, HF `Dinov2Backbone`) or `last_block` (the official MAG-VLAQ: the
    /// shallower blocks enter the fusion as the raw residual stream).
    #[serde(default)]
    pub final_norm: crate::encoders::dinov2::FinalNorm,
    /// How the position grid is resized to the input's patch grid: `hf` (the default) or
    /// `torch_hub` (the official MAG-VLAQ, which loads DINOv2 from torch-hub: the grid
    /// resized by the scale factor `(side + 0.1) / 37`). Left out of the saved config when
    /// default, so configs and caches of earlier runs keep their hashes.
    #[serde(default, skip_serializing_if = "crate::encoders::dinov2::PosResize::is_default")]
    pub pos_resize: crate::encoders::dinov2::PosResize,
    /// Camera images per ground sample, each resized to `input_size` squared on its own
    /// and joined side by side (the official nuScenes-AG loader: 6, 224 x 1344 from six
    /// cameras, 1,536 patch tokens). 1 (the default): the sample's images joined first and
    /// the whole resized to `input_size` squared. Must be 1 or the dataset's cameras per
    /// query ([`ModelConfig::check_cameras`]); the aerial branch takes 1.
    #[serde(default = "one_panel")]
    pub panels: usize,
    /// Aerial branch only: one encoder per map type when the head reads two
    /// (`head.map_types = 2`: satellite and road map), each from the same weights and
    /// trained on its own map type (the official `DBVanilla2D`, `share_dbfe = False`).
    /// false (the default): one encoder shared by the map types.
    #[serde(default)]
    pub encoder_per_map_type: bool,
    /// The arithmetic of the frozen blocks' dense layers in inference and in the frozen
    /// prefix of training: `f32` (the default) or `bf16` (operands rounded to bfloat16,
    /// sums in f32; about twice as fast on CPUs with AVX512-BF16, `magvlaq doctor` says
    /// whether this one has it). Trainable blocks always compute in f32. Left out of the
    /// saved config when default.
    #[serde(default, skip_serializing_if = "crate::encoders::FrozenPrecision::is_default")]
    pub frozen_precision: crate::encoders::FrozenPrecision,
}

fn one_panel() -> usize {
    1
}

impl ImageBranchConfig {
    /// What this branch does to an image before DINOv2: centre crop, resize to
    /// `input_size` squared (each of `panels` camera images on its own), normalise. Every
    /// caller that feeds this branch uses it.
    pub fn preprocess(&self) -> Preprocess {
        Preprocess::square(self.input_size)
            .with_normalization(self.normalization)
            .with_center_crop(self.center_crop)
            .with_panels(self.panels)
    }
}

/// The Utonia branch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarBranchConfig {
    pub preset: UtoniaPreset,
    #[serde(default)]
    pub weights: Option<String>,
    pub adapt: UtoniaAdapt,
    /// Stages whose features are the scales (MAG-VLAQ: 0, 2, 4).
    pub out_stages: Vec<usize>,
    /// Input voxel size in metres (the reference: 0.05). Stage s pools cells of
    /// `voxel_m * 2^s`; a scan already voxelised coarser than `voxel_m` pools nothing in the
    /// first stages (KITTI360-AG's 0.5 m scans at 5 cm: stages 0-3 keep every point).
    #[serde(default = "reference_voxel_m")]
    pub voxel_m: f32,
    /// Feed scans rotated north-up with the vehicle heading (KITTI oxts yaw) instead of
    /// the sensor frame (the reference). See `UtoniaInputConfig::north_up`.
    #[serde(default)]
    pub north_up: bool,
    /// Side in metres of the square around the sensor whose points are fed (0: the whole
    /// scan, the reference). See `UtoniaInputConfig::crop_m`.
    #[serde(default)]
    pub crop_m: f32,
    /// How Utonia's patch size follows the clouds of a batch: `batch_min` (the default;
    /// the reference without flash attention) or `per_cloud` (the official MAG-VLAQ, which
    /// runs Utonia with flash attention: a cloud's tokens do not depend on its batch).
    #[serde(default)]
    pub patch_rule: PatchRule,
    /// Which camera colours the points: `ground_camera` (the default; nuScenes-AG: its
    /// six cameras, the official loader's), `fisheye_pair` (KITTI360-AG's fisheye
    /// 02 + 03, the official loader's; the paper preset's) or `none`.
    #[serde(default)]
    pub colours: magvlaq_data::lidar::colour::PointColours,
    /// Which serialisation curve each block of a stage reads: `{ mode = "fixed" }` (the
    /// default: block i takes order i) or `{ mode = "shuffled", seed = N }` (each stage
    /// permutes the orders first, a permutation drawn from N; the official code draws a
    /// fresh one at every forward, evaluation included).
    #[serde(default)]
    pub curve_order: crate::encoders::utonia::CurveOrder,
    /// Whether Utonia's stem (the input embedding) trains with the trainable stages
    /// (default false; the official `UtoniaFE` always unfreezes it, the paper preset's
    /// true). The whole network then runs with a graph and its tokens are never cached.
    #[serde(default)]
    pub train_stem: bool,
    /// Stochastic depth in training forwards: the drop rate of the last block, rising
    /// linearly from 0 at the first (default 0; the official 0.1). Applied in the stages
    /// that run with a graph (all of them with `train_stem`); evaluation never drops.
    #[serde(default)]
    pub drop_path: f32,
    /// The arithmetic of the frozen blocks' dense layers (as the image branches'
    /// `frozen_precision`; the sparse convolutions stay f32). Left out when default.
    #[serde(default, skip_serializing_if = "crate::encoders::FrozenPrecision::is_default")]
    pub frozen_precision: crate::encoders::FrozenPrecision,
}

fn reference_voxel_m() -> f32 {
    UTONIA_VOXEL_M
}

/// Tables of a preset read into structs that refuse unknown fields (the branches): an
/// override may add a key there that the preset leaves out.
const STRICT_SECTIONS: [&str; 3] = ["image", "aerial", "lidar"];

impl LidarBranchConfig {
    /// `base` (sampling, channels) with this encoder's voxel size: every caller that turns
    /// scans into input for this model goes through here.
    pub fn input_config(&self, base: UtoniaInputConfig) -> UtoniaInputConfig {
        UtoniaInputConfig { voxel_m: self.voxel_m, north_up: self.north_up, crop_m: self.crop_m, ..base }
    }
}

/// Everything that decides the model's architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub name: String,
    pub image: ImageBranchConfig,
    pub aerial: ImageBranchConfig,
    pub lidar: LidarBranchConfig,
    pub head: HeadConfig,
}

fn bad(path: &str, reason: impl std::fmt::Display) -> ModelError {
    ModelError::Format { path: path.into(), reason: reason.to_string() }
}

/// Sets `key.path` in a TOML table to `value` (parsed as a TOML value, else a string).
pub fn set_key(root: &mut toml::Table, assignment: &str) -> Result<()> {
    let (key, raw) = assignment
        .split_once('=')
        .ok_or_else(|| ModelError::Override { assignment: assignment.into(), reason: "not key=value".into() })?;
    let value: toml::Value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut table = root;
    for (i, p) in parts.iter().enumerate() {
        if i + 1 == parts.len() {
            if !table.contains_key(*p) {
                return Err(ModelError::Override {
                    assignment: assignment.into(),
                    reason: format!("no key {p:?} here (known: {})", keys(table)),
                });
            }
            table.insert((*p).to_string(), value);
            return Ok(());
        }
        table = match table.get_mut(*p) {
            Some(toml::Value::Table(t)) => t,
            _ => {
                return Err(ModelError::Override {
                    assignment: assignment.into(),
                    reason: format!("{p:?} is not a table of the config"),
                })
            }
        };
    }
    Err(ModelError::Override { assignment: assignment.into(), reason: "empty key".into() })
}

fn keys(t: &toml::Table) -> String {
    t.keys().cloned().collect::<Vec<_>>().join(", ")
}

impl ModelConfig {
    /// Sets every branch's `frozen_precision` (no stored tensor depends on it, so a
    /// checkpoint loads under either).
    pub fn set_frozen_precision(&mut self, precision: crate::encoders::FrozenPrecision) {
        self.image.frozen_precision = precision;
        self.aerial.frozen_precision = precision;
        self.lidar.frozen_precision = precision;
    }

    /// Refuses `image.panels` > 1 on a dataset whose queries do not have exactly that many
    /// camera images (the joined image would be cut inside a camera).
    pub fn check_cameras(&self, kind: magvlaq_data::DatasetKind) -> Result<()> {
        let (panels, cameras) = (self.image.panels, kind.cameras_per_query());
        if panels > 1 && panels != cameras {
            return Err(ModelError::Config(format!(
                "image.panels = {panels} resizes {panels} camera images one by one, but a {kind} query has \
                 {cameras} (set image.panels to {cameras} or 1)"
            )));
        }
        Ok(())
    }

    /// Parses TOML text, applies overrides, validates. `origin` names the source in errors.
    /// A preset's `[train]` table (read by magvlaq-train) is not part of the model and is
    /// skipped, as are overrides of it.
    pub fn from_toml(text: &str, origin: &str, overrides: &[String]) -> Result<Self> {
        let mut table: toml::Table = text.parse().map_err(|e| bad(origin, e))?;
        table.remove(TRAIN_TABLE);
        let overrides: Vec<&String> =
            overrides.iter().filter(|o| !o.trim_start().starts_with(&format!("{TRAIN_TABLE}."))).collect();
        // Defaults first, so a preset may leave head keys out and overrides still find them.
        let defaults: toml::Table = toml::Table::try_from(HeadConfig::default()).map_err(|e| bad(origin, e))?;
        if let Some(toml::Value::Table(head)) = table.get_mut("head") {
            merge_missing(head, &defaults);
        }
        // The branch tables are structs that refuse unknown fields: an override may add any
        // key there (a preset may leave out optional keys, e.g. `weights` or `north_up`),
        // and serde names a key the struct does not declare.
        for o in &overrides {
            let key = o.split_once('=').map_or("", |(k, _)| k.trim());
            let Some((section, name)) = key.split_once('.') else { continue };
            if STRICT_SECTIONS.contains(&section) && !name.is_empty() && !name.contains('.') {
                if let Some(toml::Value::Table(t)) = table.get_mut(section) {
                    // A placeholder, replaced by the override below.
                    t.entry(name).or_insert(toml::Value::Boolean(false));
                }
            }
        }
        for o in overrides {
            set_key(&mut table, o)?;
        }
        let cfg: ModelConfig = toml::Value::Table(table).try_into().map_err(|e| bad(origin, e))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads a preset file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        Self::from_toml(&text, &path.display().to_string(), overrides)
    }

    /// The resolved config as TOML (saved beside every run).
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self)
            .map_err(|e| ModelError::Serialise { what: "the config as TOML", reason: e.to_string() })
    }

    /// The pieces must agree: token widths, scale counts, input sizes.
    pub fn validate(&self) -> Result<()> {
        self.head.validate()?;
        let scales = self.head.scales();
        for (name, b) in [("image", &self.image), ("aerial", &self.aerial)] {
            if b.input_size == 0 || !b.input_size.is_multiple_of(14) {
                return Err(ModelError::Config(format!(
                    "{name}.input_size {} must be a positive multiple of 14",
                    b.input_size
                )));
            }
        }
        if self.image.panels == 0 || self.aerial.panels != 1 {
            return Err(ModelError::Config(format!(
                "image.panels must be >= 1 (got {}) and aerial.panels 1 (got {}): a tile is one image",
                self.image.panels, self.aerial.panels
            )));
        }
        if self.image.encoder_per_map_type {
            return Err(ModelError::Config(
                "image.encoder_per_map_type: map types are the aerial branch's (aerial.encoder_per_map_type)".into(),
            ));
        }
        if self.image.out_blocks.len() != scales || self.lidar.out_stages.len() != scales {
            return Err(ModelError::Config(format!(
                "image.out_blocks ({}) and lidar.out_stages ({}) must both list head.lidar_dims' {scales} scales",
                self.image.out_blocks.len(),
                self.lidar.out_stages.len()
            )));
        }
        if self.head.aerial_all_scales && self.aerial.out_blocks.len() != scales {
            return Err(ModelError::Config(format!(
                "head.aerial_all_scales reads every aerial scale: aerial.out_blocks ({}) must list head.lidar_dims' \
                 {scales} scales",
                self.aerial.out_blocks.len()
            )));
        }
        let dim = |p: Dinov2Preset| crate::encoders::dinov2::Dinov2Config::preset(p, false).dim;
        if dim(self.image.preset) != self.head.image_dim || dim(self.aerial.preset) != self.head.aerial_dim {
            return Err(ModelError::Config(format!(
                "head.image_dim {} / aerial_dim {} must be the DINOv2 widths {} / {}",
                self.head.image_dim,
                self.head.aerial_dim,
                dim(self.image.preset),
                dim(self.aerial.preset)
            )));
        }
        if !(self.lidar.voxel_m.is_finite() && self.lidar.voxel_m > 0.0) {
            return Err(ModelError::Config(format!(
                "lidar.voxel_m {} must be a positive size in metres",
                self.lidar.voxel_m
            )));
        }
        if !(self.lidar.crop_m.is_finite() && self.lidar.crop_m >= 0.0) {
            return Err(ModelError::Config(format!(
                "lidar.crop_m {} must be 0 (the whole scan) or a positive side in metres",
                self.lidar.crop_m
            )));
        }
        let utonia = crate::encoders::utonia::UtoniaConfig::preset(self.lidar.preset);
        let widths: Vec<usize> = self
            .lidar
            .out_stages
            .iter()
            .map(|&s| {
                utonia
                    .channels
                    .get(s)
                    .copied()
                    .ok_or_else(|| ModelError::Config(format!("lidar stage {s} does not exist")))
            })
            .collect::<Result<_>>()?;
        if widths != self.head.lidar_dims {
            return Err(ModelError::Config(format!(
                "head.lidar_dims {:?} must be the Utonia stage widths {widths:?}",
                self.head.lidar_dims
            )));
        }
        Ok(())
    }
}

/// Inserts the keys of `defaults` that `dst` lacks, recursively into tables.
pub fn merge_missing(dst: &mut toml::Table, defaults: &toml::Table) {
    for (k, v) in defaults {
        match (dst.get_mut(k), v) {
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge_missing(d, s),
            (Some(_), _) => {}
            (None, _) => {
                dst.insert(k.clone(), v.clone());
            }
        }
    }
}
