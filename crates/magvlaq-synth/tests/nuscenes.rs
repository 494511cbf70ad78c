//! The nuScenes-AG layout: magvlaq-data's reader opens every split of the tiny preset
//! unchanged, with the writer's counts and positions; the tables' calibration and poses
//! put the LIDAR_TOP points on the world's surfaces; tiles cover every query; both UTM
//! zones are present; same seed -> byte-identical tree.

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Modalities, Split, SplitView};
use magvlaq_synth::layout_nuscenes::{self, plan, Drive, CAMERAS, TEST_VERSION, TRAINVAL_VERSION};
use magvlaq_synth::math::{mat3_mul_vec, quat_to_mat3, V3};
use magvlaq_synth::{generate, Layout, Preset, SynthConfig, SynthSummary};
use serde_json::Value;

struct Tiny {
    dir: tempfile::TempDir,
    summary: SynthSummary,
    cfg: SynthConfig,
    drives: Vec<Drive>,
}

fn tiny() -> &'static Tiny {
    static T: OnceLock<Tiny> = OnceLock::new();
    T.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = SynthConfig::preset_for(Preset::Tiny, Layout::NuscenesAg, 0);
        let summary = generate(&cfg, dir.path(), &|_| {}).expect("tiny nuScenes generates");
        let drives = plan(&cfg).expect("plan");
        Tiny { dir, summary, cfg, drives }
    })
}

fn root() -> &'static Path {
    tiny().dir.path()
}

fn open(split: Split) -> SplitView {
    let cfg = DatasetConfig { maps: MapSelection::Both, ..Default::default() };
    SplitView::open(DatasetKind::NuscenesAg, root(), split, &cfg)
        .unwrap_or_else(|e| panic!("the reader refuses the {split:?} split: {e}"))
}

/// The trainval samples in sample.json order as (drive index, sample index, location).
fn trainval_order(t: &Tiny) -> Vec<(usize, usize, String)> {
    t.drives
        .iter()
        .enumerate()
        .filter(|(_, d)| d.version == 0)
        .flat_map(|(di, d)| (0..d.world.poses.len()).map(move |f| (di, f, d.location.clone())))
        .collect()
}

/// The reader's rule (every 4th sample for train outside the last 10 % of each
/// location, which is validation) applied to the writer's order.
fn expected_split(t: &Tiny, split: Split) -> Vec<(usize, usize)> {
    let order = trainval_order(t);
    let mut per_loc: HashMap<String, Vec<usize>> = HashMap::new();
    for (i, (_, _, l)) in order.iter().enumerate() {
        per_loc.entry(l.clone()).or_default().push(i);
    }
    let mut keep = Vec::new();
    for list in per_loc.values() {
        let n = list.len();
        let val_start = n - (n as f64 * 0.1).floor() as usize;
        for (pos, &i) in list.iter().enumerate() {
            let ok = match split {
                Split::Train => i % 4 == 0 && pos < val_start,
                Split::Val => pos >= val_start,
                Split::Test => unreachable!(),
            };
            if ok {
                keep.push(i);
            }
        }
    }
    keep.sort_unstable();
    keep.into_iter().map(|i| (order[i].0, order[i].1)).collect()
}

fn assert_close(got: [f64; 2], want: [f64; 2], what: &str) {
    let d = (got[0] - want[0]).hypot(got[1] - want[1]);
    assert!(d < 0.01, "{what}: reader {got:?} vs writer {want:?} ({d} m)");
}

#[test]
fn reader_opens_every_split_with_the_writers_counts_and_positions() {
    let t = tiny();
    assert_eq!(t.summary.sequences.len(), 2);
    let nus: Vec<_> = t.summary.sequences.iter().map(|s| s.nuscenes.clone().expect("nuScenes summary")).collect();
    // Test: every sample of every test drive, in writer order.
    let test = open(Split::Test);
    let test_drives: Vec<&Drive> = t.drives.iter().filter(|d| d.version == 1).collect();
    assert_eq!(test.queries.len(), nus.iter().map(|n| n.test.samples).sum::<usize>());
    assert_eq!(test.tiles.len(), nus.iter().map(|n| n.test.tiles).sum::<usize>());
    let mut k = 0;
    for d in &test_drives {
        for f in 0..d.world.poses.len() {
            let q = &test.queries[k];
            assert_eq!(q.sequence, d.location);
            assert_eq!(q.zone, d.zone);
            assert_close(q.utm, d.sample_utm(f), &format!("test sample {f} of {}", d.logfile));
            k += 1;
        }
    }
    // Train and validation follow the reader's rule over the writer's trainval samples.
    for split in [Split::Train, Split::Val] {
        let view = open(split);
        let want = expected_split(t, split);
        assert!(!want.is_empty());
        assert_eq!(view.queries.len(), want.len(), "{split:?}");
        for (q, (di, f)) in view.queries.iter().zip(&want) {
            assert_close(q.utm, t.drives[*di].sample_utm(*f), &format!("{split:?} sample {f} of drive {di}"));
        }
    }
    // Train keeps every 4th tile of each location folder, validation all of them.
    let train = open(Split::Train);
    let want: usize = nus.iter().map(|n| n.trainval.tiles.div_ceil(4)).sum();
    assert_eq!(train.tiles.len(), want);
    assert_eq!(open(Split::Val).tiles.len(), nus.iter().map(|n| n.trainval.tiles).sum::<usize>());
    // Several scenes per version.
    for (version, min) in [(TRAINVAL_VERSION, 2), (TEST_VERSION, 2)] {
        let scenes = table(version, "scene");
        assert!(scenes.len() >= min, "{version}: {} scenes", scenes.len());
        let logs = table(version, "log");
        assert_eq!(logs.len(), 2);
    }
}

#[test]
fn six_cameras_and_five_float_points_load() {
    let t = tiny();
    for split in [Split::Train, Split::Test] {
        let view = open(split);
        for i in [0, view.queries.len() - 1] {
            let obs = view.load_query(i, Modalities::ALL).expect("query loads");
            assert_eq!(obs.images.len(), 6);
            for img in &obs.images {
                assert_eq!((img.width(), img.height()), (t.cfg.nuscenes.camera_width, t.cfg.nuscenes.camera_height));
            }
            let pc = obs.points.expect("points");
            assert!(pc.len() > 500, "{} points", pc.len());
            assert_eq!(pc.intensity.as_ref().map(|v| v.len()), Some(pc.len()));
            let bytes = std::fs::read(&view.queries[i].lidar).expect("pcd.bin");
            let pts = magvlaq_synth::lidar::from_bin5(&bytes).expect("5 floats per point");
            assert!(pts.iter().all(|p| p[4] >= 0.0 && p[4] < 32.0 && p[4].fract() == 0.0), "ring in 0..32");
            assert!(pts.iter().all(|p| (0.0..=255.0).contains(&p[3])), "intensity in 0..=255");
            // Ground returns lie LIDAR_TOP's height below the sensor.
            let ground = pts.iter().filter(|p| (p[2] + 1.84).abs() < 0.1).count();
            assert!(ground * 5 > pts.len(), "{ground} ground points of {}", pts.len());
            let tile = view.load_tile(0).expect("tile loads");
            assert_eq!(tile.images.len(), 2);
        }
        for (p, cam) in view.queries[0].images.iter().zip(CAMERAS) {
            assert!(p.to_string_lossy().contains(&format!("samples/{cam}_size256/")), "{}", p.display());
        }
    }
    // The camera images differ from each other (they look in different directions).
    let view = open(Split::Test);
    let obs = view.load_query(3, Modalities::ALL).expect("query");
    assert_ne!(obs.images[1].as_raw(), obs.images[4].as_raw());
}

#[test]
fn every_query_has_a_tile_nearby_and_both_zones_are_present() {
    for split in [Split::Train, Split::Val, Split::Test] {
        let view = open(split);
        let mut worst = 0.0f64;
        for q in &view.queries {
            let d = view
                .tiles
                .iter()
                .filter(|t| t.zone == q.zone)
                .map(|t| (t.utm[0] - q.utm[0]).hypot(t.utm[1] - q.utm[1]))
                .fold(f64::MAX, f64::min);
            worst = worst.max(d);
        }
        eprintln!(
            "{split:?}: {} queries, {} tiles, farthest nearest tile {worst:.1} m",
            view.queries.len(),
            view.tiles.len()
        );
        assert!(worst < 12.0, "{split:?}: a query's nearest tile is {worst:.1} m away");
        let zones: std::collections::BTreeSet<u8> = view.queries.iter().map(|q| q.zone.number).collect();
        assert_eq!(zones.into_iter().collect::<Vec<_>>(), vec![19, 48], "{split:?}");
        let tile_zones: std::collections::BTreeSet<u8> = view.tiles.iter().map(|t| t.zone.number).collect();
        assert_eq!(tile_zones.into_iter().collect::<Vec<_>>(), vec![19, 48], "{split:?}");
    }
    // Trainval and test drives are far apart (distinct areas).
    let t = tiny();
    let test = open(Split::Test);
    let val = open(Split::Val);
    for q in &test.queries {
        let near = val
            .tiles
            .iter()
            .filter(|v| v.zone == q.zone)
            .any(|v| (v.utm[0] - q.utm[0]).hypot(v.utm[1] - q.utm[1]) < 200.0);
        assert!(!near, "a test query lies near a trainval tile");
    }
    assert!(t.summary.sequences.iter().all(|s| s.frames > 0));
}

fn table(version: &str, name: &str) -> Vec<Value> {
    let p = root().join(version).join(format!("{name}.json"));
    serde_json::from_slice(&std::fs::read(&p).expect("table")).expect("json")
}

fn by_token(rows: &[Value]) -> HashMap<String, Value> {
    rows.iter().map(|r| (r["token"].as_str().expect("token").to_string(), r.clone())).collect()
}

fn arr<const N: usize>(v: &Value) -> [f64; N] {
    let a = v.as_array().expect("array");
    assert_eq!(a.len(), N);
    std::array::from_fn(|i| a[i].as_f64().expect("number"))
}

/// A sensor's points -> ego -> map -> UTM -> world of drive `d`, through its
/// calibrated_sensor row `c` and the ego_pose row `e`, as a devkit user would.
fn sensor_to_world<'a>(d: &'a Drive, c: &Value, e: &Value) -> impl Fn([f64; 3]) -> [f64; 3] + 'a {
    let (rs, ts) = (quat_to_mat3(arr::<4>(&c["rotation"])), arr::<3>(&c["translation"]));
    let (re, te) = (quat_to_mat3(arr::<4>(&e["rotation"])), arr::<3>(&e["translation"]));
    move |p: [f64; 3]| -> [f64; 3] {
        let q = mat3_mul_vec(&rs, p);
        let q = mat3_mul_vec(&re, [q[0] + ts[0], q[1] + ts[1], q[2] + ts[2]]);
        let m = [q[0] + te[0], q[1] + te[1], q[2] + te[2]];
        let u = layout_nuscenes::map_to_utm(&d.location, m[0], m[1]).expect("utm");
        [u[0] - d.utm_origin[0], u[1] - d.utm_origin[1], m[2]]
    }
}

/// Sensor -> ego -> map -> UTM -> world with the tables, as a devkit user would.
#[test]
fn tables_put_lidar_points_on_the_world_surfaces() {
    let t = tiny();
    let sd = table(TEST_VERSION, "sample_data");
    let ego = by_token(&table(TEST_VERSION, "ego_pose"));
    let cal = by_token(&table(TEST_VERSION, "calibrated_sensor"));
    let sensors = by_token(&table(TEST_VERSION, "sensor"));
    let samples = table(TEST_VERSION, "sample");
    // Sample order is the writer's order: test drive 0 (Singapore) then 1 (Boston).
    let test_drives: Vec<&Drive> = t.drives.iter().filter(|d| d.version == 1).collect();
    let mut offset = 0;
    for d in test_drives {
        let f = d.world.poses.len() / 2;
        let sample = &samples[offset + f];
        offset += d.world.poses.len();
        let st = sample["token"].as_str().expect("token");
        let rows: Vec<&Value> = sd.iter().filter(|r| r["sample_token"] == st).collect();
        assert_eq!(rows.len(), 7);
        for r in rows {
            let c = &cal[r["calibrated_sensor_token"].as_str().expect("cs")];
            let channel =
                sensors[c["sensor_token"].as_str().expect("sensor")]["channel"].as_str().expect("ch").to_string();
            let to_world = sensor_to_world(d, c, &ego[r["ego_pose_token"].as_str().expect("ego")]);
            let origin = to_world([0.0; 3]);
            if channel == "LIDAR_TOP" {
                assert!((origin[2] - 1.84).abs() < 1e-9);
                let file = root().join(r["filename"].as_str().expect("filename"));
                let pts = magvlaq_synth::lidar::from_bin5(&std::fs::read(file).expect("bin")).expect("points");
                let o = V3::new(origin[0] as f32, origin[1] as f32, origin[2] as f32);
                // `turn` rotates the cloud about the sensor's z first: a wrong rotation.
                let on_surface = |turn: f64| {
                    let (s, c) = turn.sin_cos();
                    pts.iter()
                        .filter(|p| {
                            let (x, y) = (f64::from(p[0]), f64::from(p[1]));
                            let w = to_world([c * x - s * y, s * x + c * y, f64::from(p[2])]);
                            let v = V3::new(w[0] as f32, w[1] as f32, w[2] as f32) - o;
                            d.world.trace(o, v.normalized(), 200.0).is_some_and(|hit| (hit.t - v.norm()).abs() < 0.15)
                        })
                        .count()
                };
                let (ok, wrong) = (on_surface(0.0), on_surface(std::f64::consts::FRAC_PI_2));
                eprintln!("{}: {ok} ({wrong} if turned) of {} LIDAR_TOP points on a surface", d.location, pts.len());
                assert!(ok * 100 > pts.len() * 95, "{}: {ok} of {} points on a surface", d.location, pts.len());
                assert!(wrong * 100 < pts.len() * 80, "{}: a turned cloud fits too: {wrong}", d.location);
            } else {
                // Cameras: 1.5 m up, optical axis horizontal along the mounting yaw.
                assert!((origin[2] - 1.5).abs() < 1e-9, "{channel}");
                let k = CAMERAS.iter().position(|c| *c == channel).expect("camera");
                let z = to_world([0.0, 0.0, 1.0]);
                let axis = [z[0] - origin[0], z[1] - origin[1], z[2] - origin[2]];
                let heading = axis[1].atan2(axis[0]);
                let want = d.world.poses[f].yaw + layout_nuscenes::CAMERA_YAWS_DEG[k].to_radians();
                let err = (heading - want).sin().abs().max(axis[2].abs());
                assert!(err < 1e-6, "{channel}: axis {axis:?}");
                let intr = c["camera_intrinsic"].as_array().expect("intrinsic");
                assert_eq!(intr.len(), 3);
                let fx = intr[0][0].as_f64().expect("fx");
                let hfov = 2.0 * (f64::from(t.cfg.nuscenes.camera_width) / 2.0 / fx).atan().to_degrees();
                assert!((hfov - 70.0).abs() < 0.5, "{hfov}");
            }
        }
    }
}

/// The reader's per-camera views colour each LIDAR_TOP point with what that camera's ray
/// towards the point shows in the world (the renderer's own colour, computed here from
/// the tables' poses, not from the image): the official `colorize_lidar_points_nuscenes`
/// geometry, the `_size256` scaling and the camera order all have to be right for this.
#[test]
fn points_take_the_colour_the_cameras_see_them_with() {
    use magvlaq_data::lidar::colour::colour_points_pinhole;
    use magvlaq_synth::camera::CAMERA_RANGE_M;
    let t = tiny();
    let view = open(Split::Test);
    let sd = table(TEST_VERSION, "sample_data");
    let ego = by_token(&table(TEST_VERSION, "ego_pose"));
    let cal = by_token(&table(TEST_VERSION, "calibrated_sensor"));
    let sensors = by_token(&table(TEST_VERSION, "sensor"));
    let d = t.drives.iter().find(|d| d.version == 1).expect("a test drive");
    let f = d.world.poses.len() / 2;
    let q = view.queries.get(f).expect("query f of the first test drive");
    let obs = view.load_query(f, Modalities::ALL).expect("query loads");
    let pts = obs.points.expect("points").xyz;
    assert_eq!(q.camera_views.len(), 6);
    let rows: Vec<&Value> = sd.iter().filter(|r| r["sample_token"] == q.frame.as_str()).collect();
    let row_of = |channel: &str| -> &Value {
        rows.iter()
            .find(|r| {
                let c = &cal[r["calibrated_sensor_token"].as_str().expect("cs")];
                sensors[c["sensor_token"].as_str().expect("sensor")]["channel"] == channel
            })
            .copied()
            .expect("the sample has the channel")
    };
    let world_of = |channel: &str| {
        let r = row_of(channel);
        sensor_to_world(
            d,
            &cal[r["calibrated_sensor_token"].as_str().expect("cs")],
            &ego[r["ego_pose_token"].as_str().expect("ego")],
        )
    };
    let lidar = world_of("LIDAR_TOP");
    let world_pts: Vec<[f64; 3]> = pts.iter().map(|p| lidar(p.map(f64::from))).collect();
    let v3 = |a: [f64; 3]| V3::new(a[0] as f32, a[1] as f32, a[2] as f32);
    let (mut err, mut shuffled, mut seen) = (0f64, 0f64, 0usize);
    let mut by_camera = Vec::new();
    for (k, cam) in magvlaq_data::nuscenes::CAMERAS.iter().enumerate() {
        let v = q.camera_views[k].as_ref().expect("the synthetic tables calibrate every camera");
        let got = colour_points_pinhole(&pts, &[(&obs.images[k], v)]);
        let proj = v.project(&pts, [obs.images[k].width(), obs.images[k].height()]);
        let o = v3(world_of(cam)([0.0; 3]));
        let truth: Vec<[f32; 3]> = world_pts
            .iter()
            .map(|p| {
                let c = magvlaq_synth::shading::camera_ray(&d.world, o, (v3(*p) - o).normalized(), CAMERA_RANGE_M);
                c.to_u8().map(|x| f32::from(x) / 255.0)
            })
            .collect();
        let idx: Vec<usize> = (0..pts.len()).filter(|&i| proj[i].is_some()).collect();
        by_camera.push(idx.len());
        let diff = |a: [f32; 3], b: [f32; 3]| (0..3).map(|c| f64::from((a[c] - b[c]).abs())).sum::<f64>() / 3.0;
        for (j, &i) in idx.iter().enumerate() {
            err += diff(got[i], truth[i]);
            shuffled += diff(got[i], truth[idx[(j + idx.len() / 2) % idx.len()]]);
        }
        seen += idx.len();
    }
    let (err, shuffled) = (err / seen as f64, shuffled / seen as f64);
    eprintln!("points seen per camera {by_camera:?} of {}; colour error {err:.4}, shuffled {shuffled:.4}", pts.len());
    assert!(by_camera.iter().all(|&n| n > 20), "every camera sees part of the scan: {by_camera:?}");
    assert!(err < 0.05 && err * 3.0 < shuffled, "colour error {err} against {shuffled} for unrelated points");
    // All six together colour more of the scan than the front camera alone.
    let views: Vec<_> = obs.images.iter().zip(&q.camera_views).map(|(i, v)| (i, v.as_ref().expect("view"))).collect();
    let lit = |c: &[[f32; 3]]| c.iter().filter(|c| c.iter().any(|v| *v > 0.0)).count();
    assert!(lit(&colour_points_pinhole(&pts, &views)) > 2 * lit(&colour_points_pinhole(&pts, &views[1..2])));
}

/// The official loader's own colours (tools/make_nuscenes_colour_fixture.py runs
/// `colorize_lidar_points_nuscenes` of the MAG-VLAQ checkout on this very world:
/// `magvlaq synth --preset tiny --seed 0 --layout nuscenes-ag`) against the reader's.
#[test]
fn point_colours_match_the_official_loader() {
    use magvlaq_data::lidar::colour::colour_points_pinhole;
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let meta: Value = serde_json::from_slice(&std::fs::read(dir.join("official_nuscenes_colours.json")).expect("meta"))
        .expect("json");
    let bytes = std::fs::read(dir.join("official_nuscenes_colours.f32")).expect("colours");
    let official: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let view = open(Split::Test);
    let mut offset = 0;
    for (i, m) in meta["samples"].as_array().expect("samples").iter().enumerate() {
        let q = &view.queries[i];
        assert_eq!(q.frame, m["sample"].as_str().expect("token"), "the fixture's world is this one");
        let obs = view.load_query(i, Modalities::ALL).expect("query");
        let pts = obs.points.expect("points").xyz;
        assert_eq!(pts.len() as u64, m["points"].as_u64().expect("n"));
        let views: Vec<_> =
            obs.images.iter().zip(&q.camera_views).map(|(img, v)| (img, v.as_ref().expect("calibrated"))).collect();
        let ours = colour_points_pinhole(&pts, &views);
        let theirs = &official[offset * 3..(offset + pts.len()) * 3];
        offset += pts.len();
        let diff: Vec<f32> = ours
            .iter()
            .zip(theirs.chunks_exact(3))
            .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0, f32::max))
            .collect();
        let exact = diff.iter().filter(|d| **d == 0.0).count();
        let close = diff.iter().filter(|d| **d <= 4.0 / 255.0).count();
        let mean = diff.iter().sum::<f32>() / diff.len() as f32;
        eprintln!(
            "sample {i}: {exact} exact, {close} within 4/255 of {}; mean max-channel difference {mean:.5}",
            pts.len()
        );
        assert!(close * 1000 >= pts.len() * 995, "sample {i}: {close} of {} within 4/255", pts.len());
        assert!(mean < 1.0 / 255.0, "sample {i}: mean difference {mean}");
    }
    assert_eq!(offset * 3, official.len());
}

fn micro(seed: u64) -> SynthConfig {
    let mut cfg = common::micro(seed);
    cfg.layout = Layout::NuscenesAg;
    cfg.nuscenes.camera_width = 48;
    cfg.nuscenes.camera_height = 27;
    cfg.nuscenes.samples_per_scene = 4;
    cfg
}

#[test]
fn same_seed_same_bytes_and_layouts_replace_each_other() {
    let a = tempfile::tempdir().expect("tempdir");
    let b = tempfile::tempdir().expect("tempdir");
    generate(&micro(3), a.path(), &|_| {}).expect("a");
    generate(&micro(3), b.path(), &|_| {}).expect("b");
    let (ta, tb) = (common::tree(a.path()), common::tree(b.path()));
    assert!(ta.len() > 100, "{} files", ta.len());
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs between two runs of the same seed", x.0.display());
    }
    // Another seed changes the tokens and the content.
    let c = tempfile::tempdir().expect("tempdir");
    generate(&micro(4), c.path(), &|_| {}).expect("c");
    let sa = std::fs::read(a.path().join("v1.0-trainval/sample.json")).expect("sample");
    let sc = std::fs::read(c.path().join("v1.0-trainval/sample.json")).expect("sample");
    assert_ne!(sa, sc);
    // A KITTI output is replaced by a nuScenes one and back, leaving no stale folders.
    let mut kitti = common::micro(3);
    kitti.layout = Layout::Kitti360Ag;
    generate(&kitti, a.path(), &|_| {}).expect("kitti over nuscenes");
    let names = common::names(a.path());
    assert!(names.iter().all(|n| !n.starts_with("v1.0-") && !n.starts_with("aerial_") && n != "samples"), "{names:?}");
    generate(&micro(3), a.path(), &|_| {}).expect("nuscenes over kitti");
    let names = common::names(a.path());
    assert!(names.iter().all(|n| !n.starts_with("data_") && n != "calibration"), "{names:?}");
    let again = common::tree(a.path());
    assert_eq!(again.len(), tb.len());
    assert!(again.iter().zip(&tb).all(|(x, y)| x == y), "regenerated tree differs");
}

#[test]
fn bad_nuscenes_configs_are_refused() {
    let mut cfg = micro(0);
    cfg.nuscenes.locations = vec!["atlantis".into()];
    assert!(generate(&cfg, tempfile::tempdir().expect("tempdir").path(), &|_| {}).is_err());
    let mut cfg = micro(0);
    cfg.nuscenes.test_fraction = 0.0;
    assert!(cfg.validate().is_err());
    let mut cfg = micro(0);
    cfg.nuscenes.tile_spacing_max_m = 1.0;
    assert!(cfg.validate().is_err());
}
