//! `magvlaq index build|stats`, `localize` and `serve` through the binary on the tiny
//! synthetic world, with a random-weight tiny model saved as a checkpoint: the localised
//! hits equal a brute-force search over the descriptors `magvlaq embed` writes; folders
//! append; another model, a damaged index and bad queries are refused; the HTTP service
//! answers like the command line.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use magvlaq_data::{DatasetConfig, DatasetKind, Split, SplitView};
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::checkpoint;
use magvlaq_model::config::ModelConfig;
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_retrieval::npy::read_npy;
use magvlaq_retrieval::{brute_force_knn, Descriptors, Metric};
use magvlaq_synth::{generate, Preset, SynthConfig};

fn magvlaq() -> Command {
    Command::new(env!("CARGO_BIN_EXE_magvlaq"))
}

fn tiny_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml")
}

fn ok(o: std::process::Output, what: &str) -> String {
    assert!(o.status.success(), "{what}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn fails(o: std::process::Output, what: &str) -> String {
    assert!(!o.status.success(), "{what} should fail: {}", String::from_utf8_lossy(&o.stdout));
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A random tiny model saved as `dir/model.safetensors` (+ model.json), seeded.
fn save_model(dir: &Path, seed: u64) -> PathBuf {
    save_model_with(dir, seed, &[])
}

/// [`save_model`] with config overrides.
fn save_model_with(dir: &Path, seed: u64, overrides: &[String]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let mut o = overrides.to_vec();
    o.push(format!("head.seed={seed}"));
    let cfg = ModelConfig::load(&tiny_config(), &o).unwrap();
    let device = Device::flex();
    let model = MagVlaq::new(&cfg, None, &device).unwrap();
    let path = dir.join("model.safetensors");
    checkpoint::save(&model, &cfg, &path).unwrap();
    path
}

fn localize_json(index: &Path, ck: &Path, args: &[&str]) -> serde_json::Value {
    let mut c = magvlaq();
    c.args(["localize", "--json", "--index"]).arg(index).arg("--checkpoint").arg(ck).args(args);
    serde_json::from_str(&ok(c.output().unwrap(), "localize")).unwrap()
}

struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn index_localize_and_serve_on_the_tiny_world() {
    let dir = tempfile::tempdir().expect("tmp");
    let world = dir.path().join("world");
    generate(&SynthConfig::preset(Preset::Tiny, 5), &world, &|_| {}).expect("world");
    let ck = save_model(&dir.path().join("model-a"), 1);
    let view = SplitView::open(DatasetKind::Kitti360Ag, &world, Split::Test, &DatasetConfig::default()).unwrap();

    // Build from the dataset's test split; stats.
    let index = dir.path().join("index");
    let out = magvlaq()
        .args(["index", "build", "--dataset", "kitti360-ag", "--split", "test", "--checkpoint"])
        .arg(&ck)
        .arg("--root")
        .arg(&world)
        .arg("--out")
        .arg(&index)
        .output()
        .unwrap();
    ok(out, "index build");
    let stats: serde_json::Value = serde_json::from_str(&ok(
        magvlaq().args(["index", "stats", "--json", "--index"]).arg(&index).output().unwrap(),
        "index stats",
    ))
    .unwrap();
    assert_eq!(stats["rows"].as_u64().unwrap() as usize, view.tiles.len());
    assert_eq!(stats["dim"], 64);
    assert!(stats["approx"].is_null());
    // Building over it again is refused, naming --append.
    let mut again = magvlaq();
    again.args(["index", "build", "--dataset", "kitti360-ag", "--checkpoint"]).arg(&ck);
    again.arg("--root").arg(&world).arg("--out").arg(&index);
    assert!(fails(again.output().unwrap(), "second build").contains("--append"));

    // The same descriptors through `embed`, searched by brute force.
    let ground = dir.path().join("ground.npy");
    let aerial = dir.path().join("aerial.npy");
    for (side, path) in [("ground", &ground), ("aerial", &aerial)] {
        let mut c = magvlaq();
        c.args(["embed", "--dataset", "kitti360-ag", "--split", "test", "--side", side, "--config"])
            .arg(tiny_config())
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--root")
            .arg(&world)
            .arg("--out")
            .arg(path);
        ok(c.output().unwrap(), "embed");
    }
    let (g, _, dim) = read_npy(&ground).unwrap();
    let (a, _, _) = read_npy(&aerial).unwrap();
    let k = 5.min(view.tiles.len());
    let brute =
        brute_force_knn(Descriptors::new(&a, dim).unwrap(), Descriptors::new(&g[..dim], dim).unwrap(), k, Metric::L2)
            .unwrap();

    // Localise query 0 with camera, LiDAR and calibration, as `embed` does.
    let q = &view.queries[0];
    let image = q.images[0].to_string_lossy().into_owned();
    let points = q.lidar.to_string_lossy().into_owned();
    let calib = world.join("calibration").to_string_lossy().into_owned();
    let k_arg = k.to_string();
    let query_args =
        ["--image", &image, "--points", &points, "--points-format", "xyz", "--calib", &calib, "-k", &k_arg];
    let answer = localize_json(&index, &ck, &query_args);
    let rows: Vec<usize> =
        answer["hits"].as_array().unwrap().iter().map(|h| h["row"].as_u64().unwrap() as usize).collect();
    assert_eq!(rows, brute.indices[0], "{answer}");
    for (h, d) in answer["hits"].as_array().unwrap().iter().zip(&brute.distances[0]) {
        assert!((h["distance"].as_f64().unwrap() - *d as f64).abs() < 1e-4, "{h} vs {d}");
    }
    let top = &view.tiles[rows[0]];
    assert_eq!(answer["hits"][0]["id"], format!("{}/{}", top.sequence, top.name));
    assert_eq!(answer["hits"][0]["east"].as_f64().unwrap(), top.utm[0]);
    let est = &answer["estimate"];
    assert!((est["east"].as_f64().unwrap() - top.utm[0]).abs() <= 50.0, "{est}");
    assert_eq!((answer["camera"].as_bool(), answer["lidar"].as_bool()), (Some(true), Some(true)));
    assert_eq!(answer["search"], "exact");
    // Camera only.
    let cam = localize_json(&index, &ck, &["--image", &image, "-k", "3"]);
    assert_eq!((cam["hits"].as_array().unwrap().len(), cam["lidar"].as_bool()), (3, Some(false)));

    // The whole split: query 0 answers as above; errors are distances to the truth.
    let report_path = dir.path().join("split.json");
    let mut c = magvlaq();
    c.args(["localize", "--dataset", "kitti360-ag", "--split", "test", "-k", &k_arg, "--index"]).arg(&index);
    c.arg("--checkpoint").arg(&ck).arg("--root").arg(&world).arg("--out").arg(&report_path);
    let table = ok(c.output().unwrap(), "localize split");
    assert!(table.contains("median error"), "{table}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    assert_eq!(report["queries"].as_u64().unwrap() as usize, view.queries.len());
    let first = &report["outcomes"][0];
    assert_eq!(first["answer"]["hits"], answer["hits"]);
    let top1_err = (top.utm[0] - q.utm[0]).hypot(top.utm[1] - q.utm[1]);
    assert!((first["top1_error_m"].as_f64().unwrap() - top1_err).abs() < 1e-6);

    // Another model is refused before it is loaded; so is a bad query.
    let other = save_model(&dir.path().join("model-b"), 2);
    let mut c = magvlaq();
    c.args(["localize", "--image", &image, "--index"]).arg(&index).arg("--checkpoint").arg(&other);
    assert!(fails(c.output().unwrap(), "other model").contains("was built with model"));
    let garbage = dir.path().join("garbage.png");
    std::fs::write(&garbage, b"not an image").unwrap();
    let mut c = magvlaq();
    c.args(["localize", "--index"]).arg(&index).arg("--checkpoint").arg(&ck).arg("--image").arg(&garbage);
    let e = fails(c.output().unwrap(), "garbage image");
    assert!(e.contains("garbage.png") && e.contains("not a readable"), "{e}");
    // A scan whose length is not a whole number of records.
    let ragged = dir.path().join("ragged.bin");
    std::fs::write(&ragged, [0u8; 13]).unwrap();
    let mut c = magvlaq();
    c.args(["localize", "--points-format", "xyz", "--index"]).arg(&index).arg("--checkpoint").arg(&ck);
    c.arg("--points").arg(&ragged);
    let e = fails(c.output().unwrap(), "ragged scan");
    assert!(e.contains("ragged.bin"), "{e}");

    // Tiles from folders: build from one half, append the other, duplicates refused.
    let half = view.tiles.len() / 2;
    let (a_dir, b_dir) = (dir.path().join("tiles-a/satellite"), dir.path().join("tiles-b/satellite"));
    for (i, t) in view.tiles.iter().enumerate() {
        let d = if i < half { &a_dir } else { &b_dir };
        std::fs::create_dir_all(d).unwrap();
        std::fs::copy(&t.images[0].1, d.join(format!("{}.png", t.name))).unwrap();
    }
    let folder_index = dir.path().join("folder-index");
    let build_from = |tiles: &Path, append: bool| {
        let mut c = magvlaq();
        c.args(["index", "build", "--f16", "--checkpoint"]).arg(&ck).arg("--tiles").arg(tiles);
        c.arg("--out").arg(&folder_index);
        if append {
            c.arg("--append");
        }
        c.output().unwrap()
    };
    ok(build_from(&dir.path().join("tiles-a"), false), "build from folder");
    ok(build_from(&dir.path().join("tiles-b"), true), "append folder");
    assert!(fails(build_from(&dir.path().join("tiles-b"), true), "append twice").contains("already in the index"));
    let st: serde_json::Value = serde_json::from_str(&ok(
        magvlaq().args(["index", "stats", "--json", "--index"]).arg(&folder_index).output().unwrap(),
        "stats",
    ))
    .unwrap();
    assert_eq!((st["rows"].as_u64().unwrap() as usize, st["generation"].as_u64()), (view.tiles.len(), Some(2)));
    assert_eq!(st["dtype"], "f16");
    // f16 rounding keeps the ranking on this query (distances are far apart).
    let f16_answer = localize_json(&folder_index, &ck, &query_args);
    assert_eq!(f16_answer["hits"][0]["east"], answer["hits"][0]["east"]);

    // int8 rows, descriptors made with the bf16 frozen encoders, searched by a bf16
    // localiser: a quarter of the bytes, the same top hit on this query.
    let int8_index = dir.path().join("int8-index");
    let mut c = magvlaq();
    c.args(["index", "build", "--int8", "--frozen-precision", "bf16", "--dataset", "kitti360-ag", "--checkpoint"]);
    c.arg(&ck).arg("--root").arg(&world).arg("--out").arg(&int8_index);
    ok(c.output().unwrap(), "int8 index build");
    let st: serde_json::Value = serde_json::from_str(&ok(
        magvlaq().args(["index", "stats", "--json", "--index"]).arg(&int8_index).output().unwrap(),
        "stats",
    ))
    .unwrap();
    assert_eq!((st["dtype"].as_str(), st["rows"].as_u64().map(|r| r as usize)), (Some("i8"), Some(view.tiles.len())));
    let mut bf16_args = query_args.to_vec();
    bf16_args.extend(["--frozen-precision", "bf16"]);
    let int8_answer = localize_json(&int8_index, &ck, &bf16_args);
    assert_eq!(int8_answer["hits"][0]["row"], answer["hits"][0]["row"], "{int8_answer}");
    for (h, d) in int8_answer["hits"].as_array().unwrap().iter().zip(&brute.distances[0]) {
        // Both roundings together move a unit descriptor's squared distances by ~1e-2.
        assert!((h["distance"].as_f64().unwrap() - *d as f64).abs() < 5e-2, "{h} vs {d}");
    }
    let mut c = magvlaq();
    c.args(["index", "build", "--int8", "--f16", "--dataset", "kitti360-ag", "--checkpoint"]).arg(&ck);
    c.arg("--root").arg(&world).arg("--out").arg(dir.path().join("both"));
    assert!(fails(c.output().unwrap(), "--int8 with --f16").contains("--f16"));

    // The HTTP service answers as the command line does.
    let mut child = magvlaq()
        .args(["serve", "--addr", "127.0.0.1:0", "--index"])
        .arg(&index)
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--calib")
        .arg(&calib)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let server = Server(child);
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    let addr = line.trim().rsplit(' ').next().unwrap().trim_start_matches("http://").to_string();
    let client = reqwest::blocking::Client::new();
    let health: serde_json::Value = client.get(format!("http://{addr}/health")).send().unwrap().json().unwrap();
    assert_eq!(health["status"], "ok");
    let form = reqwest::blocking::multipart::Form::new()
        .part(
            "image",
            reqwest::blocking::multipart::Part::bytes(std::fs::read(&q.images[0]).unwrap()).file_name("q.png"),
        )
        .part("points", reqwest::blocking::multipart::Part::bytes(std::fs::read(&q.lidar).unwrap()).file_name("q.bin"))
        .text("points_format", "xyz")
        .text("k", k.to_string());
    let resp = client.post(format!("http://{addr}/localize")).multipart(form).send().unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let served: serde_json::Value = resp.json().unwrap();
    assert_eq!(served["hits"], answer["hits"]);
    assert_eq!(served["estimate"], answer["estimate"]);
    let bad = reqwest::blocking::multipart::Form::new().text("k", "3");
    let resp = client.post(format!("http://{addr}/localize")).multipart(bad).send().unwrap();
    assert_eq!(resp.status().as_u16(), 400);
    assert_eq!(client.get(format!("http://{addr}/health")).send().unwrap().status().as_u16(), 200);
    drop(server);

    // A damaged index is refused by name.
    let desc = std::fs::read_dir(&index)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "f32"))
        .unwrap();
    let mut bytes = std::fs::read(&desc).unwrap();
    bytes[7] ^= 1;
    std::fs::write(&desc, bytes).unwrap();
    let e = fails(magvlaq().args(["index", "stats", "--index"]).arg(&index).output().unwrap(), "damaged index");
    assert!(e.contains("checksum mismatch"), "{e}");
}

/// A model that reads north-up scans refuses a scan without a heading, and with the
/// heading from the query's oxts pose answers exactly as the split evaluation (which reads
/// the heading itself) does.
#[test]
fn a_north_up_model_needs_the_heading_and_uses_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let world = dir.path().join("world");
    generate(&SynthConfig::preset(Preset::Tiny, 5), &world, &|_| {}).expect("world");
    let ck = save_model_with(&dir.path().join("model"), 1, &["lidar.north_up=true".to_string()]);
    let view = SplitView::open(DatasetKind::Kitti360Ag, &world, Split::Test, &DatasetConfig::default()).unwrap();
    let index = dir.path().join("index");
    let mut c = magvlaq();
    c.args(["index", "build", "--dataset", "kitti360-ag", "--split", "test", "--checkpoint"]).arg(&ck);
    ok(c.arg("--root").arg(&world).arg("--out").arg(&index).output().unwrap(), "index build");

    let q = &view.queries[0];
    let points = q.lidar.to_string_lossy().into_owned();
    let k_arg = view.tiles.len().min(5).to_string();
    let mut c = magvlaq();
    c.args(["localize", "--points", &points, "--points-format", "xyz", "-k", &k_arg, "--index"]).arg(&index);
    let e = fails(c.arg("--checkpoint").arg(&ck).output().unwrap(), "no heading");
    assert!(e.contains("heading") && e.contains("north-up"), "{e}");

    let yaw = magvlaq_data::oxts::read_oxts(&q.pose_source).unwrap().yaw.expect("the synthetic oxts has a yaw");
    let yaw_arg = yaw.to_string();
    let answer = localize_json(
        &index,
        &ck,
        &["--points", &points, "--points-format", "xyz", "-k", &k_arg, "--heading", &yaw_arg],
    );
    let report_path = dir.path().join("split.json");
    let mut c = magvlaq();
    c.args(["localize", "--dataset", "kitti360-ag", "--split", "test", "--drop", "camera", "-k", &k_arg, "--index"]);
    c.arg(&index).arg("--checkpoint").arg(&ck).arg("--root").arg(&world).arg("--out").arg(&report_path);
    ok(c.output().unwrap(), "localize split");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let first = &report["outcomes"][0]["answer"];
    let distances = |a: &serde_json::Value| -> Vec<f64> {
        a["hits"].as_array().unwrap().iter().map(|h| h["distance"].as_f64().unwrap()).collect()
    };
    assert_eq!(first["hits"].as_array().map(|h| h.len()), answer["hits"].as_array().map(|h| h.len()));
    for (a, b) in distances(&answer).iter().zip(distances(first)) {
        assert!((a - b).abs() < 1e-5, "{answer} vs {first}");
    }
    // Another heading gives another descriptor (the rotation is applied).
    let turned = (yaw + std::f64::consts::FRAC_PI_2).to_string();
    let other = localize_json(
        &index,
        &ck,
        &["--points", &points, "--points-format", "xyz", "-k", &k_arg, "--heading", &turned],
    );
    assert_ne!(distances(&other), distances(&answer), "the heading changed nothing");
}
