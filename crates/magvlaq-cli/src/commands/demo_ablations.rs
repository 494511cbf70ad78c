//! The trained rows of `magvlaq demo`: the default table's ablations and the rest of the
//! paper's ablation table (`--full`).

use magvlaq_data::MapSelection;

/// The key of the default model's ablation (ODE-C VLAQ).
pub const DEFAULT_ABLATION: &str = "odec";

/// One trained configuration of the table.
pub struct Ablation {
    pub key: &'static str,
    pub label: &'static str,
    pub overrides: Vec<String>,
    pub maps: MapSelection,
    /// Also evaluate with the camera and with the LiDAR dropped.
    pub sensor_failures: bool,
}

/// The trained rows of the default demo. The road-map ablation trains with `magvlaq
/// train` (see the README); `--full` adds the camera-only model and the rest of the
/// paper's ablation table ([`full_ablations`]).
pub fn ablations() -> Vec<Ablation> {
    vec![
        ablation("gem", "pooling (GeM)", &["head.aggregator=\"gem\""], false),
        ablation("vlaq", "static VLAQ", &["head.aggregator=\"vlaq\""], false),
        ablation(DEFAULT_ABLATION, "ODE-C VLAQ (default)", &[], true),
    ]
}

/// DINOv2 blocks the `--full` adaptations train or adapt: the last two (the paper's
/// last-2 setting; LoRA and the adapters sit on the same two blocks so that the four
/// adaptations cost about the same, a choice of ours: the paper does not say which blocks).
const FULL_ADAPT_BLOCKS: &str = "[10, 11]";

/// The rest of the paper's ablation table: BoQ, and the adaptations of both DINOv2
/// branches (the default demo's encoders are frozen).
pub fn full_ablations() -> Vec<Ablation> {
    let both = |mode: &str| vec![format!("image.adapt={mode}"), format!("aerial.adapt={mode}")];
    let b = FULL_ADAPT_BLOCKS;
    let adapt = [
        ("last2", "ODE-C VLAQ, last 2 DINOv2 blocks trained (the paper's setting)", "{ LastK = 2 }".to_string()),
        (
            "lora",
            "ODE-C VLAQ, LoRA (r 8) on the last 2 blocks",
            format!("{{ Lora = {{ rank = 8, alpha = 16.0, blocks = {b} }} }}"),
        ),
        (
            "multiconv",
            "ODE-C VLAQ, MultiConv adapters after the last 2 blocks",
            format!("{{ Adapter = {{ kind = \"MultiConv\", bottleneck = 64, blocks = {b} }} }}"),
        ),
        (
            "mlp",
            "ODE-C VLAQ, MLP adapters after the last 2 blocks",
            format!("{{ Adapter = {{ kind = \"Mlp\", bottleneck = 64, blocks = {b} }} }}"),
        ),
    ];
    // BoQ's attention has no per-token prior: its row feeds the ground tokens unbalanced.
    let mut out = vec![
        // The camera alone: what the image branch learns without the LiDAR tokens in its
        // softmax (see the README's training section; in `--full` since the default demo
        // trains twice as many steps, to keep it near 20 minutes).
        ablation(
            "odec-camera",
            "ODE-C VLAQ, camera only (trained and tested without LiDAR)",
            &["train.sensors=\"camera\""],
            false,
        ),
        // BoQ reads the last scale on both sides (the reference's tokens): its encoder's
        // self-attention is quadratic in the tokens, and over every scale (~10,000 ground
        // tokens) one training step took ~40 s on 2 cores, hours per run (README, BoQ).
        ablation(
            "boq",
            "BoQ (last scale, ground tokens unbalanced)",
            &[
                "head.aggregator=\"boq\"",
                "head.modality_balance=false",
                "head.ground_all_scales=false",
                "head.aerial_all_scales=false",
            ],
            false,
        ),
    ];
    for (key, label, mode) in adapt {
        out.push(Ablation { overrides: both(&mode), ..ablation(key, label, &[], false) });
    }
    out
}

/// A trained row against the satellite database.
fn ablation(key: &'static str, label: &'static str, o: &[&str], sensor_failures: bool) -> Ablation {
    Ablation {
        key,
        label,
        overrides: o.iter().map(|s| s.to_string()).collect(),
        maps: MapSelection::Satellite,
        sensor_failures,
    }
}
