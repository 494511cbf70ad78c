//! `cargo run --release -p magvlaq-synth --example preview -- ROOT OUT.png [ROWS]` writes a
//! contact sheet of an existing tree.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let root = PathBuf::from(args.next().ok_or("usage: preview ROOT OUT.png [ROWS]")?);
    let png = PathBuf::from(args.next().ok_or("usage: preview ROOT OUT.png [ROWS]")?);
    let rows: usize = args.next().map_or(Ok(4), |s| s.parse())?;
    magvlaq_synth::write_preview(&root, &png, rows)?;
    Ok(())
}
