//! The optimiser's parameter groups select the modules the official code gives their own
//! learning rates (DeltaQ, the head's LiDAR side), by the model's real parameter paths.

use burn::tensor::Device;
use magvlaq_train::optim::{param_paths, GroupedAdam};
use magvlaq_train::{build_model, param_groups, RunConfig};

const TINY: &str = include_str!("../configs/tiny.toml");

fn config(sets: &[&str]) -> RunConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    RunConfig::from_toml(TINY, "tiny.toml", &sets).expect("tiny config")
}

#[test]
fn deltaq_and_the_lidar_side_of_the_head_get_their_own_rates() {
    // With the official two-layer LiDAR projection (`head.lidar_planes`): its first
    // layer belongs to the LiDAR side too.
    let cfg = config(&[
        "head.aggregator=\"odec-vlaq\"",
        "train.lr.deltaq=1e-4",
        "train.lr.lidar_head=2e-4",
        "head.lidar_planes=[5, 6, 7]",
    ]);
    let model = build_model(&cfg, None, None, &Device::flex()).expect("model");
    let adam = GroupedAdam::new(param_groups(&cfg), Default::default()).expect("groups");
    let names: Vec<String> = adam.groups().iter().map(|g| g.name.clone()).collect();
    assert_eq!(names, ["image", "aerial", "lidar", "deltaq", "lidar_head", "head"]);
    let mut seen = std::collections::BTreeMap::<String, usize>::new();
    for p in param_paths(&model) {
        let group = adam.group_of(&p.path).map(|g| g.name.clone()).unwrap_or_default();
        let expected = if p.path.starts_with("head.deltaq.") {
            "deltaq"
        } else if ["head.lidar_plane_proj.", "head.lidar_proj.", "head.lidar_norm.", "head.lidar_only."]
            .iter()
            .any(|q| p.path.starts_with(q))
        {
            "lidar_head"
        } else if p.path.starts_with("aerial_by_type.") {
            "aerial"
        } else if let Some(enc) = ["image", "aerial", "lidar"].iter().find(|e| p.path.starts_with(&format!("{e}."))) {
            enc
        } else {
            "head"
        };
        assert_eq!(group, expected, "{}", p.path);
        *seen.entry(group).or_default() += 1;
    }
    // Each new group holds real parameters (DeltaQ's alpha among them).
    assert!(seen.get("deltaq").copied().unwrap_or(0) >= 2, "{seen:?}");
    assert!(seen.get("lidar_head").copied().unwrap_or(0) >= 3, "{seen:?}");
    let planes = param_paths(&model).iter().filter(|p| p.path.starts_with("head.lidar_plane_proj.")).count();
    assert_eq!(planes, 2 * cfg.model.head.scales(), "a weight and a bias per stage's plane projection");
    assert!(param_paths(&model).iter().any(|p| p.path == "head.deltaq.alpha"), "DeltaQ's alpha is in its group");
    let lrs: std::collections::BTreeMap<_, _> = adam.lrs().into_iter().collect();
    assert_eq!((lrs["deltaq"], lrs["lidar_head"], lrs["head"]), (1e-4, 2e-4, cfg.train.lr.head));
}

#[test]
fn each_map_types_aerial_encoder_trains_at_the_aerial_rate() {
    let cfg = config(&["head.map_types=2", "aerial.encoder_per_map_type=true", "train.lr.aerial=3e-6"]);
    let model = build_model(&cfg, None, None, &Device::flex()).expect("model");
    let adam = GroupedAdam::new(param_groups(&cfg), Default::default()).expect("groups");
    let second: Vec<_> = param_paths(&model).into_iter().filter(|p| p.path.starts_with("aerial_by_type.0.")).collect();
    let first = param_paths(&model).iter().filter(|p| p.path.starts_with("aerial.")).count();
    assert_eq!(second.len(), first, "the road map's encoder mirrors the satellite's");
    for p in &second {
        let g = adam.group_of(&p.path).expect("a group");
        assert_eq!((g.name.as_str(), g.lr), ("aerial", 3e-6), "{}", p.path);
    }
}

#[test]
fn without_their_rates_deltaq_and_the_lidar_side_train_with_the_head() {
    let cfg = config(&[]);
    let names: Vec<String> = param_groups(&cfg).into_iter().map(|g| g.name).collect();
    assert_eq!(names, ["image", "aerial", "lidar", "head"], "the groups of runs made before the option");
    let bad = RunConfig::from_toml(TINY, "tiny.toml", &["train.lr.lidar_head=-1".into()]);
    let e = format!("{:?}", bad.err());
    assert!(e.contains("train.lr.lidar_head"), "{e}");
}
