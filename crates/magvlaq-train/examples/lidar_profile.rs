//! Times Utonia on real dataset clouds: `lidar_profile CONFIG ROOT [reps]`.
use std::time::Instant;

use burn::tensor::Device;
use magvlaq_data::Split;
use magvlaq_model::embed::{cloud_of, load_ground_raw};
use magvlaq_train::{DataSpec, RunConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let cfg = RunConfig::load(args[1].as_ref(), &[])?;
    let reps: usize = args.get(3).map_or(Ok(10), |s| s.parse())?;
    let spec =
        DataSpec::new(magvlaq_data::DatasetKind::Kitti360Ag, args[2].clone(), magvlaq_data::MapSelection::Satellite);
    let view = spec.open(Split::Train)?;
    let device = Device::flex();
    let model = magvlaq_train::trainer::build_model(&cfg, None, None, &device)?;
    let raw = load_ground_raw(&view, 0, None, Some(Default::default()))?;
    let cloud = cloud_of(&raw, &Default::default())?.ok_or("no cloud")?;
    println!("{} points", cloud.len());
    for _ in 0..reps {
        let t = Instant::now();
        let out = model.lidar.tokens(std::slice::from_ref(&cloud), &device)?;
        println!(
            "{:.3}s stages {:?}",
            t.elapsed().as_secs_f64(),
            out.iter().map(|s| s.feat.dims()[0]).collect::<Vec<_>>()
        );
    }
    Ok(())
}
