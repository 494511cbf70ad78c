//! A trained model as the index and the localiser need it: the weights, the config they
//! were saved with (read from the checkpoint itself) and the hash that stamps an index.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use magvlaq_io::FileError;
use magvlaq_model::checkpoint::{self, CheckpointMeta};
use magvlaq_model::config::ModelConfig;
use magvlaq_model::magvlaq::{MagVlaq, WeightsResolver};
use magvlaq_model::weights::import_onnx::sha256_hex;
use magvlaq_retrieval::index::ModelStamp;

use crate::error::Result;

/// A checkpoint path as users give it: a weights file (`model.safetensors` with its
/// `model.json`), a run directory (its `best/` model) or a folder holding the file (see
/// [`magvlaq_model::checkpoint::resolve`], which every command uses).
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf> {
    Ok(checkpoint::resolve(path)?)
}

/// The identity of a trained model an index records: its weights file's sha256, and for
/// a compact checkpoint the pretrained files' digests as well (the same trained tensors
/// over other pretrained weights are another model).
pub fn model_hash(meta: &CheckpointMeta) -> String {
    if meta.pretrained.is_empty() {
        return meta.weights_sha256.clone();
    }
    let mut text = meta.weights_sha256.clone();
    for part in &meta.pretrained {
        text.push_str(&format!("\n{} {}", part.weights, part.sha256));
    }
    sha256_hex(text.as_bytes())
}

/// A checkpoint's metadata and the stamp an index built with it carries.
pub fn checkpoint_stamp(path: &Path) -> Result<(CheckpointMeta, ModelStamp)> {
    let weights = resolve_checkpoint(path)?;
    let meta = checkpoint::read_meta(&weights)?;
    let stamp = ModelStamp {
        hash: model_hash(&meta),
        config_hash: meta.config_hash.clone(),
        source: weights.display().to_string(),
    };
    Ok((meta, stamp))
}

/// A model loaded from a checkpoint, with its config and stamp.
pub struct TrainedModel {
    pub model: MagVlaq,
    pub config: ModelConfig,
    pub meta: CheckpointMeta,
    pub stamp: ModelStamp,
    pub device: Device,
}

impl TrainedModel {
    /// Loads `path` (see [`resolve_checkpoint`]); the config comes from the checkpoint,
    /// so no preset is needed, and the checkpoint's sha256 is verified. `resolve` finds
    /// the pretrained files a compact checkpoint leaves out (none needed for one that
    /// holds every tensor).
    pub fn load(path: &Path, resolve: Option<WeightsResolver<'_>>, device: &Device) -> Result<Self> {
        let weights = resolve_checkpoint(path)?;
        let (meta, stamp) = checkpoint_stamp(&weights)?;
        let config: ModelConfig = serde_json::from_value(meta.config.clone()).map_err(|e| {
            FileError::format(checkpoint::meta_path(&weights), format!("the config it records is unreadable: {e}"))
        })?;
        let model = MagVlaq::from_checkpoint(&config, &weights, resolve, device)?;
        Ok(Self { model, config, meta, stamp, device: device.clone() })
    }

    /// The model with its frozen encoders computing in `precision` (its config says so
    /// too). Its stamp stays: the weights are the same.
    pub fn with_frozen_precision(mut self, precision: magvlaq_model::encoders::FrozenPrecision) -> Self {
        self.model = self.model.with_frozen_precision(precision);
        self.config.set_frozen_precision(precision);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magvlaq_model::checkpoint::{PretrainedPart, CHECKPOINT_FORMAT, FULL_CHECKPOINT_FORMAT};

    fn meta(pretrained: Vec<PretrainedPart>) -> CheckpointMeta {
        CheckpointMeta {
            format: if pretrained.is_empty() { FULL_CHECKPOINT_FORMAT } else { CHECKPOINT_FORMAT },
            config_hash: "c".repeat(64),
            config: serde_json::Value::Null,
            weights_sha256: "a".repeat(64),
            generator: "test".into(),
            pretrained,
        }
    }

    fn part(sha256: &str) -> PretrainedPart {
        PretrainedPart { weights: "dinov2-small".into(), sha256: sha256.into(), tensors: vec!["image.x".into()] }
    }

    #[test]
    fn a_compact_checkpoint_is_identified_with_its_pretrained_files() {
        // A full checkpoint: its weights file's digest, as indexes have always recorded.
        assert_eq!(model_hash(&meta(Vec::new())), "a".repeat(64));
        // The same trained tensors over other pretrained weights: another model.
        let (one, two) =
            (model_hash(&meta(vec![part(&"1".repeat(64))])), model_hash(&meta(vec![part(&"2".repeat(64))])));
        assert_ne!(one, two);
        assert_ne!(one, "a".repeat(64));
        assert_eq!(one, model_hash(&meta(vec![part(&"1".repeat(64))])), "deterministic");
    }
}
