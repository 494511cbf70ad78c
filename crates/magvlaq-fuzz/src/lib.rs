//! magvlaq-fuzz: a fuzz target for every parser a user's files or a client's request
//! reach, and a seeded mutation driver that runs them (`magvlaq-fuzz`, and the smoke test
//! CI runs on the committed corpus).
//!
//! Each [`Target`] starts from valid inputs (made in code, plus the files of
//! `corpus/<target>/`), mutates them ([`mutate`]) and runs the real reader on each input.
//! A panic, or for the service an answer that is not 2xx/4xx JSON, is a crash. The driver
//! is not coverage-guided (no instrumented build is needed, so CI can run it); it keeps
//! the mutated inputs a target accepted as further starting points, which walks it into
//! the accepted part of each format. Every input a target runs is `&[u8]`, so the same
//! targets can be handed to libFuzzer (`cargo fuzz`) unchanged.

pub mod mutate;
pub mod targets;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::Instant;

use mutate::{mutate, Rng};

/// What one input did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The reader accepted it.
    Accepted,
    /// The reader refused it with an error (the expected answer to bad input).
    Refused,
}

/// A fuzz target: a reader of one format, run on bytes.
pub trait Target {
    /// Short name (`tile_name`, `index`, ...), also the corpus folder's name.
    fn name(&self) -> &'static str;
    /// Valid inputs to start from.
    fn seeds(&self) -> Vec<Vec<u8>>;
    /// Runs the reader on `input`. `Err` is a bug that is not a panic (an answer the
    /// reader must never give, e.g. HTTP 500 for bad input); panics are caught by the driver.
    fn run(&mut self, input: &[u8]) -> Result<Outcome, String>;
}

/// Why the fuzzer could not set a target up.
#[derive(Debug, thiserror::Error)]
pub enum FuzzError {
    #[error("setting up target {target}: {reason}")]
    Setup { target: &'static str, reason: String },
    #[error("unknown target `{0}` (known: {1})")]
    UnknownTarget(String, String),
    #[error("reading the corpus {path}: {source}")]
    Corpus {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// One crashing input.
#[derive(Debug, Clone)]
pub struct Crash {
    pub input: Vec<u8>,
    /// The panic message or the target's error.
    pub message: String,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Report {
    pub target: &'static str,
    /// Inputs run (the corpus replay included).
    pub execs: u64,
    /// Inputs the reader accepted.
    pub accepted: u64,
    pub crashes: Vec<Crash>,
    pub seconds: f64,
}

/// Inputs kept as starting points beyond the seeds (accepted mutations).
const POOL_SIZE: usize = 256;
/// A run stops after this many crashes (each is saved and reported).
const MAX_CRASHES: usize = 8;

/// Files of `dir` (a target's committed corpus), sorted by name; none if it does not exist.
pub fn read_corpus(dir: &Path) -> Result<Vec<Vec<u8>>, FuzzError> {
    let corpus = |source| FuzzError::Corpus { path: dir.to_path_buf(), source };
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(corpus(e)),
    };
    let mut paths: Vec<_> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect();
    paths.sort();
    paths.iter().map(|p| std::fs::read(p).map_err(|source| FuzzError::Corpus { path: p.clone(), source })).collect()
}

/// Environment variable naming a file each input is written to before it runs, to
/// recover an input that kills the process (a segmentation fault or an abort cannot be
/// caught). Slow; for reproducing only.
pub const LAST_INPUT_ENV: &str = "MAGVLAQ_FUZZ_LAST";

/// Runs one input, turning a panic into a [`Crash`].
fn run_one(target: &mut dyn Target, input: &[u8]) -> Result<Outcome, Crash> {
    if let Some(path) = std::env::var_os(LAST_INPUT_ENV) {
        // Best effort: a failed write only loses the reproduction aid.
        let _ = std::fs::write(path, input);
    }
    match catch_unwind(AssertUnwindSafe(|| target.run(input))) {
        Ok(Ok(outcome)) => Ok(outcome),
        Ok(Err(message)) => Err(Crash { input: input.to_vec(), message }),
        Err(payload) => {
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "panic with a non-string payload".to_string());
            Err(Crash { input: input.to_vec(), message: format!("panic: {message}") })
        }
    }
}

/// Replays `corpus` (the seeds and committed files) through `target`, then runs `execs`
/// mutated inputs made with `seed`. `progress` is called now and then with the execs done.
pub fn fuzz(
    target: &mut dyn Target,
    corpus: &[Vec<u8>],
    execs: u64,
    seed: u64,
    progress: &mut dyn FnMut(u64, u64),
) -> Report {
    let start = Instant::now();
    let mut starts: Vec<Vec<u8>> = target.seeds();
    starts.extend(corpus.iter().cloned());
    if starts.is_empty() {
        starts.push(Vec::new());
    }
    let mut report = Report { target: target.name(), execs: 0, accepted: 0, crashes: Vec::new(), seconds: 0.0 };
    let record = |report: &mut Report, result: Result<Outcome, Crash>| {
        report.execs += 1;
        match result {
            Ok(Outcome::Accepted) => {
                report.accepted += 1;
                true
            }
            Ok(Outcome::Refused) => false,
            Err(crash) => {
                report.crashes.push(crash);
                false
            }
        }
    };
    // Panics are caught and reported; the default hook would print each one.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    for input in &starts {
        let result = run_one(target, input);
        record(&mut report, result);
    }
    let mut rng = Rng::new(seed);
    let mut pool: Vec<Vec<u8>> = Vec::new();
    for i in 0..execs {
        if report.crashes.len() >= MAX_CRASHES {
            break;
        }
        let from_pool = !pool.is_empty() && rng.below(2) == 0;
        let base = if from_pool { &pool[rng.below(pool.len())] } else { &starts[rng.below(starts.len())] };
        let input = mutate(&mut rng, base, &starts);
        let result = run_one(target, &input);
        if record(&mut report, result) && input.len() <= mutate::MAX_INPUT_BYTES / 4 {
            if pool.len() < POOL_SIZE {
                pool.push(input);
            } else {
                let slot = rng.below(POOL_SIZE);
                pool[slot] = input;
            }
        }
        if i % 4096 == 0 {
            progress(i, execs);
        }
    }
    std::panic::set_hook(hook);
    report.seconds = start.elapsed().as_secs_f64();
    report
}
