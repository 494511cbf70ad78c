//! Checkpoints that keep only what training changed (REFERENCE: the frozen encoders are
//! the pretrained DINOv2 / Utonia weights, unchanged).
//!
//! A branch whose config names pretrained weights (`image.weights`, `aerial.weights`,
//! `lidar.weights`) rebuilds its frozen tensors from that file and the config alone, so a
//! checkpoint leaves them out and records the file's sha256 instead
//! ([`PretrainedPart`]); loading ([`MagVlaq::from_checkpoint`]) resolves the file through
//! the weights cache, checks the digest and loads the rest on top. The demo preset's
//! checkpoint shrinks from 177 MB (two frozen DINOv2-S copies) to its head and Utonia.
//!
//! Which tensors are left out is decided by a probe, not by a list: a second model built
//! from the same files with another seed. A frozen tensor of a pretrained branch that is
//! bit-identical in the probe is the file's (or computed from the config); one that
//! differs was drawn at random or changed after the build, and is kept.

use std::collections::HashMap;
use std::path::Path;

use burn::store::ModuleSnapshot;
use burn::tensor::Device;

use crate::checkpoint::{self, Digests, PretrainedPart};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::magvlaq::{MagVlaq, WeightsResolver};
use crate::params::{param_paths, path_matches_prefix};

/// Offset of the probe model's seed from the head's (any other seed would do).
const PROBE_SEED_OFFSET: u64 = 0x9E37_79B9_7F4A_7C15;

/// The module paths of each branch that can load pretrained weights, with the config
/// entry naming them (branches without weights are left out).
fn pretrained_branches(cfg: &ModelConfig) -> Vec<(&str, &'static [&'static str])> {
    const IMAGE: &[&str] = &["image"];
    const AERIAL: &[&str] = &["aerial", "aerial_by_type"];
    const LIDAR: &[&str] = &["lidar"];
    [
        (cfg.image.weights.as_deref(), IMAGE),
        (cfg.aerial.weights.as_deref(), AERIAL),
        (cfg.lidar.weights.as_deref(), LIDAR),
    ]
    .into_iter()
    .filter_map(|(weights, prefixes)| weights.map(|w| (w, prefixes)))
    .collect()
}

/// The bytes of the named tensors of `module` (the others are not read).
fn tensor_bytes<M: ModuleSnapshot>(module: &M, names: &[String]) -> Result<HashMap<String, Vec<u8>>> {
    let wanted: std::collections::HashSet<&str> = names.iter().map(String::as_str).collect();
    module
        .collect(None, None, false)
        .into_iter()
        .filter(|t| wanted.contains(t.name.as_str()))
        .map(|t| {
            let bytes = t.to_bytes().map_err(ModelError::readback)?;
            Ok((t.name.clone(), bytes.to_vec()))
        })
        .collect()
}

impl MagVlaq {
    /// The probe [`pretrained_parts`](Self::pretrained_parts) compares against: the
    /// model `cfg` builds from its pretrained files with another seed, or None when no
    /// branch names weights. Its random draws come from the device's generator too:
    /// build it before seeding the device for the real model, so that one's draws stay
    /// the same.
    pub fn pretrained_probe(
        cfg: &ModelConfig,
        resolve: WeightsResolver<'_>,
        device: &Device,
    ) -> Result<Option<MagVlaq>> {
        if pretrained_branches(cfg).is_empty() {
            return Ok(None);
        }
        let mut probe_cfg = cfg.clone();
        probe_cfg.head.seed = cfg.head.seed.wrapping_add(PROBE_SEED_OFFSET);
        MagVlaq::new(&probe_cfg, Some(resolve), device).map(Some)
    }

    /// What a checkpoint of this model can leave out: per branch that loads pretrained
    /// weights (through `resolve`), its frozen tensors that a build from the file alone
    /// reproduces bit for bit (equal in `probe`, see
    /// [`pretrained_probe`](Self::pretrained_probe)), with the file's sha256. Call it on
    /// the model that trains, as built (on an autodiff device, where trainable
    /// parameters say so; frozen tensors do not change in training).
    pub fn pretrained_parts(
        &self,
        probe: &MagVlaq,
        cfg: &ModelConfig,
        resolve: WeightsResolver<'_>,
    ) -> Result<Vec<PretrainedPart>> {
        let branches = pretrained_branches(cfg);
        let params = param_paths(self);
        // Off an autodiff device no parameter requires a gradient, and a trainable block
        // would look frozen (it still equals the file before training).
        if !params.iter().any(|p| p.require_grad) {
            return Err(ModelError::Input(
                "pretrained parts are found on the model that trains (an autodiff device): no parameter of this one \
                 requires a gradient"
                    .into(),
            ));
        }
        let frozen: Vec<String> = params
            .into_iter()
            .filter(|p| {
                !p.require_grad && branches.iter().any(|(_, ps)| ps.iter().any(|b| path_matches_prefix(&p.path, b)))
            })
            .map(|p| p.path)
            .collect();
        let ours = tensor_bytes(self, &frozen)?;
        let theirs = tensor_bytes(probe, &frozen)?;
        let mut digests = Digests::default();
        let mut parts = Vec::new();
        for (weights, prefixes) in branches {
            let tensors: Vec<String> = frozen
                .iter()
                .filter(|t| prefixes.iter().any(|b| path_matches_prefix(t, b)))
                .filter(|t| matches!((ours.get(*t), theirs.get(*t)), (Some(a), Some(b)) if a == b))
                .cloned()
                .collect();
            if tensors.is_empty() {
                continue;
            }
            let sha256 = digests.of(&resolve(weights)?)?;
            parts.push(PretrainedPart { weights: weights.to_string(), sha256, tensors });
        }
        Ok(parts)
    }

    /// A trained model from its checkpoint (`weights`, the `.safetensors` file) saved
    /// with `cfg`. A checkpoint that holds every tensor needs no `resolve`; one that
    /// leaves out pretrained tensors needs it to find those files, whose sha256 must be
    /// the recorded one ([`checkpoint::check_pretrained`]).
    pub fn from_checkpoint(
        cfg: &ModelConfig,
        weights: &Path,
        resolve: Option<WeightsResolver<'_>>,
        device: &Device,
    ) -> Result<Self> {
        let meta = checkpoint::read_meta(weights)?;
        if meta.pretrained.is_empty() {
            // Every tensor comes from the checkpoint: no pretrained weights are read.
            let mut model = MagVlaq::new(cfg, None, device)?;
            checkpoint::load(&mut model, cfg, weights)?;
            return Ok(model);
        }
        checkpoint::check_pretrained(&meta, weights, resolve)?;
        let mut model = MagVlaq::new(cfg, resolve, device)?;
        checkpoint::load_over_pretrained(&mut model, cfg, weights)?;
        Ok(model)
    }
}
