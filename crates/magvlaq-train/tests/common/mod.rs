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

/// Every tensor of a safetensors file by name, as a short fingerprint of its bytes (the
/// file's tensor order is not fixed, and an assertion on megabytes would print them).
#[allow(dead_code)] // not every test crate that includes this module reads checkpoints
pub fn digest(p: &std::path::Path) -> Vec<(String, String)> {
    let b = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let st = safetensors::SafeTensors::deserialize(&b).expect("safetensors");
    let mut out: Vec<(String, String)> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for x in view.data() {
                h = (h ^ u64::from(*x)).wrapping_mul(0x0100_0000_01b3);
            }
            (name, format!("{:?} {:016x}", view.shape(), h))
        })
        .collect();
    out.sort();
    out
}

/// The step lines of a run's metrics file without their wall-clock field.
#[allow(dead_code)] // not every test crate that includes this module reads metrics
pub fn step_lines(run: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(run.join(magvlaq_train::run::METRICS_FILE))
        .expect("metrics")
        .lines()
        .filter(|l| l.contains("\"kind\":\"step\""))
        // samples/s and cores busy are wall-clock; everything else must match.
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).expect("json");
            let v_obj = v.as_object_mut().expect("object");
            v_obj.remove("samples_per_s");
            v_obj.remove("cores_busy");
            v.to_string()
        })
        .collect()
}
