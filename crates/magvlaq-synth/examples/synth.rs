//! `cargo run --release -p magvlaq-synth --example synth -- OUT [tiny|small|medium] [SEED]`
//! generates a world and writes `OUT/preview.png`.

use std::path::PathBuf;
use std::time::Instant;

use magvlaq_synth::{generate, write_preview, Preset, SynthConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().ok_or("usage: synth OUT [preset] [seed]")?);
    let preset: Preset = args.next().unwrap_or_else(|| "tiny".into()).parse()?;
    let seed: u64 = args.next().map_or(Ok(0), |s| s.parse())?;
    let cfg = SynthConfig::preset(preset, seed);
    let t = Instant::now();
    let summary = generate(&cfg, &out, &|_| {})?;
    println!("generated {} frames, {} tiles in {:.2?}", summary.frames(), summary.tiles(), t.elapsed());
    for s in &summary.sequences {
        println!(
            "  {}: {} frames, {} tiles, {} buildings, {:.0} points/scan",
            s.name, s.frames, s.tiles, s.buildings, s.mean_points
        );
    }
    let t = Instant::now();
    write_preview(&out, &out.join("preview.png"), 4)?;
    println!("preview in {:.2?}", t.elapsed());
    Ok(())
}
