//! The paper preset's run settings against what the official entry point resolves
//! (tools/make_official_layer_fixtures.py: lit/cli.py's merge of configs/base.yaml,
//! configs/kitti360.yaml and configs/exp/kitti360_baseline_vlaq_odecq.yaml, parsed by
//! tools/options.py), the official KITTI360-AG sequence lists, and the learning rate
//! lit/module.py's `build_param_groups` gives each official module, compared with the rate
//! magvlaq's optimiser gives the parameters of the corresponding module.

use std::path::Path;

use burn::tensor::Device;
use magvlaq_data::kitti360::REFERENCE_SEQUENCES;
use magvlaq_data::split::{DEFAULT_TRAIN_DOWNSAMPLE, DEFAULT_TRAIN_RATIO};
use magvlaq_train::optim::{param_paths, GroupedAdam};
use magvlaq_train::{build_model, param_groups, RunConfig};
use serde_json::Value;

const PAPER: &str = include_str!("../configs/paper.toml");
const TINY: &str = include_str!("../configs/tiny.toml");

fn fixture() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/official_settings.json");
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn the_paper_preset_runs_with_the_official_settings() {
    let f = fixture();
    let a = &f["args"];
    let num = |k: &str| a[k].as_f64().unwrap_or_else(|| panic!("official {k}"));
    let t = RunConfig::from_toml(PAPER, "paper.toml", &[]).unwrap().train;
    assert_eq!(t.queries_per_epoch as f64, num("queries_per_epoch"));
    assert_eq!(t.cache_refresh as f64, num("cache_refresh_rate"));
    assert_eq!(t.batch as f64, num("train_batch_size"), "per GPU; the four GPUs are train.accumulate");
    assert_eq!(t.neg_samples as f64, num("neg_samples_num"));
    assert_eq!(t.negs_per_query as f64, num("negs_num_per_query"));
    // f32 settings: equal to the official values in f32.
    assert_eq!(t.margin, num("margin") as f32);
    assert_eq!(t.weights.aux, num("otherloss_weight") as f32);
    assert_eq!(t.positive_radius, num("train_positives_dist_threshold"));
    assert_eq!(t.negative_radius, num("val_positive_dist_threshold"));
    let recall: Vec<f64> = a["recall_values"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(t.recall_at.iter().map(|&k| k as f64).collect::<Vec<_>>(), recall);
    assert_eq!(DEFAULT_TRAIN_RATIO, num("train_ratio"));
    assert_eq!(DEFAULT_TRAIN_DOWNSAMPLE as f64, num("traindownsample"));
    // The one documented difference: the paper's 40 epochs, not the config's 100.
    assert_eq!((t.epochs, num("epochs_num")), (40, 100.0));

    for list in ["trainselectlocationlist", "testselectlocationlist"] {
        let official: Vec<&str> =
            f["sequences"][list].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
        let ours: Vec<String> = REFERENCE_SEQUENCES.iter().map(|s| format!("2013_05_28_drive_{s}_sync")).collect();
        assert_eq!(ours, official, "{list}");
    }
}

/// Each official module (build_param_groups' attribute names) and the magvlaq modules
/// that do its job (a name ending in `.` is a module prefix, any other one parameter).
const MODULES: [(&str, &[&str]); 14] = [
    ("image_fe", &["image."]),
    ("db.dbimage_fes", &["aerial."]),
    ("vox_fe.ptv3", &["lidar."]),
    ("vox_fe.projs", &["head.lidar_plane_proj."]),
    ("chart_vox_l", &["head.lidar_proj."]),
    ("chart_img", &["head.image_proj."]),
    ("db.chart_a", &["head.aerial_proj."]),
    ("image_pool", &["head.image_only.p"]),
    ("image_proj", &["head.image_only.proj.", "head.image_only.mlp."]),
    ("vox_pool", &["head.lidar_only.p"]),
    ("vox_proj", &["head.lidar_only.proj.", "head.lidar_only.mlp."]),
    ("fuseblocktoshallow", &["head.fusion."]),
    ("delta_q", &["head.deltaq."]),
    ("vlaq", &["head.aggregator.Vlaq."]),
];

#[test]
fn every_module_trains_at_the_official_rate() {
    let f = fixture();
    let official = f["module_lr"].as_object().unwrap();
    assert_eq!(official.len(), MODULES.len(), "every module the official groups name is mapped: {official:?}");
    // The paper preset's rates on a tiny model of the paper's structure (ODE-C VLAQ, the
    // two-layer LiDAR projection, GeM -> MLP heads, trainable encoder blocks).
    let paper = RunConfig::from_toml(PAPER, "paper.toml", &[]).unwrap();
    let sets: Vec<String> = [
        "head.aggregator=\"odec-vlaq\"",
        "head.lidar_planes=[5, 6, 7]",
        "head.gem_mlp=true",
        "image.adapt={ LastK = 2 }",
        "aerial.adapt={ LastK = 2 }",
        "lidar.adapt={ last_stages = 1 }",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut cfg = RunConfig::from_toml(TINY, "tiny.toml", &sets).unwrap();
    cfg.train.lr = paper.train.lr.clone();
    let model = build_model(&cfg, None, None, &Device::flex()).unwrap();
    let adam = GroupedAdam::new(param_groups(&cfg), Default::default()).unwrap();
    let paths = param_paths(&model);
    for (theirs, ours) in MODULES {
        let want = official[theirs].as_f64().unwrap_or_else(|| panic!("official rate of {theirs}"));
        let of = |path: &str, name: &str| if name.ends_with('.') { path.starts_with(name) } else { path == name };
        for name in ours {
            let n = paths.iter().filter(|p| of(&p.path, name)).count();
            assert!(n > 0, "{name}: no parameter (for the official {theirs})");
        }
        let mine: Vec<&str> = paths.iter().map(|p| p.path.as_str()).filter(|p| ours.iter().any(|o| of(p, o))).collect();
        for path in mine {
            let lr = adam.group_of(path).map(|g| g.lr).unwrap_or(f64::NAN);
            assert_eq!(lr, want, "{path} (the official {theirs})");
        }
    }
}
