//! Optimisation: Adam with parameter groups (torch `optim.Adam` semantics), global
//! gradient-norm clipping (torch `clip_grad_norm_`) and ReduceLROnPlateau (torch
//! semantics, mode "max" on validation recall by default).
//!
//! Optimiser state is keyed by each parameter's module path (the `.`-joined names burn's
//! `ModuleMapper` sees, the same keys `burn::store` writes), not by `ParamId`, so it can
//! be saved and reloaded bit for bit and checked against the module it is applied to.

mod adam;
mod clip;
mod ema;
mod plateau;
mod state;

pub use adam::{AdamSettings, GroupedAdam, ParamGroup};
pub use clip::{add_grads, clip_grad_norm, scale_grads, CLIP_NORM_EPS};
pub use ema::{WeightEma, EMA_FORMAT};
pub use magvlaq_model::params::{param_paths, path_matches_prefix, ParamInfo};
pub use plateau::{PlateauMode, PlateauSettings, ReduceLrOnPlateau};
pub use state::{OptimStateDict, StateTensor, OPTIM_STATE_FORMAT};

/// Serde for f64 values that must round-trip bit for bit through JSON or TOML, including
/// the infinities: written as Rust's shortest round-trip decimal string (`"1e-6"`,
/// `"-inf"`), read back from such a string or from a plain number.
pub(crate) mod exact_f64 {
    use serde::{Deserialize, Deserializer, Serializer};

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Text(String),
        Number(f64),
    }

    pub fn serialize<S: Serializer>(value: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&format!("{value:?}"))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Number(x) => Ok(x),
            Repr::Text(t) => t.trim().parse::<f64>().map_err(|e| serde::de::Error::custom(format!("{t:?}: {e}"))),
        }
    }
}
