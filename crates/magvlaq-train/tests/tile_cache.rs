//! Aerial tiles served by source (`magvlaq_model::embed::aerial_rows`) on the tiny
//! synthetic world, as `scan_cache.rs` does for scans: a second process embeds the same
//! tile descriptors from the feature cache without reading a single tile (proved by
//! overwriting every tile file with zeros, size and modification time kept: a plain
//! embedding of the zeroed files fails to decode them, the cached one gives the same
//! descriptors), and a tile whose file changes (a new modification time) is read again.

use std::fs::File;
use std::time::{Duration, SystemTime};

use burn::tensor::Device;
use magvlaq_model::embed::{embed_rows, EmbedOptions, Side};
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_train::{build_model, RunConfig};

mod common;

const TINY: &str = include_str!("../configs/tiny.toml");

#[test]
fn cached_tiles_are_not_read_and_a_changed_file_is() {
    let (_world, view) = common::tiny_train_view(3);
    let dev = Device::flex();
    let cfg = RunConfig::from_toml(TINY, "tiny.toml", &[]).expect("config");
    let model = build_model(&cfg, None, None, &dev).expect("model");
    let rows: Vec<usize> = (0..view.tiles.len().min(6)).collect();
    let opts = EmbedOptions { batch: 4, ..EmbedOptions::default() };
    let embed = |caches: Option<&mut BranchCaches>| {
        embed_rows(&model, &cfg.model, &view, Side::Aerial, &rows, &opts, caches, &dev, &|_, _| {}).map(|e| e.data)
    };
    let plain = embed(None).expect("embed");

    let dir = tempfile::tempdir().expect("tmp");
    let mut first = BranchCaches::on_disk(&cfg.model, dir.path()).expect("caches");
    let filled = embed(Some(&mut first)).expect("embed");
    let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    assert!(close(&filled, &plain), "filling the cache: the uncached descriptors");
    assert_eq!(first.aerial.stats.misses, rows.len());
    let sources = std::fs::read_dir(dir.path().join("aerial").join("sources")).expect("source index").count();
    assert_eq!(sources, rows.len(), "one source per tile file");
    // The same process again: every tile served by source.
    let hits = first.aerial.stats.hits;
    assert_eq!(embed(Some(&mut first)).expect("embed"), filled);
    assert_eq!((first.aerial.stats.hits - hits, first.aerial.stats.misses), (rows.len(), rows.len()));

    // Zero every tile in place, keeping its size and modification time.
    let mut originals = Vec::new();
    for &t in &rows {
        let path = &view.tiles[t].images[0].1;
        let meta = std::fs::metadata(path).expect("tile");
        let modified = meta.modified().expect("mtime");
        originals.push(std::fs::read(path).expect("tile"));
        std::fs::write(path, vec![0u8; meta.len() as usize]).expect("zero");
        File::options().write(true).open(path).expect("open").set_modified(modified).expect("keep mtime");
    }
    assert!(embed(None).is_err(), "the zeroed tiles do not decode when read");

    // A new process on the same cache: served by source, nothing read.
    let mut second = BranchCaches::on_disk(&cfg.model, dir.path()).expect("caches");
    assert_eq!(embed(Some(&mut second)).expect("no tile was read"), filled);
    assert_eq!((second.aerial.stats.hits, second.aerial.stats.misses), (rows.len(), 0));

    // One file changes (its bytes back, a new modification time): that tile alone is
    // read again, and found by its content.
    let changed = &view.tiles[rows[0]].images[0].1;
    std::fs::write(changed, &originals[0]).expect("restore");
    let later = SystemTime::now() + Duration::from_secs(5);
    File::options().write(true).open(changed).expect("open").set_modified(later).expect("touch");
    let mut third = BranchCaches::on_disk(&cfg.model, dir.path()).expect("caches");
    assert_eq!(embed(Some(&mut third)).expect("embed"), filled);
    assert_eq!((third.aerial.stats.hits, third.aerial.stats.misses), (rows.len(), 0), "read, then found by content");
    let sources = std::fs::read_dir(dir.path().join("aerial").join("sources")).expect("source index").count();
    assert_eq!(sources, rows.len() + 1, "the changed file is a new source");
}
