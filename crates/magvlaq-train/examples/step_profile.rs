//! Times the parts of one training step on a dataset (for tuning presets):
//! `cargo run --release -p magvlaq-train --example step_profile -- CONFIG ROOT [key=value ...]`

use std::time::Instant;

use burn::tensor::{Device, Tensor};
use magvlaq_data::Split;
use magvlaq_model::embed::{cloud_of, load_ground_raw, tile_batch};
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_model::weights::fetch::get_weights;
use magvlaq_train::{DataSpec, RunConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        return Err("usage: step_profile CONFIG ROOT [key=value ...]".into());
    }
    let cfg = RunConfig::load(args[1].as_ref(), &args[3..])?;
    let spec =
        DataSpec::new(magvlaq_data::DatasetKind::Kitti360Ag, args[2].clone(), magvlaq_data::MapSelection::Satellite);
    let view = spec.open(Split::Train)?;
    let device = Device::flex().autodiff();
    let resolve = |n: &str| get_weights(n, &mut |_| {});
    let model = magvlaq_train::trainer::build_model(&cfg, Some(&resolve), None, &device)?;
    let mut caches = BranchCaches::in_memory(&cfg.model);
    let gpre = cfg.model.image.preprocess();
    let apre = cfg.model.aerial.preprocess();
    let b = cfg.train.batch;
    let nt = b * (1 + cfg.train.negs_per_query);
    let tiles: Vec<usize> = (0..nt).collect();
    for round in 0..3 {
        let t = Instant::now();
        let mut images = Vec::new();
        let mut clouds = Vec::new();
        for q in 0..b {
            let raw = load_ground_raw(&view, q, None, Some(cfg.model.lidar.colours))?;
            clouds.extend(cloud_of(&raw, &Default::default())?);
            images.extend(raw.image);
        }
        let x = gpre.batch(&images, &device)?;
        let load_ground = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let tb = tile_batch(&view, &tiles, &apre, &device)?;
        let load_tiles = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let img_tokens = model.image.tokens_cached(x.clone(), &mut caches.image)?;
        let img_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let pts = model.lidar.tokens(&clouds, &device)?;
        let lidar_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let plain = Device::flex();
        let valid = magvlaq_model::burn::module::Module::valid(&model.lidar);
        let _p = valid.tokens(&clouds, &plain)?;
        let lidar_plain = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _p1 = valid.tokens(&clouds[..1], &plain)?;
        println!("lidar plain {lidar_plain:.3}s, one cloud {:.3}s", t.elapsed().as_secs_f64());
        let t = Instant::now();
        let g = model.ground_forward(Some(x), Some(&clouds), Some(&mut caches), true, &device, None)?;
        let ground_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let a = model.aerial_cached(&tb, Some(&mut caches))?;
        let aerial_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let loss: Tensor<1> = g.output.descriptor.sum()
            + a.sum()
            + g.image_only.map(|t| t.sum()).unwrap()
            + g.lidar_only.map(|t| t.sum()).unwrap();
        let _grads = loss.backward();
        let back_s = t.elapsed().as_secs_f64();
        println!(
            "round {round}: load ground {load_ground:.3}s tiles({nt}) {load_tiles:.3}s | image tokens {img_s:.3}s lidar tokens {lidar_s:.3}s ({} pts) | ground fwd {ground_s:.3}s aerial fwd {aerial_s:.3}s backward {back_s:.3}s",
            clouds.iter().map(|c| c.len()).sum::<usize>()
        );
        drop(img_tokens);
        drop(pts);
    }
    Ok(())
}
