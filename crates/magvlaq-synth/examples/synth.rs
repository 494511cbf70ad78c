//! `cargo run --release -p magvlaq-synth --example synth -- OUT [tiny|small|medium] [SEED]
//! [kitti360-ag|nuscenes-ag]` generates a world and, for KITTI360-AG, writes `OUT/preview.png`.

use std::path::PathBuf;
use std::time::Instant;

use magvlaq_synth::{generate, write_preview, Layout, Preset, SynthConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().ok_or("usage: synth OUT [preset] [seed]")?);
    let preset: Preset = args.next().unwrap_or_else(|| "tiny".into()).parse()?;
    let seed: u64 = args.next().map_or(Ok(0), |s| s.parse())?;
    let layout = match args.next().as_deref() {
        None | Some("kitti360-ag") => Layout::Kitti360Ag,
        Some("nuscenes-ag") => Layout::NuscenesAg,
        Some(other) => return Err(format!("unknown layout {other:?} (kitti360-ag, nuscenes-ag)").into()),
    };
    let cfg = SynthConfig::preset_for(preset, layout, seed);
    let t = Instant::now();
    let summary = generate(&cfg, &out, &|_| {})?;
    println!("generated {} frames, {} tiles in {:.2?}", summary.frames(), summary.tiles(), t.elapsed());
    for s in &summary.sequences {
        println!(
            "  {}: {} frames, {} tiles, {} buildings, {:.0} points/scan",
            s.name, s.frames, s.tiles, s.buildings, s.mean_points
        );
    }
    if cfg.layout == Layout::Kitti360Ag {
        let t = Instant::now();
        write_preview(&out, &out.join("preview.png"), 4)?;
        println!("preview in {:.2?}", t.elapsed());
    }
    Ok(())
}
