//! `magvlaq train`, `--resume`, `eval` and `demo --preset tiny` through the binary on the
//! tiny synthetic world: a run killed (SIGKILL) in the middle of an epoch resumes and ends
//! exactly where an uninterrupted run ends; evaluation writes its files; bad requests get
//! clear errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use magvlaq_localize::TrainedModel;
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::encoders::utonia::weights::utonia_state_dict;
use magvlaq_model::weights::state_dict::read_safetensors;
use magvlaq_synth::{generate, Preset, SynthConfig};

const EPOCHS: usize = 4;
/// Longest wait for the run to reach the second epoch.
const KILL_DEADLINE: Duration = Duration::from_secs(600);

fn magvlaq() -> Command {
    Command::new(env!("CARGO_BIN_EXE_magvlaq"))
}

fn tiny_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml")
}

fn train_cmd(world: &Path, run: &Path) -> Command {
    let mut c = magvlaq();
    c.args(["train", "--dataset", "kitti360-ag", "--config"])
        .arg(tiny_config())
        .arg("--root")
        .arg(world)
        .arg("--run")
        .arg(run);
    for s in [
        format!("train.epochs={EPOCHS}"),
        "train.batch=2".into(),
        "train.negs_per_query=3".into(),
        "train.neg_samples=12".into(),
        "train.lr.head=2e-3".into(),
        "train.early_stop=0".into(),
    ] {
        c.arg("--set").arg(s);
    }
    c
}

fn read_json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Step numbers of the metrics file, in order.
fn steps(run: &Path) -> Vec<u64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "step")
        .filter_map(|v| v["step"].as_u64())
        .collect()
}

fn has_epoch_step(run: &Path, epoch: u64) -> bool {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .any(|l| serde_json::from_str::<serde_json::Value>(l).is_ok_and(|v| v["kind"] == "step" && v["epoch"] == epoch))
}

fn ok(o: std::process::Output, what: &str) -> String {
    assert!(o.status.success(), "{what}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn killed_run_resumes_to_the_same_end_and_evaluates() {
    let dir = tempfile::tempdir().expect("tmp");
    let world = dir.path().join("world");
    generate(&SynthConfig::preset(Preset::Tiny, 5), &world, &|_| {}).expect("world");

    // Uninterrupted reference.
    let full = dir.path().join("full");
    ok(train_cmd(&world, &full).output().expect("run"), "full run");

    // Killed in epoch 1, then resumed.
    let killed = dir.path().join("killed");
    let mut child = train_cmd(&world, &killed).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("spawn");
    let t = Instant::now();
    while !has_epoch_step(&killed, 1) {
        assert!(t.elapsed() < KILL_DEADLINE, "the run never reached epoch 1");
        assert!(child.try_wait().expect("wait").is_none(), "the run ended before it could be killed");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("kill");
    child.wait().expect("reap");
    let state = read_json(&killed.join("state.json"));
    let done = state["epochs_done"].as_u64().expect("epochs_done");
    assert!((1..EPOCHS as u64).contains(&done), "killed after {done} epochs");
    assert!(!killed.join("results.json").exists(), "a killed run has no results");
    // A new run may not overwrite it.
    let o = train_cmd(&world, &killed).output().expect("run");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--resume"));
    let out = ok(magvlaq().args(["train", "--resume", "--run"]).arg(&killed).output().expect("resume"), "resume");
    assert!(out.contains("test (test, satellite)"), "{out}");

    // Same end: every step once, the same history and test recall.
    let s = steps(&killed);
    assert_eq!(s, steps(&full), "step lines");
    assert_eq!(s, (1..=s.len() as u64).collect::<Vec<_>>(), "each step exactly once, in order");
    assert_eq!(read_json(&killed.join("state.json"))["history"], read_json(&full.join("state.json"))["history"]);
    let (rk, rf) = (read_json(&killed.join("results.json")), read_json(&full.join("results.json")));
    assert_eq!(rk["recall_at"], rf["recall_at"]);
    for f in ["plots/losses.png", "plots/val_recall.png", "results.md", "config.toml", "best/model.safetensors"] {
        assert!(killed.join(f).is_file(), "{f}");
    }
    assert_eq!(rk["queries"].as_u64(), rk["evaluated"].as_u64());
    for k in ["1", "5", "10", "20"] {
        let v = rk["recall_at"][k].as_f64().expect("recall");
        assert!((0.0..=100.0).contains(&v), "R@{k} = {v}");
    }
    // Chance of the same database: with at most 20 tiles a random top 20 holds every
    // tile, so chance R@20 is the share of queries that have a positive at all.
    let chance = &rk["diagnostics"]["chance_recall_at"];
    let (n, without) = (rk["queries"].as_f64().expect("n"), rk["queries_without_positive"].as_f64().expect("w"));
    assert!(rk["database"].as_u64().is_some_and(|m| m <= 20), "{rk}");
    let c20 = chance["20"].as_f64().expect("chance R@20");
    assert!((c20 - 100.0 * (n - without) / n).abs() < 1e-9, "chance R@20 {c20}");
    let c1 = chance["1"].as_f64().expect("chance R@1");
    assert!(c1 > 0.0 && c1 <= chance["5"].as_f64().expect("chance R@5"), "{chance}");

    // The LiDAR encoder exported for another model's `lidar.weights`: the checkpoint's
    // Utonia tensors, under the released checkpoint's names.
    let exported = dir.path().join("utonia.safetensors");
    let out = ok(
        magvlaq()
            .args(["weights", "export-lidar", "--checkpoint"])
            .arg(&full)
            .arg("--out")
            .arg(&exported)
            .output()
            .expect("export"),
        "export-lidar",
    );
    assert!(out.contains("Utonia tensors"), "{out}");
    let trained = TrainedModel::load(&full, None, &Device::flex()).expect("load");
    let want = utonia_state_dict(&trained.model.lidar.model).expect("state dict");
    let got = read_safetensors(&exported).expect("read the export");
    assert_eq!(got.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>());
    for (k, t) in &want {
        assert_eq!(got[k].shape, t.shape, "{k}");
        assert_eq!(got[k].data, t.data, "{k}");
    }
    assert!(!dir.path().join("utonia.safetensors.partial").exists(), "written atomically");
    let o = magvlaq()
        .args(["weights", "export-lidar", "--checkpoint"])
        .arg(dir.path().join("nope"))
        .arg("--out")
        .arg(&exported)
        .output()
        .expect("export");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("nope"));

    // Evaluation with the camera dropped.
    let out = ok(
        magvlaq()
            .args(["eval", "--drop", "camera", "--strips", "3", "--heatmaps", "1", "--run"])
            .arg(&full)
            .output()
            .expect("eval"),
        "eval",
    );
    assert!(out.contains("camera fails"), "{out}");
    let e = full.join("eval").join("test-satellite-no-camera");
    for f in ["results.json", "results.md", "recall_at_k.png", "strips.png"] {
        assert!(e.join(f).is_file(), "{f}");
    }
    let r = read_json(&e.join("results.json"));
    assert_eq!(r["drop"], "camera");
    assert_eq!(r["split"], "test");
    assert!(std::fs::read_to_string(e.join("results.md")).expect("md").contains("| test, satellite, camera fails |"));

    // Another root: the same world under another name, so the numbers must equal the
    // run's own test evaluation; the output folder is named after the root.
    let alias = dir.path().join("world-alias");
    std::os::unix::fs::symlink(&world, &alias).expect("symlink");
    let out = ok(
        magvlaq()
            .args(["eval", "--strips", "0", "--heatmaps", "0", "--run"])
            .arg(&full)
            .arg("--root")
            .arg(&alias)
            .output()
            .expect("eval --root"),
        "eval --root",
    );
    assert!(out.contains("world-alias"), "{out}");
    let on_alias = read_json(&full.join("eval").join("test-satellite@world-alias").join("results.json"));
    assert_eq!(on_alias["recall_at"], rf["recall_at"]);
    let o = magvlaq()
        .args(["eval", "--run"])
        .arg(&full)
        .arg("--root")
        .arg(dir.path().join("nowhere"))
        .output()
        .expect("eval");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("nowhere"));

    // Clear errors.
    let o = magvlaq().args(["eval", "--run"]).arg(dir.path().join("nope")).output().expect("eval");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = magvlaq().args(["train", "--run"]).arg(dir.path().join("x")).output().expect("train");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--config"));
}

#[test]
fn tiny_demo_prints_the_table() {
    let dir = tempfile::tempdir().expect("tmp");
    let o = magvlaq().args(["demo", "--preset", "tiny", "--out"]).arg(dir.path()).output().expect("demo");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    let out = ok(o, "demo");
    // Not a terminal: plain lines, one start and one end per phase and per training, each
    // training's end with its time and result, and no log line twice.
    for line in [
        "world of seed 0: started",
        "world of seed 0: 2 sequences ->",
        "pretrained weights: none named (random weights) (",
        "training odec seed 0: started",
        "training odec seed 0: test R@1 ",
        "training gem seed 0: test R@1 ",
        "world of seed 7: started",
        "3 trainings, 2 at a time: done (",
    ] {
        assert!(err.contains(line), "line {line:?} missing from stderr:\n{err}");
    }
    assert!(!err.contains('\u{1b}'), "colour codes in a log that is not a terminal:\n{err}");
    let mut seen = std::collections::HashSet::new();
    for line in err.lines().filter(|l| l.contains("INFO")) {
        let message = line.rsplit_once(": ").map_or(line, |(_, m)| m);
        assert!(seen.insert(message.to_string()), "log line repeated: {line}\n{err}");
    }
    // The table ends with the time of each phase; demo.json has them too.
    assert!(out.contains("| phase | time |") && out.contains("| **total** |"), "{out}");
    for row in [
        "chance",
        "untrained",
        "pooling (GeM)",
        "static VLAQ",
        "hand-made LiDAR BEV",
        "ODE-C VLAQ (default)",
        "camera fails",
        "LiDAR fails",
        "CSLS hubness correction",
        "unseen world (seed 7): chance",
        "unseen world (seed 7, ",
        "distinct top-1",
    ] {
        assert!(out.contains(row), "row {row:?} missing:\n{out}");
    }
    let j = read_json(&dir.path().join("demo.json"));
    let rows = j["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 11);
    assert!(!out.contains("camera only"), "the camera-only model is a --full row:\n{out}");
    // Every trained row and the untrained one count their distinct top-1 tiles (one per seed).
    for r in rows
        .iter()
        .filter(|r| !r["setting"].as_str().is_some_and(|s| s.contains("chance") || s.starts_with("hand-made")))
    {
        let d = r["distinct_top1"].as_array().expect("distinct_top1");
        assert_eq!(d.len(), 1, "{r}");
        assert!(d[0].as_u64().is_some_and(|x| x >= 1), "{r}");
    }
    for r in rows {
        for kv in r["recall_at"].as_array().expect("recall") {
            let values = kv[1].as_array().expect("values");
            assert!(!values.is_empty());
            assert!(values.iter().all(|v| v.as_f64().is_some_and(|x| (0.0..=100.0).contains(&x))), "{r}");
        }
    }
    assert!(dir.path().join("demo.md").is_file());
    assert!(dir.path().join("runs/odec-seed0/eval/test-satellite/strips.png").is_file());
    assert!(dir.path().join("runs/odec-seed0/eval/test-satellite@unseen-seed7/results.json").is_file());
    assert!(dir.path().join("runs/odec-seed0/eval/test-satellite-csls10/results.json").is_file());
    assert!(dir.path().join("world-tiny-seed7/synth.json").is_file());
    let phases = j["phases"].as_array().expect("phases");
    assert!(phases.len() >= 5, "{phases:?}");
    assert!(phases.iter().all(|p| p[1].as_f64().is_some_and(|s| s >= 0.0)), "{phases:?}");

    // --quiet --json: stdout is demo.json, stderr is silent (the world is reused).
    let o = magvlaq()
        .args(["demo", "--preset", "tiny", "--quiet", "--json", "--out"])
        .arg(dir.path())
        .output()
        .expect("demo");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    let out = ok(o, "demo --quiet --json");
    let parsed: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(parsed["rows"].as_array().map(Vec::len), Some(11));
    assert!(err.trim().is_empty(), "--quiet wrote to stderr:\n{err}");
    // The finished runs were reused, and the rows computed again (chance, the untrained
    // model, the unseen world) came out the same: every random weight follows the seed.
    let recall = |j: &serde_json::Value| -> Vec<serde_json::Value> {
        j["rows"].as_array().expect("rows").iter().map(|r| r["recall_at"].clone()).collect()
    };
    assert_eq!(recall(&parsed), recall(&j), "a rerun of the demo changed its numbers");
    for key in ["gem", "vlaq", "odec"] {
        assert!(dir.path().join(format!("runs/{key}-seed0/demo-run.json")).is_file(), "{key}: no record");
    }

    // A run whose record no longer matches is trained again, saying why; the others are
    // reused; retraining with the same seed gives the same numbers in a new process.
    let record = dir.path().join("runs/gem-seed0/demo-run.json");
    let mut r = read_json(&record);
    r["config"] = serde_json::Value::String("edited".into());
    std::fs::write(&record, serde_json::to_vec(&r).expect("json")).expect("write");
    let o = magvlaq().args(["demo", "--preset", "tiny", "--out"]).arg(dir.path()).output().expect("demo");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    let _ = ok(o, "demo, resumed");
    assert!(err.contains("gem-seed0: not reused (its config differs); training again"), "{err}");
    assert!(err.contains("training odec seed 0: reused"), "{err}");
    assert_eq!(recall(&read_json(&dir.path().join("demo.json"))), recall(&j), "retraining changed the numbers");

    // A world folder of another seed is refused, not silently reused.
    std::fs::remove_dir_all(dir.path().join("world-tiny")).expect("rm");
    std::fs::rename(dir.path().join("world-tiny-seed7"), dir.path().join("world-tiny")).expect("mv");
    let o = magvlaq().args(["demo", "--preset", "tiny", "--out"]).arg(dir.path()).output().expect("demo");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("world-tiny") && err.contains("remove the folder"), "{err}");
}

#[test]
fn tiny_full_demo_adds_the_paper_ablations() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = ok(
        magvlaq()
            .args(["demo", "--preset", "tiny", "--full", "--seeds", "1", "--out"])
            .arg(dir.path())
            .output()
            .expect("demo"),
        "demo --full",
    );
    for row in [
        "camera only",
        "| BoQ (last scale, ground tokens unbalanced) |",
        "last 2 DINOv2 blocks",
        "LoRA (r 8)",
        "MultiConv adapters",
        "MLP adapters",
    ] {
        assert!(out.contains(row), "row {row:?} missing:\n{out}");
    }
    let first = read_json(&dir.path().join("demo.json"));
    assert_eq!(first["rows"].as_array().expect("rows").len(), 17);
}

/// `--records` (made for the `--full` table; the default rows show it at a third of the
/// cost): the table of one sitting is gathered again in another (a fresh output folder, as
/// on another machine): every run but the default model's comes from its record, the
/// default model trains again and must agree with its record, and the table is the same;
/// a record that disagrees stops the demo, naming the run.
#[test]
fn tiny_demo_gathers_its_table_from_records() {
    let dir = tempfile::tempdir().expect("tmp");
    let records = dir.path().join("records");
    let sitting = |out: &str| {
        magvlaq()
            .args(["demo", "--preset", "tiny", "--records"])
            .arg(&records)
            .arg("--out")
            .arg(dir.path().join(out))
            .output()
            .expect("demo")
    };
    let _ = ok(sitting("one"), "demo --records (first sitting)");
    for key in ["gem", "vlaq", "odec"] {
        assert!(records.join(format!("{key}-seed0.json")).is_file(), "{key}: no record");
    }
    let o = sitting("two");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    let table = ok(o, "demo --records (second sitting)");
    assert!(err.contains("training vlaq seed 0: from the record of vlaq-seed0"), "{err}");
    assert!(!err.contains("training odec seed 0: from the record"), "the default model trains: {err}");
    assert!(table.contains("2 of the runs are records in"), "{table}");
    let recall = |j: &serde_json::Value| -> Vec<serde_json::Value> {
        j["rows"].as_array().expect("rows").iter().map(|r| r["recall_at"].clone()).collect()
    };
    let (one, two) = (read_json(&dir.path().join("one/demo.json")), read_json(&dir.path().join("two/demo.json")));
    assert_eq!(recall(&two), recall(&one), "the gathered table differs");
    assert!(!dir.path().join("two/runs/vlaq-seed0").exists(), "a recorded run is not trained");

    // A record of the default model that this build does not reproduce: the demo stops.
    let path = records.join("odec-seed0.json");
    let mut r = read_json(&path);
    let r1 = r["test"]["report"]["recall_at"]["1"].as_f64().expect("R@1");
    r["test"]["report"]["recall_at"]["1"] = serde_json::json!(r1 + 1.0);
    std::fs::write(&path, serde_json::to_vec(&r).expect("json")).expect("write");
    let o = sitting("three");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "a disagreeing record must stop the demo");
    assert!(err.contains("odec-seed0 (test) trained here disagrees with its record"), "{err}");
    assert!(!dir.path().join("three/demo.json").exists(), "no table from disagreeing records");
}
