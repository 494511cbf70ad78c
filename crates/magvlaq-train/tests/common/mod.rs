//! Setup shared by the integration tests that sample a tiny synthetic world.

use magvlaq_data::{DatasetKind, MapSelection, Split, SplitView};
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::DataSpec;

/// A tiny world of `seed` (kept alive by the returned directory) and its training split
/// against satellite tiles.
#[allow(dead_code)] // not every test crate that includes this module samples a view
pub fn tiny_train_view(seed: u64) -> (tempfile::TempDir, SplitView) {
    let world = tempfile::tempdir().expect("tmp");
    generate(&SynthConfig::preset(Preset::Tiny, seed), world.path(), &|_| {}).expect("world");
    let spec = DataSpec::new(DatasetKind::Kitti360Ag, world.path(), MapSelection::Satellite);
    let view = spec.open(Split::Train).expect("train split");
    (world, view)
}

/// The loss of every optimiser step a run logged in its metrics file, in order.
#[allow(dead_code)] // not every test crate that includes this module reads losses
pub fn step_losses(run: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(run.join(magvlaq_train::run::METRICS_FILE))
        .expect("metrics")
        .lines()
        .filter(|l| l.contains("\"kind\":\"step\""))
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json")["loss"].as_f64().expect("loss"))
        .collect()
}
