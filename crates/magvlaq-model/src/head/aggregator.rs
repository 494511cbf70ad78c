//! The head's aggregator: one module, VLAQ, GeM or BoQ, as `head.aggregator` chose
//! ([`AggregatorKind`]; static VLAQ and ODE-C VLAQ share the VLAQ module, the shift comes
//! from the head's DeltaQ).
//!
//! Its parameters live under `head.aggregator.<Variant>.` (burn names an enum module's
//! parameters by its variant): `head.aggregator.Vlaq.queries`, `head.aggregator.Gem.p`.
//! Checkpoints written before this enum held three optional fields (`head.vlaq.`,
//! `head.gem.`, `head.boq.`); [`LEGACY_PREFIXES`] maps those names, and every reader of
//! saved parameters (model checkpoints, optimiser states, weight averages) goes through
//! [`current_param_path`].

use std::borrow::Cow;

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::aggregate::{Boq, Gem, Vlaq};
use crate::error::{ModelError, Result};
use crate::head::config::{AggregatorKind, HeadConfig};

/// Seed offsets of the aggregators, from the head's seed (their values before the enum,
/// so a seeded head starts with the same parameters).
const SEED_VLAQ: u64 = 1;
const SEED_GEM: u64 = 4;
const SEED_BOQ: u64 = 7;

/// Module-path prefixes of checkpoints saved before [`Aggregator`] (three `Option`
/// fields of the head), and their names now.
pub const LEGACY_PREFIXES: [(&str, &str); 3] = [
    ("head.vlaq.", "head.aggregator.Vlaq."),
    ("head.gem.", "head.aggregator.Gem."),
    ("head.boq.", "head.aggregator.Boq."),
];

/// A saved parameter's module path as this build names it: a [`LEGACY_PREFIXES`] name
/// renamed, any other path unchanged.
pub fn current_param_path(path: &str) -> Cow<'_, str> {
    for (old, new) in LEGACY_PREFIXES {
        if let Some(rest) = path.strip_prefix(old) {
            return Cow::Owned(format!("{new}{rest}"));
        }
    }
    Cow::Borrowed(path)
}

/// The ground and aerial aggregator of the head.
#[derive(Module, Debug)]
pub enum Aggregator {
    /// VLAQ (static or ODE-C: the ground side's shift is an input).
    Vlaq(Vlaq),
    /// GeM pooling + projection.
    Gem(Gem),
    /// Bag-of-Queries.
    Boq(Boq),
}

impl Aggregator {
    /// The seeded aggregator `cfg.aggregator` names.
    pub fn new(cfg: &HeadConfig, device: &Device) -> Result<Self> {
        Ok(match cfg.aggregator {
            AggregatorKind::Vlaq | AggregatorKind::OdecVlaq => {
                Self::Vlaq(Vlaq::new(&cfg.vlaq, cfg.seed.wrapping_add(SEED_VLAQ), device)?)
            }
            AggregatorKind::Gem => Self::Gem(Gem::new(&cfg.gem_config(), cfg.seed.wrapping_add(SEED_GEM), device)?),
            AggregatorKind::Boq => Self::Boq(Boq::new(&cfg.boq, cfg.seed.wrapping_add(SEED_BOQ), device)?),
        })
    }

    /// The VLAQ module, if this is one.
    pub fn vlaq(&self) -> Option<&Vlaq> {
        match self {
            Self::Vlaq(v) => Some(v),
            _ => None,
        }
    }

    /// The GeM module, if this is one.
    pub fn gem(&self) -> Option<&Gem> {
        match self {
            Self::Gem(g) => Some(g),
            _ => None,
        }
    }

    /// The same aggregator with these VLAQ queries, `[S, D]` row-major (a VLAQ only).
    pub fn with_queries(self, queries: &[f32]) -> Result<Self> {
        match self {
            Self::Vlaq(v) => Ok(Self::Vlaq(v.with_queries(queries)?)),
            other => Err(ModelError::Unsupported(format!(
                "only VLAQ has queries to set, this head aggregates with {}",
                other.name()
            ))),
        }
    }

    /// The module's name in `head.aggregator` terms (`vlaq` for both VLAQ kinds).
    pub fn name(&self) -> &'static str {
        match self {
            Self::Vlaq(_) => "vlaq",
            Self::Gem(_) => "gem",
            Self::Boq(_) => "boq",
        }
    }

    /// tokens: [B, N, C], mask: [B, N] (1 real, 0 padding), shift: [B, S, D] (VLAQ
    /// only), log_prior: [B, N] (ln of each token's prior mass; VLAQ and GeM) -> [B, out]
    pub fn forward(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        shift: Option<Tensor<3>>,
        log_prior: Option<Tensor<2>>,
    ) -> Result<Tensor<2>> {
        match self {
            Self::Vlaq(v) => v.forward_with_prior(tokens, mask, shift, log_prior),
            // GeM: the prior masses weigh the mean of x^p (padding keeps weight 0).
            Self::Gem(g) => {
                let weights = match (mask, log_prior) {
                    (Some(m), Some(p)) => Some(m * p.exp()),
                    (None, Some(p)) => Some(p.exp()),
                    (m, None) => m,
                };
                Ok(g.forward(tokens, weights))
            }
            Self::Boq(b) => {
                if log_prior.is_some() {
                    return Err(ModelError::Input("a token prior needs the VLAQ or GeM aggregator".into()));
                }
                b.forward(tokens, mask)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legacy_paths_are_renamed_and_others_kept() {
        assert_eq!(current_param_path("head.vlaq.queries"), "head.aggregator.Vlaq.queries");
        assert_eq!(current_param_path("head.gem.proj.weight"), "head.aggregator.Gem.proj.weight");
        assert_eq!(current_param_path("head.boq.blocks.0.norm.gamma"), "head.aggregator.Boq.blocks.0.norm.gamma");
        // Only whole module names at the front: DeltaQ, the GeM-only heads and the
        // current names are not touched.
        for kept in ["head.deltaq.proj.weight", "head.gem_x.p", "head.image_only.p", "head.aggregator.Vlaq.queries"] {
            assert!(matches!(current_param_path(kept), Cow::Borrowed(p) if p == kept), "{kept}");
        }
    }
}
