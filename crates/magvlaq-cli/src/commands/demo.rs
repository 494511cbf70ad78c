//! `magvlaq demo`: the README's first command.

use clap::Args;

/// Options of the demo.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// World size: tiny (about a minute) or small (the full demo).
    #[arg(long, default_value = "small")]
    pub preset: String,
}

/// The demo needs the model and training crates, which come with their issues.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    println!(
        "magvlaq demo (preset {}): not built yet. The model and training stages are still being \
         written; `magvlaq inspect` works today.",
        args.preset
    );
    Ok(())
}
