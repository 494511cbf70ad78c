//! The task is learnable but not trivial: a hand-made baseline (LiDAR occupancy in a
//! north-up bird's-eye view, correlated against the road-map tiles' building outlines)
//! retrieves far above chance, while random descriptors sit at chance.

mod common;

use magvlaq_synth::baseline::{bev_query_descriptor, roadmap_tile_descriptor, BEV_GRID};
use magvlaq_synth::layout_kitti::{frame_paths, ROADMAP_DIR};
use magvlaq_synth::rng::Rng;
use magvlaq_synth::{generate, Preset, SynthConfig};

/// Correct-retrieval radius (m), as in the evaluation protocol.
const RADIUS_M: f64 = 25.0;
/// The LiDAR's height above the ground (the rig's).
const SENSOR_HEIGHT_M: f64 = 1.73;

fn config() -> SynthConfig {
    let mut cfg = SynthConfig::preset(Preset::Tiny, 5);
    cfg.frames_per_sequence = 150;
    cfg.trajectory.frame_spacing_m = 1.8;
    cfg.trajectory.frame_spacing_jitter_m = 0.2;
    cfg.camera.width = 64;
    cfg.camera.height = 17;
    cfg.camera.fisheye_size = 16;
    cfg.aerial.tile_px = 128;
    cfg.aerial.zoom = 18;
    cfg
}

fn normalise(mut v: Vec<f32>) -> Vec<f32> {
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
    v.iter_mut().for_each(|x| *x /= n);
    v
}

fn recall_at_1(queries: &[Vec<f32>], qpos: &[[f64; 2]], db: &[Vec<f32>], dpos: &[[f64; 2]]) -> f64 {
    let mut hits = 0;
    for (q, p) in queries.iter().zip(qpos) {
        let best = db
            .iter()
            .enumerate()
            .map(|(k, d)| (k, q.iter().zip(d).map(|(a, b)| a * b).sum::<f32>()))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |b| b.0);
        if (dpos[best][0] - p[0]).hypot(dpos[best][1] - p[1]) <= RADIUS_M {
            hits += 1;
        }
    }
    hits as f64 / queries.len() as f64
}

#[test]
fn lidar_bev_baseline_beats_chance_random_does_not() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = config();
    let summary = generate(&cfg, dir.path(), &|_| {}).expect("generate");
    let root = dir.path();
    let gsd = summary.ground_resolution_m_per_px;
    let extent = gsd * f64::from(cfg.aerial.tile_px);
    let (mut db, mut dpos) = (Vec::new(), Vec::new());
    let (mut qs, mut qpos) = (Vec::new(), Vec::new());
    for s in &summary.sequences {
        for (name, t) in common::tiles(root, &s.name) {
            db.push(roadmap_tile_descriptor(&common::rgb(&root.join(ROADMAP_DIR).join(&s.name).join(name))));
            dpos.push([t.east, t.north]);
        }
        // Test queries: the last 15% of each sequence and every 3rd frame before it.
        let test_start = s.frames * 85 / 100;
        for k in (0..s.frames).filter(|k| *k >= test_start || k % 3 == 0) {
            let (_, _, yaw) = common::oxts(root, &s.name, k);
            let bytes = std::fs::read(frame_paths(root, &s.name, k).velodyne).expect("bin");
            let pts = magvlaq_synth::lidar::from_bin(&bytes).expect("points");
            qs.push(bev_query_descriptor(&pts, SENSOR_HEIGHT_M, yaw, extent));
            qpos.push(common::frame_utm(root, &s.name, k));
        }
    }
    // Chance: the expected R@1 of a uniformly random pick.
    let chance = qpos
        .iter()
        .map(|p| {
            dpos.iter().filter(|d| (d[0] - p[0]).hypot(d[1] - p[1]) <= RADIUS_M).count() as f64 / dpos.len() as f64
        })
        .sum::<f64>()
        / qpos.len() as f64;
    let baseline = recall_at_1(&qs, &qpos, &db, &dpos);
    let mut rng = Rng::derive(&[99]);
    let mut random = |n: usize| {
        (0..n).map(|_| normalise((0..BEV_GRID * BEV_GRID).map(|_| rng.normal() as f32).collect())).collect::<Vec<_>>()
    };
    let rq = random(qs.len());
    let rd = random(db.len());
    let rand_r1 = recall_at_1(&rq, &qpos, &rd, &dpos);
    eprintln!(
        "{} queries, {} tiles: chance R@1 {:.3}, LiDAR-BEV baseline R@1 {:.3}, random R@1 {:.3}",
        qs.len(),
        db.len(),
        chance,
        baseline,
        rand_r1
    );
    assert!(baseline > 3.0 * chance, "baseline {baseline:.3} vs chance {chance:.3}");
    assert!(baseline < 0.98, "the task should not be trivial ({baseline:.3})");
    // Random descriptors: within a generous band around chance.
    let sd = (chance * (1.0 - chance) / qs.len() as f64).sqrt();
    assert!((rand_r1 - chance).abs() < 4.0 * sd + 0.03, "random {rand_r1:.3} vs chance {chance:.3}");
}
