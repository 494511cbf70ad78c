//! The presets shipped with magvlaq, embedded (the files live in this crate's `configs/`,
//! which the workspace's `configs/` links to): a binary that needs one (the demo) runs on
//! a fresh machine from any folder.

/// configs/demo.toml: the demo's model and training.
pub const DEMO_TOML: &str = include_str!("../configs/demo.toml");
/// configs/tiny.toml: a tiny random-weight model for tests and smoke runs.
pub const TINY_TOML: &str = include_str!("../configs/tiny.toml");
/// configs/paper.toml: the paper's model and schedule.
pub const PAPER_TOML: &str = include_str!("../configs/paper.toml");
/// configs/utonia-pretrain.toml: how the shipped tiny Utonia was pre-trained.
pub const UTONIA_PRETRAIN_TOML: &str = include_str!("../configs/utonia-pretrain.toml");

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RunConfig;

    #[test]
    fn every_preset_parses() {
        for (text, origin) in [
            (DEMO_TOML, "configs/demo.toml"),
            (TINY_TOML, "configs/tiny.toml"),
            (PAPER_TOML, "configs/paper.toml"),
            (UTONIA_PRETRAIN_TOML, "configs/utonia-pretrain.toml"),
        ] {
            RunConfig::from_toml(text, origin, &[]).unwrap_or_else(|e| panic!("{origin}: {e}"));
        }
    }
}
