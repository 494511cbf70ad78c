//! Setup shared by the integration tests that sample a tiny synthetic world.

use magvlaq_data::{DatasetKind, MapSelection, Split, SplitView};
use magvlaq_synth::{generate, Preset, SynthConfig};
use magvlaq_train::DataSpec;

/// A tiny world of `seed` (kept alive by the returned directory) and its training split
/// against satellite tiles.
pub fn tiny_train_view(seed: u64) -> (tempfile::TempDir, SplitView) {
    let world = tempfile::tempdir().expect("tmp");
    generate(&SynthConfig::preset(Preset::Tiny, seed), world.path(), &|_| {}).expect("world");
    let spec = DataSpec::new(DatasetKind::Kitti360Ag, world.path(), MapSelection::Satellite);
    let view = spec.open(Split::Train).expect("train split");
    (world, view)
}
