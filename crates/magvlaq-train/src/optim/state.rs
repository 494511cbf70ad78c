//! Saving and reloading a [`GroupedAdam`]: a safetensors file with the moments as f32
//! tensors named `exp_avg.<path>` / `exp_avg_sq.<path>` and a JSON description (groups,
//! settings, step counts, the module's parameter shapes) in the metadata, f64 values as
//! exact strings, so a reloaded optimiser continues bit for bit.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use magvlaq_io::FileError;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use magvlaq_model::head::aggregator::current_param_path;

use super::adam::{listed, AdamSettings, GroupedAdam, ParamGroup, ParamState};
use super::exact_f64;
use crate::error::{Result, TrainError};

/// Version of the saved optimiser layout.
pub const OPTIM_STATE_FORMAT: u32 = 1;
/// Safetensors metadata key holding the JSON description of the state.
const META_KEY: &str = "magvlaq.optim";
/// Tensor-name prefixes of the first and second moments (torch's names).
const EXP_AVG: &str = "exp_avg";
const EXP_AVG_SQ: &str = "exp_avg_sq";

/// A moment tensor of a saved state, row-major f32.
#[derive(Debug, Clone, PartialEq)]
pub struct StateTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Everything a [`GroupedAdam`] holds: the description (groups, settings, per-parameter
/// step counts, the module's parameter shapes) and the moments, named
/// `exp_avg.<path>` and `exp_avg_sq.<path>`.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimStateDict {
    pub format: u32,
    pub groups: Vec<ParamGroup>,
    pub settings: AdamSettings,
    /// Calls of [`GroupedAdam::step`] so far.
    pub steps: u64,
    /// Per-parameter update counts, by path.
    pub param_steps: BTreeMap<String, u64>,
    /// Path -> shape of every float parameter of the module, fixed at the first step.
    pub signature: Option<BTreeMap<String, Vec<usize>>>,
    pub tensors: BTreeMap<String, StateTensor>,
}

/// The JSON text under `key` in a safetensors file's metadata and its tensors, every one
/// f32 (the optimiser state and the weight average are both written so); `what` names the
/// kind of file in the errors.
/// `map` with its keys' parameter paths under their current names (older files name a
/// few modules differently: `magvlaq_model::head::aggregator::LEGACY_PREFIXES`). A key
/// is `<kind>.<path>` when `kinded`, else the path. Two keys that name one parameter are
/// an error, not one dropped.
pub(super) fn current_paths<V>(
    map: BTreeMap<String, V>,
    kinded: bool,
) -> std::result::Result<BTreeMap<String, V>, String> {
    let mut out = BTreeMap::new();
    for (key, value) in map {
        let renamed = match key.split_once('.') {
            Some((kind, path)) if kinded => format!("{kind}.{}", current_param_path(path)),
            _ if kinded => key.clone(),
            _ => current_param_path(&key).into_owned(),
        };
        if out.insert(renamed.clone(), value).is_some() {
            return Err(format!("{key} and another entry both name {renamed}"));
        }
    }
    Ok(out)
}

pub(super) fn read_f32_file(
    bytes: &[u8],
    key: &str,
    what: &str,
) -> std::result::Result<(String, BTreeMap<String, StateTensor>), String> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(key))
        .cloned()
        .ok_or_else(|| format!("no {key:?} metadata (not {what} file)"))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let mut tensors = BTreeMap::new();
    for (name, view) in st.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(format!("{name} is {:?}, expected F32", view.dtype()));
        }
        let data = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        tensors.insert(name.to_string(), StateTensor { shape: view.shape().to_vec(), data });
    }
    Ok((json, tensors))
}

/// The JSON form of the description, f64 values as exact strings.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MetaRepr {
    format: u32,
    groups: Vec<GroupRepr>,
    settings: SettingsRepr,
    steps: u64,
    param_steps: BTreeMap<String, u64>,
    signature: Option<BTreeMap<String, Vec<usize>>>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GroupRepr {
    name: String,
    prefixes: Vec<String>,
    #[serde(with = "exact_f64")]
    lr: f64,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SettingsRepr {
    #[serde(with = "exact_f64")]
    beta1: f64,
    #[serde(with = "exact_f64")]
    beta2: f64,
    #[serde(with = "exact_f64")]
    eps: f64,
    #[serde(with = "exact_f64")]
    weight_decay: f64,
}

impl GroupedAdam {
    /// The whole state, moments copied.
    pub fn state_dict(&self) -> OptimStateDict {
        let mut tensors = BTreeMap::new();
        for (path, s) in &self.states {
            tensors
                .insert(format!("{EXP_AVG}.{path}"), StateTensor { shape: s.shape.clone(), data: s.exp_avg.clone() });
            tensors.insert(
                format!("{EXP_AVG_SQ}.{path}"),
                StateTensor { shape: s.shape.clone(), data: s.exp_avg_sq.clone() },
            );
        }
        OptimStateDict {
            format: OPTIM_STATE_FORMAT,
            groups: self.groups.clone(),
            settings: self.settings,
            steps: self.steps,
            param_steps: self.states.iter().map(|(p, s)| (p.clone(), s.step)).collect(),
            signature: self.signature.clone(),
            tensors,
        }
    }

    /// Rebuilds an optimiser from [`state_dict`](Self::state_dict), checking that it is
    /// complete and consistent.
    pub fn from_state_dict(mut dict: OptimStateDict) -> Result<Self> {
        if dict.format != OPTIM_STATE_FORMAT {
            return Err(TrainError::Invalid(format!(
                "optimiser state format {} (this build reads {OPTIM_STATE_FORMAT})",
                dict.format
            )));
        }
        let mut adam = Self::new(dict.groups, dict.settings)?;
        for (path, step) in &dict.param_steps {
            let mut take = |kind: &str| {
                dict.tensors
                    .remove(&format!("{kind}.{path}"))
                    .ok_or_else(|| TrainError::Invalid(format!("optimiser state lacks {kind} of {path}")))
            };
            let (m, v) = (take(EXP_AVG)?, take(EXP_AVG_SQ)?);
            let n: usize = m.shape.iter().product();
            if m.shape != v.shape || m.data.len() != n || v.data.len() != n || *step == 0 {
                return Err(TrainError::Invalid(format!(
                    "optimiser state of {path} is inconsistent (shapes {:?} / {:?}, {} / {} values, step {step})",
                    m.shape,
                    v.shape,
                    m.data.len(),
                    v.data.len()
                )));
            }
            if let Some(sig) = &dict.signature {
                if sig.get(path) != Some(&m.shape) {
                    return Err(TrainError::Invalid(format!(
                        "optimiser state of {path} (shape {:?}) does not match its module signature {:?}",
                        m.shape,
                        sig.get(path)
                    )));
                }
            }
            adam.states
                .insert(path.clone(), ParamState { step: *step, shape: m.shape, exp_avg: m.data, exp_avg_sq: v.data });
        }
        if !dict.tensors.is_empty() {
            let extra: Vec<String> = dict.tensors.keys().cloned().collect();
            return Err(TrainError::Invalid(format!(
                "optimiser state has tensors of no parameter: {}",
                listed(&extra)
            )));
        }
        if !adam.states.is_empty() && dict.signature.is_none() {
            return Err(TrainError::Invalid("optimiser state has moments but no module signature".into()));
        }
        adam.signature = dict.signature;
        adam.steps = dict.steps;
        Ok(adam)
    }

    /// The state as a safetensors file: the moments as f32 tensors, the description as
    /// JSON in the metadata (f64 values as exact strings).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let meta = MetaRepr {
            format: OPTIM_STATE_FORMAT,
            groups: self
                .groups
                .iter()
                .map(|g| GroupRepr { name: g.name.clone(), prefixes: g.prefixes.clone(), lr: g.lr })
                .collect(),
            settings: SettingsRepr {
                beta1: self.settings.beta1,
                beta2: self.settings.beta2,
                eps: self.settings.eps,
                weight_decay: self.settings.weight_decay,
            },
            steps: self.steps,
            param_steps: self.states.iter().map(|(p, s)| (p.clone(), s.step)).collect(),
            signature: self.signature.clone(),
        };
        let bad = |e: String| TrainError::Invalid(format!("optimiser state: {e}"));
        let json = serde_json::to_string(&meta).map_err(|e| bad(e.to_string()))?;
        let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut bytes: Vec<(String, &[usize], Vec<u8>)> = Vec::with_capacity(2 * self.states.len());
        for (path, s) in &self.states {
            bytes.push((format!("{EXP_AVG}.{path}"), &s.shape, le(&s.exp_avg)));
            bytes.push((format!("{EXP_AVG_SQ}.{path}"), &s.shape, le(&s.exp_avg_sq)));
        }
        let views = bytes
            .iter()
            .map(|(name, shape, b)| TensorView::new(Dtype::F32, shape.to_vec(), b).map(|v| (name.as_str(), v)))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| bad(e.to_string()))?;
        let metadata = HashMap::from([(META_KEY.to_string(), json)]);
        safetensors::serialize(views, Some(metadata)).map_err(|e| bad(e.to_string()))
    }

    /// Reads [`to_bytes`](Self::to_bytes) output.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |e: String| TrainError::Invalid(format!("optimiser state: {e}"));
        let (json, tensors) = read_f32_file(bytes, META_KEY, "an optimiser state").map_err(bad)?;
        let meta: MetaRepr = serde_json::from_str(&json).map_err(|e| bad(e.to_string()))?;
        let signature = meta.signature.map(|s| current_paths(s, false)).transpose().map_err(bad)?;
        Self::from_state_dict(OptimStateDict {
            format: meta.format,
            groups: meta
                .groups
                .into_iter()
                .map(|g| ParamGroup { name: g.name, prefixes: g.prefixes, lr: g.lr })
                .collect(),
            settings: AdamSettings {
                beta1: meta.settings.beta1,
                beta2: meta.settings.beta2,
                eps: meta.settings.eps,
                weight_decay: meta.settings.weight_decay,
            },
            steps: meta.steps,
            param_steps: current_paths(meta.param_steps, false).map_err(bad)?,
            signature,
            tensors: current_paths(tensors, true).map_err(bad)?,
        })
    }

    /// Writes the state to `path` atomically (temp file + rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes()?;
        magvlaq_data::atomic::write_atomic(path, &bytes)?;
        Ok(())
    }

    /// Reads a state written by [`save`](Self::save), whatever its groups. Whether it
    /// fits the model is checked at the next step (or by [`check`](Self::check)).
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| FileError::io(path, e))?;
        Self::from_bytes(&bytes).map_err(|e| match e {
            TrainError::Invalid(reason) | TrainError::Config(reason) => FileError::format(path, reason).into(),
            other => other,
        })
    }

    /// Resumes a state written by [`save`](Self::save) for the configured `groups`: the
    /// names and prefixes must match; the rates and settings are the saved ones (the rates
    /// carry the scheduler's reductions). See [`check_config`](Self::check_config) to
    /// compare the settings as well.
    pub fn load(path: &Path, groups: &[ParamGroup]) -> Result<Self> {
        let adam = Self::read(path)?;
        adam.check_groups(groups).map_err(|e| FileError::format(path, e))?;
        Ok(adam)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saved_paths_are_read_under_their_current_names() {
        let kinded: BTreeMap<String, u8> =
            [("exp_avg.head.vlaq.queries".to_string(), 1), ("exp_avg_sq.head.deltaq.w".to_string(), 2)].into();
        let got = current_paths(kinded, true).unwrap();
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            ["exp_avg.head.aggregator.Vlaq.queries", "exp_avg_sq.head.deltaq.w"]
        );
        let plain: BTreeMap<String, u8> = [("head.gem.p".to_string(), 1), ("image.x".to_string(), 2)].into();
        let got = current_paths(plain, false).unwrap();
        assert_eq!(got.keys().collect::<Vec<_>>(), ["head.aggregator.Gem.p", "image.x"]);
        // An old and a new name of one parameter: refused, not one of them dropped.
        let both: BTreeMap<String, u8> =
            [("head.boq.a".to_string(), 1), ("head.aggregator.Boq.a".to_string(), 2)].into();
        let e = current_paths(both, false).unwrap_err();
        assert!(e.contains("head.aggregator.Boq.a"), "{e}");
    }
}
