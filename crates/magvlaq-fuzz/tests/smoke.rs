//! CI's fuzz run: every target replays its committed corpus and a few thousand seeded
//! mutations; no input may crash it. (Long runs: `magvlaq-fuzz all --execs 1000000`.)

use magvlaq_fuzz::targets::{build, corpus_dir, NAMES};
use magvlaq_fuzz::{fuzz, read_corpus, Outcome, Target};

/// Mutated inputs per target in CI.
const CI_EXECS: u64 = 3_000;
/// CI's mutation seed.
const CI_SEED: u64 = 20_261_220;

#[test]
fn every_target_survives_its_corpus_and_a_short_run() {
    for name in NAMES {
        let corpus = read_corpus(&corpus_dir(name)).expect("corpus reads");
        let mut target = build(name).expect("target builds");
        let report = fuzz(target.as_mut(), &corpus, CI_EXECS, CI_SEED, &mut |_, _| {});
        let crashes: Vec<String> = report.crashes.iter().map(|c| c.message.clone()).collect();
        assert!(crashes.is_empty(), "{name}: {crashes:?}");
        assert!(report.execs > CI_EXECS, "{name}: {} execs", report.execs);
        // The seeds are valid inputs: a target whose seeds are refused fuzzes nothing useful.
        assert!(report.accepted > 0, "{name}: no input was accepted");
    }
}

#[test]
fn every_seed_is_accepted() {
    for name in NAMES {
        let mut target = build(name).expect("target builds");
        let seeds = if name == "pth" { read_corpus(&corpus_dir(name)).expect("corpus") } else { target.seeds() };
        assert!(!seeds.is_empty(), "{name}: no seeds");
        let accepted = seeds.iter().filter(|s| target.run(s) == Ok(Outcome::Accepted)).count();
        // The pth corpus holds the hostile pickles, which are refused; the others' seeds all pass.
        if name == "pth" {
            assert!(accepted >= 2, "{name}: {accepted} of {} accepted", seeds.len());
        } else {
            assert_eq!(accepted, seeds.len(), "{name}: {accepted} of {} seeds accepted", seeds.len());
        }
    }
}

/// A target that panics on one byte: the driver must catch and report it.
struct Fragile;

impl Target for Fragile {
    fn name(&self) -> &'static str {
        "fragile"
    }
    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![b"abcdef".to_vec()]
    }
    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        if input.contains(&0xff) {
            panic!("found the byte");
        }
        Ok(Outcome::Accepted)
    }
}

#[test]
fn the_driver_finds_and_reports_a_planted_crash() {
    let report = fuzz(&mut Fragile, &[], 20_000, 1, &mut |_, _| {});
    assert!(!report.crashes.is_empty(), "{} execs found nothing", report.execs);
    assert!(report.crashes[0].message.contains("found the byte"), "{}", report.crashes[0].message);
    assert!(report.crashes[0].input.contains(&0xff));
}
