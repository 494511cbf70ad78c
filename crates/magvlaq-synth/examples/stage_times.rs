//! Times each rendering stage once on the tiny preset (single thread).

use std::time::Instant;

use magvlaq_synth::{aerial, camera, lidar, rig::Rig, Preset, SynthConfig, World};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    rayon::ThreadPoolBuilder::new().num_threads(1).build_global()?;
    let cfg = SynthConfig::preset(Preset::Tiny, 0);
    let t = Instant::now();
    let w = World::build(&cfg, 0)?;
    println!("world {:.2?} prims {}", t.elapsed(), w.bvh.prims.len());
    let rig = Rig::new(&cfg);
    let pose = w.poses[10];
    let t = Instant::now();
    let pts = lidar::scan(&w, &cfg.lidar, &rig.velodyne, &pose, 1);
    println!("lidar {:.2?} ({} pts)", t.elapsed(), pts.len());
    let pin = camera::Pinhole::new(&cfg.camera);
    let t = Instant::now();
    let _ = camera::render_pinhole(&w, &pin, &rig.cam00, &pose);
    println!("pinhole {:.2?}", t.elapsed());
    let mei = camera::Mei::kitti360_scaled(cfg.camera.fisheye_size);
    let t = Instant::now();
    let _ = camera::render_fisheye(&w, &mei, &rig.cam02, &pose);
    println!("fisheye x1 {:.2?}", t.elapsed());
    let tiles = aerial::place_tiles(&w, &cfg.aerial, pose.s, pose.s + 1.0, &mut magvlaq_synth::rng::Rng::derive(&[1]));
    let t = Instant::now();
    let _ = aerial::render_satellite(&w, &cfg.aerial, &tiles[0], 0.098, 3);
    println!("satellite {:.2?}", t.elapsed());
    let t = Instant::now();
    let _ = aerial::render_roadmap(&w, &cfg.aerial, &tiles[0], 0.098);
    println!("roadmap {:.2?}", t.elapsed());
    Ok(())
}
