//! Same seed -> byte-identical trees; another seed -> different files.

mod common;

use magvlaq_synth::generate;

#[test]
fn same_seed_same_bytes_other_seed_differs() {
    let a = tempfile::tempdir().expect("tempdir");
    let b = tempfile::tempdir().expect("tempdir");
    let c = tempfile::tempdir().expect("tempdir");
    generate(&common::micro(7), a.path(), &|_| {}).expect("generate a");
    generate(&common::micro(7), b.path(), &|_| {}).expect("generate b");
    generate(&common::micro(8), c.path(), &|_| {}).expect("generate c");
    let ta = common::tree(a.path());
    let tb = common::tree(b.path());
    let tc = common::tree(c.path());
    assert!(ta.len() > 50, "{} files", ta.len());
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs between two runs of the same seed", x.0.display());
    }
    // Another seed: frame files keep their names but change content; tile names change.
    let differing = ta.iter().zip(&tc).filter(|(x, y)| x.0 != y.0 || x.1 != y.1).count();
    assert!(differing * 10 > ta.len() * 9, "only {differing} of {} files differ", ta.len());
}

#[test]
fn regenerating_into_a_previous_output_replaces_it() {
    let a = tempfile::tempdir().expect("tempdir");
    let mut big = common::micro(1);
    big.frames_per_sequence = 10;
    generate(&big, a.path(), &|_| {}).expect("first");
    generate(&common::micro(1), a.path(), &|_| {}).expect("second");
    let frames = common::names(&a.path().join("data_poses/2013_05_28_drive_0000_sync/oxts/data"));
    assert_eq!(frames.len(), 8, "stale frames of the first run were left");
    // A foreign non-empty folder is refused.
    let d = tempfile::tempdir().expect("tempdir");
    std::fs::write(d.path().join("precious.txt"), b"keep").expect("write");
    assert!(generate(&common::micro(1), d.path(), &|_| {}).is_err());
    assert!(d.path().join("precious.txt").exists());
}
