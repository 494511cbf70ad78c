//! `magvlaq-fuzz`: runs the fuzz targets for a number of mutated inputs each and reports
//! executions, accepted inputs and crashes; a crashing input is saved under `--crashes`.
//!
//! ```text
//! cargo run --release -p magvlaq-fuzz -- all --execs 1000000
//! cargo run --release -p magvlaq-fuzz -- index --execs 200000 --seed 7
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use magvlaq_fuzz::targets::{build, corpus_dir, NAMES};
use magvlaq_fuzz::{fuzz, read_corpus};

/// Seconds between progress lines.
const PROGRESS_EVERY_S: f64 = 30.0;

#[derive(Parser, Debug)]
#[command(about = "Fuzz magvlaq's readers with seeded mutations of valid inputs")]
struct Args {
    /// A target name, or `all`.
    target: String,
    /// Mutated inputs per target (the corpus replay comes on top).
    #[arg(long, default_value_t = 100_000)]
    execs: u64,
    /// Seed of the mutations.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where crashing inputs are written (`<target>-<n>.bin`).
    #[arg(long, default_value = "fuzz-crashes")]
    crashes: PathBuf,
    /// Run this one input through the target and print what it did (to reproduce a crash).
    #[arg(long)]
    replay: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Some(file) = &args.replay {
        let input = match std::fs::read(file) {
            Ok(b) => b,
            Err(e) => {
                eprintln!("error: reading {}: {e}", file.display());
                return ExitCode::FAILURE;
            }
        };
        let mut target = match build(&args.target) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        };
        let result = target.run(&input);
        println!("{}: {result:?}", file.display());
        return if result.is_ok() { ExitCode::SUCCESS } else { ExitCode::FAILURE };
    }
    let names: Vec<&str> = if args.target == "all" { NAMES.to_vec() } else { vec![args.target.as_str()] };
    let mut failed = false;
    println!("| target | execs | accepted | crashes | seconds | execs/s |");
    println!("|---|---:|---:|---:|---:|---:|");
    for name in names {
        let corpus = match read_corpus(&corpus_dir(name)) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        };
        let mut target = match build(name) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        };
        let start = std::time::Instant::now();
        let mut last = 0.0;
        let mut progress = |done: u64, total: u64| {
            let t = start.elapsed().as_secs_f64();
            if t - last >= PROGRESS_EVERY_S {
                last = t;
                eprintln!("{name}: {done}/{total} execs, {t:.0} s");
            }
        };
        let report = fuzz(target.as_mut(), &corpus, args.execs, args.seed, &mut progress);
        println!(
            "| {} | {} | {} | {} | {:.1} | {:.0} |",
            report.target,
            report.execs,
            report.accepted,
            report.crashes.len(),
            report.seconds,
            report.execs as f64 / report.seconds.max(1e-9)
        );
        for (i, crash) in report.crashes.iter().enumerate() {
            failed = true;
            let path = args.crashes.join(format!("{name}-{i}.bin"));
            let saved = std::fs::create_dir_all(&args.crashes).and_then(|()| std::fs::write(&path, &crash.input));
            match saved {
                Ok(()) => eprintln!("{name}: crash {i} ({}), input saved to {}", crash.message, path.display()),
                Err(e) => {
                    eprintln!("{name}: crash {i} ({}); cannot save the input to {}: {e}", crash.message, path.display())
                }
            }
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
