//! Hostile torch checkpoints (tools/make_pickle_fixtures.py; under Python's pickle three of
//! them run `touch /tmp/magvlaq-pickle-code-ran`): magvlaq's reader runs none of their
//! code and refuses each with an error naming the file, the place and the callable,
//! while a clean state dict with plain values beside its tensor loads.

use std::path::{Path, PathBuf};

use magvlaq_model::weights::state_dict::read_pth;

/// What a hostile pickle would create if its code ran.
const MARKER: &str = "/tmp/magvlaq-pickle-code-ran";

fn pickle(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pickles").join(name)
}

#[test]
fn a_clean_state_dict_loads() {
    let dict = read_pth(&pickle("plain.pth"), None).expect("clean checkpoint");
    assert_eq!(dict.keys().collect::<Vec<_>>(), vec!["weight"]);
    assert_eq!(dict["weight"].shape, vec![2, 3]);
    assert_eq!(dict["weight"].data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
}

#[test]
fn hostile_pickles_are_refused_and_run_nothing() {
    let _ = std::fs::remove_file(MARKER);
    // (file, top-level key, callable named, place named)
    let cases = [
        ("os_system.pth", None, "system", "`hook`"),
        ("eval.pth", None, "eval", "the top level"),
        // Pickle protocol 2 spells `subprocess` by its Python 2 name, `commands`.
        ("popen.pth", Some("state_dict"), "commands.Popen", "`state_dict.extra`"),
        ("instance.pth", None, "__main__.Config", "`config`"),
    ];
    for (file, key, callable, place) in cases {
        let e = read_pth(&pickle(file), key).expect_err(file).to_string();
        assert!(e.contains(file) && e.contains(callable) && e.contains(place), "{file}: {e}");
        assert!(e.contains("never runs its code"), "{file}: {e}");
    }
    // Nothing ran, not even later (a spawned process would need a moment).
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert!(!Path::new(MARKER).exists(), "a pickle ran code");
}
