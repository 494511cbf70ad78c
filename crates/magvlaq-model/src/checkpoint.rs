//! Checkpoints: a module's weights as safetensors, with a JSON file beside it holding the
//! config the weights belong to, its hash and the weights' sha256. Loading with another
//! config, a damaged file, or weights that do not fit the module is a clear error.
//!
//! `run/model.safetensors` + `run/model.json`; both written atomically. A compact
//! checkpoint (format 2) leaves out the frozen tensors of pretrained branches and lists
//! them with the files' sha256 ([`PretrainedPart`]; see [`crate::trained`]).

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use burn::store::{ApplyError, KeyRemapper, ModuleSnapshot, SafetensorsStore};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{MismatchedKey, ModelError, Result};
use crate::head::aggregator::LEGACY_PREFIXES;
use crate::magvlaq::WeightsResolver;
use crate::weights::import_onnx::{sha256_file, sha256_hex};

/// Version of the checkpoint layout that leaves out pretrained tensors: the frozen
/// tensors of a branch whose weights come from a pretrained file are not stored, the
/// file's sha256 is ([`CheckpointMeta::pretrained`]), and loading rebuilds them from the
/// weights cache. Written when something is left out.
pub const CHECKPOINT_FORMAT: u32 = 2;
/// Version of the layout that holds every tensor (still read; written when nothing is
/// left out: random-weight models, tests).
pub const FULL_CHECKPOINT_FORMAT: u32 = 1;

/// The tensors of one pretrained branch that a checkpoint leaves out.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PretrainedPart {
    /// The config's `weights` entry the branch loads (a name `magvlaq weights get` knows,
    /// or a path).
    pub weights: String,
    /// sha256 of the file it resolved to when the checkpoint was saved.
    pub sha256: String,
    /// Module paths of the tensors left out: frozen, and equal to what the file and the
    /// config alone rebuild.
    pub tensors: Vec<String>,
}

/// What the JSON beside the weights holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    /// sha256 of the canonical JSON of `config`.
    pub config_hash: String,
    pub config: serde_json::Value,
    /// sha256 of the weights file.
    pub weights_sha256: String,
    pub generator: String,
    /// Pretrained tensors left out of the weights file (format 2; empty: every tensor is
    /// in the file).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pretrained: Vec<PretrainedPart>,
}

/// The weights file of a checkpoint folder (a run's `best/`, an epoch checkpoint).
pub const MODEL_FILE: &str = "model.safetensors";
/// A run folder's best-validation model.
pub const BEST_DIR: &str = "best";
/// Where a run writes its next `best/` before swapping it in.
pub const BEST_STAGING_DIR: &str = "best.new";

/// A run folder's best model: `best/model.safetensors`, or, when a crash cut the swap of
/// a new best model between its two renames (no `best/`), the complete staged copy in
/// `best.new/`.
pub fn best_model(run: &Path) -> PathBuf {
    let best = run.join(BEST_DIR);
    let staged = run.join(BEST_STAGING_DIR);
    if !best.exists() && staged.join(MODEL_FILE).is_file() {
        return staged.join(MODEL_FILE);
    }
    best.join(MODEL_FILE)
}

/// A checkpoint path as users give it, to its weights file: a weights file itself
/// (`model.safetensors` with its `model.json`), a run folder (its best model, see
/// [`best_model`]) or a folder holding `model.safetensors`. The one place every command
/// that loads a trained model (embed, eval, index, localize, serve) resolves its path.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if !path.is_dir() {
        return Err(ModelError::Checkpoint { path: path.to_path_buf(), reason: "no such file or folder".into() });
    }
    for candidate in [best_model(path), path.join(MODEL_FILE)] {
        if candidate.is_file() {
            return Ok(candidate);
        }
    }
    Err(ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: format!("no {MODEL_FILE} in it or in its {BEST_DIR}/ folder (is the run finished?)"),
    })
}

/// The JSON path beside a weights path.
pub fn meta_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// sha256 of a config's canonical JSON (serde_json writes struct fields in order).
pub fn config_hash<C: Serialize>(config: &C) -> Result<(String, serde_json::Value)> {
    let bad = |e: serde_json::Error| ModelError::Serialise { what: "the config as JSON", reason: e.to_string() };
    let value = serde_json::to_value(config).map_err(bad)?;
    let text = serde_json::to_string(&value).map_err(bad)?;
    Ok((sha256_hex(text.as_bytes()), value))
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    magvlaq_data::atomic::write_atomic(path, bytes)
        .map_err(|e| ModelError::Format { path: path.to_path_buf(), reason: e.to_string() })
}

/// Saves every tensor of `module` to `weights` and the config beside it.
pub fn save<M: ModuleSnapshot, C: Serialize>(module: &M, config: &C, weights: &Path) -> Result<CheckpointMeta> {
    save_trained(module, config, weights, &[])
}

/// Saves the tensors of `module` but those of `pretrained` to `weights`, and the config
/// and the parts left out beside it (format 2; with no parts, [`save`]'s format 1).
/// Every tensor a part names must be one of the module's.
pub fn save_trained<M: ModuleSnapshot, C: Serialize>(
    module: &M,
    config: &C,
    weights: &Path,
    pretrained: &[PretrainedPart],
) -> Result<CheckpointMeta> {
    let mut store = SafetensorsStore::from_bytes(None);
    if !pretrained.is_empty() {
        let omit: HashSet<&str> = pretrained.iter().flat_map(|p| p.tensors.iter().map(String::as_str)).collect();
        let all: Vec<String> = module.collect(None, None, false).into_iter().map(|t| t.name).collect();
        let have: HashSet<&str> = all.iter().map(String::as_str).collect();
        if let Some(stray) = omit.iter().find(|t| !have.contains(**t)) {
            return Err(ModelError::Internal(format!(
                "a pretrained part names {stray}, which the module does not have"
            )));
        }
        let kept: Vec<String> = all.iter().filter(|t| !omit.contains(t.as_str())).cloned().collect();
        store = store.with_full_paths(kept);
    }
    module
        .save_into(&mut store)
        .map_err(|e| ModelError::Format { path: weights.to_path_buf(), reason: e.to_string() })?;
    let bytes =
        store.get_bytes().map_err(|e| ModelError::Format { path: weights.to_path_buf(), reason: e.to_string() })?;
    let bytes =
        canonical_safetensors(&bytes).map_err(|reason| ModelError::Format { path: weights.to_path_buf(), reason })?;
    write_atomic(weights, &bytes)?;
    let (hash, value) = config_hash(config)?;
    let meta = CheckpointMeta {
        format: if pretrained.is_empty() { FULL_CHECKPOINT_FORMAT } else { CHECKPOINT_FORMAT },
        config_hash: hash,
        config: value,
        weights_sha256: sha256_hex(&bytes),
        generator: format!("magvlaq-model {}", env!("CARGO_PKG_VERSION")),
        pretrained: pretrained.to_vec(),
    };
    let json = serde_json::to_vec_pretty(&meta)
        .map_err(|e| ModelError::Serialise { what: "the checkpoint's metadata", reason: e.to_string() })?;
    write_atomic(&meta_path(weights), &json)?;
    Ok(meta)
}

/// The safetensors bytes with the header's JSON keys sorted (tensors and `__metadata__`
/// alike) and no padding beyond the 8-byte alignment: the same tensors and metadata give
/// the same bytes, so the sha256 that indexes record identifies the weights. The data
/// part is unchanged (its offsets are relative to the end of the header).
pub fn canonical_safetensors(bytes: &[u8]) -> std::result::Result<Vec<u8>, String> {
    const LEN: usize = 8;
    const ALIGN: usize = 8;
    let head: [u8; LEN] = bytes.get(..LEN).and_then(|b| b.try_into().ok()).ok_or("shorter than its header length")?;
    let n = usize::try_from(u64::from_le_bytes(head)).map_err(|_| "header length overflows")?;
    let end = LEN.checked_add(n).filter(|&e| e <= bytes.len()).ok_or("header runs past the end")?;
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[LEN..end]).map_err(|e| format!("header is not JSON: {e}"))?;
    let mut text = serde_json::to_vec(&sorted(header)).map_err(|e| e.to_string())?;
    while !(LEN + text.len()).is_multiple_of(ALIGN) {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(LEN + text.len() + bytes.len() - end);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[end..]);
    Ok(out)
}

/// `v` with every object's keys in sorted order (whatever order serde_json's map keeps).
fn sorted(v: serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Object(m) => {
            let mut entries: Vec<(String, serde_json::Value)> = m.into_iter().collect();
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            serde_json::Value::Object(entries.into_iter().map(|(k, v)| (k, sorted(v))).collect())
        }
        serde_json::Value::Array(a) => serde_json::Value::Array(a.into_iter().map(sorted).collect()),
        other => other,
    }
}

/// Places the saved checkpoint `src` (weights + the JSON beside them) at `dst` as well,
/// sharing the bytes on disk (a hard link; a copy where the file system has none).
/// The run's `best/` is the epoch's checkpoint shared this way: one copy of the weights
/// on disk instead of two.
pub fn share(src: &Path, dst: &Path) -> Result<()> {
    for (from, to) in [(src.to_path_buf(), dst.to_path_buf()), (meta_path(src), meta_path(dst))] {
        magvlaq_data::atomic::link_atomic(&from, &to)
            .map_err(|e| ModelError::Format { path: to.clone(), reason: e.to_string() })?;
    }
    Ok(())
}

/// Reads a checkpoint's metadata.
pub fn read_meta(weights: &Path) -> Result<CheckpointMeta> {
    let p = meta_path(weights);
    let text = std::fs::read_to_string(&p).map_err(|e| ModelError::io(&p, e))?;
    let meta: CheckpointMeta =
        serde_json::from_str(&text).map_err(|e| ModelError::Format { path: p.clone(), reason: e.to_string() })?;
    if meta.format != CHECKPOINT_FORMAT && meta.format != FULL_CHECKPOINT_FORMAT {
        return Err(ModelError::Format {
            path: p,
            reason: format!(
                "checkpoint format {} (this build reads {FULL_CHECKPOINT_FORMAT} and {CHECKPOINT_FORMAT})",
                meta.format
            ),
        });
    }
    if meta.format == FULL_CHECKPOINT_FORMAT && !meta.pretrained.is_empty() {
        return Err(ModelError::Format {
            path: p,
            reason: format!("format {FULL_CHECKPOINT_FORMAT} holds every tensor, yet pretrained parts are listed"),
        });
    }
    Ok(meta)
}

/// Top-level (dotted) keys whose values differ between two configs.
fn differing_keys(a: &serde_json::Value, b: &serde_json::Value, prefix: &str, out: &mut Vec<String>) {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let name = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => differing_keys(u, v, &name, out),
                    _ => out.push(name),
                }
            }
        }
        _ if a != b => out.push(prefix.to_string()),
        _ => {}
    }
}

/// Loads `weights` into `module`, refusing another config (but for the
/// [`INIT_ONLY_KEYS`]), a damaged file, or tensors that do not fit.
/// A checkpoint written before a config key existed loads when the key's default is
/// the value asked for: the stored config is read back through `C` (filling new keys with
/// their defaults) before the comparison.
/// Keys that no stored tensor depends on: the initial random weights, which a checkpoint
/// overwrites, and the arithmetic of frozen inference. A config that differs from the
/// stored one only there loads it. Paths from the config's root: the head's `seed` (a
/// head config), `head.seed` and each branch's `frozen_precision` (a model config).
pub const INIT_ONLY_KEYS: &[&[&str]] = &[
    &["seed"],
    &["head", "seed"],
    &["image", "frozen_precision"],
    &["aerial", "frozen_precision"],
    &["lidar", "frozen_precision"],
];

/// `value` without the [`INIT_ONLY_KEYS`].
fn without_init_only(mut value: serde_json::Value) -> serde_json::Value {
    for path in INIT_ONLY_KEYS {
        if let Some((last, parents)) = path.split_last() {
            let mut node = Some(&mut value);
            for key in parents {
                node = node.and_then(|n| n.get_mut(*key));
            }
            if let Some(serde_json::Value::Object(map)) = node {
                map.remove(*last);
            }
        }
    }
    value
}

/// The sha256 of pretrained files, each read once (two branches often share one file).
#[derive(Default)]
pub(crate) struct Digests(BTreeMap<PathBuf, String>);

impl Digests {
    /// The sha256 of `path` (hex), hashed on its first request.
    pub(crate) fn of(&mut self, path: &Path) -> Result<String> {
        if let Some(d) = self.0.get(path) {
            return Ok(d.clone());
        }
        let d = sha256_file(path)?;
        self.0.insert(path.to_path_buf(), d.clone());
        Ok(d)
    }
}

/// Checks that each pretrained file a checkpoint left out resolves (through `resolve`)
/// to a file with the sha256 it was saved with. `weights`: the checkpoint, for messages.
pub fn check_pretrained(meta: &CheckpointMeta, weights: &Path, resolve: Option<WeightsResolver<'_>>) -> Result<()> {
    if meta.pretrained.is_empty() {
        return Ok(());
    }
    let Some(resolve) = resolve else {
        return Err(ModelError::NeedsPretrained {
            checkpoint: weights.to_path_buf(),
            weights: meta.pretrained.iter().map(|p| p.weights.clone()).collect(),
        });
    };
    let mut digests = Digests::default();
    for part in &meta.pretrained {
        let path = resolve(&part.weights)?;
        let found = digests.of(&path)?;
        if found != part.sha256 {
            return Err(ModelError::PretrainedMismatch {
                checkpoint: weights.to_path_buf(),
                weights: part.weights.clone(),
                path,
                expected: part.sha256.clone(),
                found,
            });
        }
    }
    Ok(())
}

/// The renames of [`LEGACY_PREFIXES`] as a store's key remapper.
fn legacy_remapper() -> Result<KeyRemapper> {
    LEGACY_PREFIXES.iter().try_fold(KeyRemapper::new(), |r, (old, new)| {
        // Module paths hold no regex metacharacter but `.`.
        r.add_pattern(format!("^{}", old.replace('.', r"\.")), *new)
            .map_err(|e| ModelError::Internal(format!("legacy name pattern {old:?}: {e}")))
    })
}

/// Loads the weights at `weights` into `module`, after checking that they were saved
/// with `config` (up to init-only keys) and that the file is intact. Parameters saved
/// under a name of [`LEGACY_PREFIXES`] load under their current name. A checkpoint that
/// leaves out pretrained tensors is refused ([`ModelError::NeedsPretrained`]): see
/// [`load_over_pretrained`].
pub fn load<M: ModuleSnapshot, C: Serialize + DeserializeOwned>(
    module: &mut M,
    config: &C,
    weights: &Path,
) -> Result<CheckpointMeta> {
    let meta = read_meta(weights)?;
    if !meta.pretrained.is_empty() {
        return Err(ModelError::NeedsPretrained {
            checkpoint: weights.to_path_buf(),
            weights: meta.pretrained.iter().map(|p| p.weights.clone()).collect(),
        });
    }
    load_meta(module, config, weights, meta)
}

/// [`load`] for a `module` built from the pretrained files the checkpoint names (and
/// checked with [`check_pretrained`]): the tensors it leaves out stay as `module` has
/// them. `MagVlaq::from_checkpoint` does all three steps.
pub fn load_over_pretrained<M: ModuleSnapshot, C: Serialize + DeserializeOwned>(
    module: &mut M,
    config: &C,
    weights: &Path,
) -> Result<CheckpointMeta> {
    load_meta(module, config, weights, read_meta(weights)?)
}

fn load_meta<M: ModuleSnapshot, C: Serialize + DeserializeOwned>(
    module: &mut M,
    config: &C,
    weights: &Path,
    meta: CheckpointMeta,
) -> Result<CheckpointMeta> {
    let (hash, value) = config_hash(config)?;
    let asked = without_init_only(value);
    // The stored config read back through `C` (new keys at their defaults).
    let stored = serde_json::from_value::<C>(meta.config.clone()).ok().and_then(|c| serde_json::to_value(c).ok());
    let same = hash == meta.config_hash || stored.is_some_and(|c| without_init_only(c) == asked);
    if !same {
        let mut keys = Vec::new();
        differing_keys(&without_init_only(meta.config.clone()), &asked, "", &mut keys);
        return Err(ModelError::CheckpointConfig { path: weights.to_path_buf(), differing: keys });
    }
    let found = sha256_file(weights)?;
    if found != meta.weights_sha256 {
        return Err(ModelError::Checksum { path: weights.to_path_buf(), expected: meta.weights_sha256, found });
    }
    // Partial loads are allowed at the store so the result can be reported as one error.
    // Parameter names of older checkpoints are read under their current names.
    let mut store = SafetensorsStore::from_file(weights).allow_partial(true).remap(legacy_remapper()?);
    let res = module
        .load_from(&mut store)
        .map_err(|e| ModelError::Format { path: weights.to_path_buf(), reason: e.to_string() })?;
    let mismatched: Vec<MismatchedKey> = res
        .errors
        .iter()
        .filter_map(|e| match e {
            ApplyError::ShapeMismatch { path, expected, found } => {
                Some(MismatchedKey { key: path.clone(), expected: expected.to_vec(), found: found.to_vec() })
            }
            _ => None,
        })
        .collect();
    // The pretrained tensors left out are the module's own (built from those files).
    let left_out: HashSet<&str> = meta.pretrained.iter().flat_map(|p| p.tensors.iter().map(String::as_str)).collect();
    let missing: Vec<String> =
        res.missing.iter().map(|(k, _)| k.clone()).filter(|k| !left_out.contains(k.as_str())).collect();
    if !missing.is_empty() || !res.unused.is_empty() || !res.errors.is_empty() {
        return Err(ModelError::Weights { missing, unexpected: res.unused.clone(), mismatched });
    }
    Ok(meta)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn canonical_header_sorts_keys_and_keeps_the_data() {
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let t = r#""t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}"#;
        let a = file(&format!(r#"{{"__metadata__":{{"y":"1","x":"2"}},{t}}}"#), &data);
        let b = file(&format!(r#"{{{t},"__metadata__":{{"x":"2","y":"1"}}}}   "#), &data);
        let (ca, cb) = (canonical_safetensors(&a).unwrap(), canonical_safetensors(&b).unwrap());
        assert_eq!(ca, cb, "one canonical form");
        assert_eq!(&ca[ca.len() - data.len()..], &data);
        assert_eq!((ca.len() - data.len()) % 8, 0, "the data starts aligned");
        let n = u64::from_le_bytes(ca[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&ca[8..8 + n]).unwrap().trim_end();
        assert!(header.starts_with(r#"{"__metadata__":{"x":"2","y":"1"},"t":{"data_offsets""#), "{header}");
        // The canonical file reads back as safetensors with the same tensor.
        let st = safetensors::SafeTensors::deserialize(&ca).unwrap();
        assert_eq!(st.tensor("t").unwrap().data(), &data);
        assert_eq!(canonical_safetensors(&ca).unwrap(), ca, "idempotent");
        // Damaged input is an error, not a panic.
        assert!(canonical_safetensors(&a[..4]).is_err());
        assert!(canonical_safetensors(&file("{nope", &data)).is_err());
        let mut huge = a.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(canonical_safetensors(&huge).is_err());
    }
}
