//! The shipped presets parse, validate and round-trip; overrides and errors.

use std::path::PathBuf;

use magvlaq_model::config::ModelConfig;
use magvlaq_model::encoders::dinov2::{Dinov2Preset, PosResize};
use magvlaq_model::encoders::utonia::{CurveOrder, PatchRule};
use magvlaq_model::head::{AggregatorKind, MagVlaqHead};
use magvlaq_model::preprocess::{Normalization, Preprocess};

fn preset(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(format!("{name}.toml"))
}

#[test]
fn paper_and_demo_presets_load() {
    let paper = ModelConfig::load(&preset("paper"), &[]).unwrap();
    assert_eq!(paper.image.preset, Dinov2Preset::Large);
    assert_eq!(paper.head.vlaq.n_queries, 64);
    assert_eq!(paper.head.fusion.step, 0.1);
    assert_eq!(paper.head.aggregator, AggregatorKind::OdecVlaq);
    assert_eq!(paper.lidar.patch_rule, PatchRule::PerCloud, "the official code's flash-attention patches");
    assert_eq!(paper.lidar.curve_order, CurveOrder::Shuffled { seed: 0 }, "the official code shuffles the orders");
    assert!(
        paper.lidar.train_stem && paper.lidar.drop_path == 0.1,
        "the official UtoniaFE: stem trainable, drop_path 0.1"
    );
    assert!(paper.head.gem_mlp, "the official auxiliary heads are GeM -> MLP");
    for branch in [&paper.image, &paper.aerial] {
        assert_eq!(branch.pos_resize, PosResize::TorchHub, "the official code's torch-hub DINOv2");
    }
    let head = MagVlaqHead::new(&paper.head, &burn::tensor::Device::flex()).unwrap();
    assert!(head.image_only.mlp.is_some() && head.lidar_only.mlp.is_some());
    // The official KITTI360-AG loader: mean 0.5 / std 0.22 on both branches, tiles
    // centre-cropped to 256 before the resize to 224.
    let kitti = Preprocess::square(224).with_normalization(Normalization::MagVlaqLoader);
    assert_eq!(paper.image.preprocess(), kitti);
    assert_eq!(paper.aerial.preprocess(), kitti.with_center_crop(256));
    let demo = ModelConfig::load(&preset("demo"), &[]).unwrap();
    assert_eq!(demo.aerial.preprocess(), Preprocess::square(112), "the demo keeps ImageNet, no crop");
    assert_eq!(demo.image.pos_resize, PosResize::Hf, "the demo keeps HF's grid resize");
    let demo = ModelConfig::load(&preset("demo"), &[]).unwrap();
    assert_eq!(demo.image.weights.as_deref(), Some("dinov2-small"));
    assert_eq!(demo.head.descriptor_dim, 256);
    assert!(!demo.lidar.train_stem && demo.lidar.drop_path == 0.0, "the demo keeps a frozen, cached Utonia");
    // The demo head builds.
    MagVlaqHead::new(&demo.head, &burn::tensor::Device::flex()).unwrap();
    // Resolved TOML round-trips.
    let again = ModelConfig::from_toml(&paper.to_toml().unwrap(), "resolved", &[]).unwrap();
    assert_eq!(again, paper);
}

#[test]
fn overrides_apply_and_unknown_keys_are_named() {
    let sets = vec!["head.aggregator=\"vlaq\"".to_string(), "head.vlaq.dropout=0.25".into(), "name=ablation".into()];
    let c = ModelConfig::load(&preset("paper"), &sets).unwrap();
    assert_eq!(c.head.aggregator, AggregatorKind::Vlaq);
    assert_eq!(c.head.vlaq.dropout, 0.25);
    assert_eq!(c.name, "ablation");
    let e = ModelConfig::load(&preset("paper"), &["head.vlaq.dropuot=0.1".into()]).unwrap_err().to_string();
    assert!(e.contains("dropuot") && e.contains("dropout"), "{e}");
    let e = ModelConfig::load(&preset("paper"), &["head.lidar_dims=[54, 216]".into()]).unwrap_err().to_string();
    assert!(e.contains("lidar_dims") || e.contains("scales"), "{e}");
    let e = ModelConfig::from_toml("name = 3", "inline", &[]).unwrap_err().to_string();
    assert!(e.contains("inline"), "{e}");
}

#[test]
fn the_lidar_voxel_defaults_to_the_reference_and_is_validated() {
    let c = ModelConfig::load(&preset("paper"), &[]).unwrap();
    assert_eq!(c.lidar.voxel_m, magvlaq_data::lidar::UTONIA_VOXEL_M, "a preset without the key: 5 cm");
    assert_eq!(c.lidar.input_config(Default::default()).voxel_m, 0.05);
    let c = ModelConfig::load(&preset("paper"), &["lidar.voxel_m=0.5".into()]).unwrap();
    assert_eq!(c.lidar.voxel_m, 0.5);
    assert_eq!(c.lidar.input_config(Default::default()).voxel_m, 0.5, "inputs follow the model");
    let e = ModelConfig::load(&preset("paper"), &["lidar.voxel_m=0.0".into()]).unwrap_err().to_string();
    assert!(e.contains("voxel_m"), "{e}");
    let c = ModelConfig::load(&preset("paper"), &["head.vlaq.query_init=\"kmeans\"".into()]).unwrap();
    assert_eq!(c.head.vlaq.query_init, magvlaq_model::aggregate::QueryInit::Kmeans);
    assert!(ModelConfig::load(&preset("paper"), &["head.vlaq.query_init=\"random\"".into()]).is_err());
}

#[test]
fn optional_branch_keys_can_be_set_on_a_preset_that_leaves_them_out() {
    let text = std::fs::read_to_string(preset("paper")).unwrap();
    let stripped: String = text
        .lines()
        .filter(|l| !l.starts_with("north_up") && !l.starts_with("registers"))
        .map(|l| format!("{l}\n"))
        .collect();
    let c = ModelConfig::from_toml(&stripped, "stripped", &[]).unwrap();
    assert!(!c.lidar.north_up && !c.image.registers, "absent: the defaults");
    let sets = vec!["lidar.north_up=true".to_string(), "aerial.registers=true".into()];
    let c = ModelConfig::from_toml(&stripped, "stripped", &sets).unwrap();
    assert!(c.lidar.north_up && c.aerial.registers && !c.image.registers);
}

/// `--set image.weights=...` on a preset without a `weights` line (tiny, random weights)
/// was refused ("no key weights here") although the README says any key can be set.
#[test]
fn weights_can_be_set_on_a_preset_without_them() {
    let tiny = preset("tiny");
    let c = ModelConfig::load(&tiny, &[]).unwrap();
    assert_eq!((c.image.weights.as_deref(), c.lidar.weights.as_deref()), (None, None));
    let sets = vec!["image.weights=\"dinov2-small\"".to_string(), "lidar.weights=\"my.safetensors\"".into()];
    let c = ModelConfig::load(&tiny, &sets).unwrap();
    assert_eq!(c.image.weights.as_deref(), Some("dinov2-small"));
    assert_eq!(c.lidar.weights.as_deref(), Some("my.safetensors"));
    assert_eq!(c.aerial.weights, None);
    // Other absent keys are still refused.
    let e = ModelConfig::load(&tiny, &["image.weight=\"x\"".into()]).unwrap_err();
    assert!(e.to_string().contains("weight"), "{e}");
}

#[test]
fn the_patch_rule_reaches_the_model_and_defaults_to_the_batch_minimum() {
    let tiny = ModelConfig::load(&preset("tiny"), &[]).unwrap();
    assert_eq!(tiny.lidar.patch_rule, PatchRule::BatchMin);
    let c = ModelConfig::load(&preset("tiny"), &["lidar.patch_rule=\"per_cloud\"".into()]).unwrap();
    let dev = burn::tensor::Device::flex();
    let model = magvlaq_model::magvlaq::MagVlaq::new(&c, None, &dev).unwrap();
    assert_eq!(model.lidar.model.config.patch_rule, PatchRule::PerCloud);
    let e = ModelConfig::load(&preset("tiny"), &["lidar.patch_rule=\"smallest\"".into()]).unwrap_err().to_string();
    assert!(e.contains("patch_rule") || e.contains("smallest"), "{e}");
}
