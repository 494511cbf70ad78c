//! The synthetic world, end to end through the binary: `magvlaq synth` writes a tree that
//! `magvlaq inspect` reads unchanged, with the counts synth reports.

use std::process::Command;

fn magvlaq() -> Command {
    Command::new(env!("CARGO_BIN_EXE_magvlaq"))
}

#[test]
fn synth_tiny_is_read_by_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("world");
    let preview = dir.path().join("preview.png");
    let out = magvlaq()
        .args(["synth", "--preset", "tiny", "--seed", "3", "--out"])
        .arg(&root)
        .arg("--preview")
        .arg(&preview)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(image::open(&preview).is_ok());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("synth.json")).unwrap()).unwrap();

    let out = magvlaq()
        .args(["inspect", "--dataset", "kitti360-ag", "--maps", "both", "--deep", "--json", "--root"])
        .arg(&root)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["calibration"], true);
    // Each sequence's split sizes follow from its frame and tile totals in synth.json.
    let split_cfg = magvlaq_data::SplitConfig::default();
    let splits = report["splits"].as_array().unwrap();
    for seq in summary["sequences"].as_array().unwrap() {
        let name = seq["name"].as_str().unwrap();
        let (frames, tiles) = (seq["frames"].as_u64().unwrap() as usize, seq["tiles"].as_u64().unwrap() as usize);
        for s in splits {
            let split: magvlaq_data::Split = s["split"].as_str().unwrap().parse().unwrap();
            let got = &s["sequences"][name];
            assert_eq!(got["queries"], split_cfg.indices(frames, split).len(), "{name} {split}");
            assert_eq!(got["tiles"], split_cfg.indices(tiles, split).len(), "{name} {split}");
        }
    }
    // The generator promises a tile within 10 m of every query, so none is uncovered.
    for s in splits {
        assert_eq!(s["queries_without_tile"], 0, "{}", s["split"]);
    }
}
