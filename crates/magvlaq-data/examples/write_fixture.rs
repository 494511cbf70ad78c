//! Writes the KITTI360-AG and nuScenes-AG test fixtures to folders, to look at them:
//! `cargo run -p magvlaq-data --example write_fixture -- OUT_DIR`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::args().nth(1).ok_or("usage: write_fixture OUT_DIR")?);
    magvlaq_data::fixtures::write_kitti(&out.join("kitti360-ag"), &Default::default())?;
    magvlaq_data::fixtures::write_nuscenes(&out.join("nuscenes-ag"), &Default::default())?;
    println!("wrote {}", out.display());
    Ok(())
}
