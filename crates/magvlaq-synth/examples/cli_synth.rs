//! The `magvlaq synth` subcommand as a standalone program (compiles the CLI module of
//! magvlaq-cli against this crate): `cargo run --release -p magvlaq-synth --example
//! cli_synth -- --out DIR --preset tiny --preview DIR/preview.png`.

#[path = "../../magvlaq-cli/src/commands/synth.rs"]
mod synth;

use clap::Parser;

#[derive(Parser, Debug)]
struct Cli {
    #[command(flatten)]
    args: synth::SynthArgs,
}

fn main() -> anyhow::Result<()> {
    synth::run(&Cli::parse().args)
}
