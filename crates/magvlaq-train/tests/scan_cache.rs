//! Scans served by source (`magvlaq_model::scan_source`) on the tiny synthetic world: a
//! second process embeds the same descriptors from the feature cache without reading
//! a single scan (proved by overwriting every scan file with zeros, size and
//! modification time kept: the descriptors do not move, while a plain embedding of the
//! zeroed files does), and a scan whose file changes (a new modification time) is read
//! again. The LiDAR dropped or a trained Utonia give no source lookups at all.

use std::fs::File;
use std::time::{Duration, SystemTime};

use burn::tensor::Device;
use magvlaq_model::embed::{embed_rows, EmbedOptions, SensorDrop, Side};
use magvlaq_model::magvlaq::BranchCaches;
use magvlaq_model::scan_source::scan_source;
use magvlaq_train::{build_model, RunConfig};

mod common;

const TINY: &str = include_str!("../configs/tiny.toml");

#[test]
fn cached_scans_are_not_read_and_a_changed_file_is() {
    let (_world, view) = common::tiny_train_view(3);
    let dev = Device::flex();
    let cfg = RunConfig::from_toml(TINY, "tiny.toml", &[]).expect("config");
    let model = build_model(&cfg, None, None, &dev).expect("model");
    let rows: Vec<usize> = (0..view.queries.len().min(6)).collect();
    // One query per batch: a batch's padding follows its longest cloud, which moves the
    // other queries' descriptors in the last bits when one cloud changes.
    let opts = EmbedOptions { batch: 1, ..EmbedOptions::default() };
    let embed = |caches: Option<&mut BranchCaches>| {
        embed_rows(&model, &cfg.model, &view, Side::Ground, &rows, &opts, caches, &dev, &|_, _| {}).expect("embed").data
    };
    let plain = embed(None);

    let dir = tempfile::tempdir().expect("tmp");
    let mut first = BranchCaches::on_disk(&cfg.model, dir.path()).expect("caches");
    assert_eq!(embed(Some(&mut first)), plain, "filling the cache changes nothing");
    assert_eq!(first.lidar.stats.misses, rows.len());
    let sources = std::fs::read_dir(dir.path().join("lidar").join("sources")).expect("source index").count();
    assert_eq!(sources, rows.len(), "one source per scan");

    // Zero every scan in place, keeping its size and modification time.
    for &q in &rows {
        let path = &view.queries[q].lidar;
        let meta = std::fs::metadata(path).expect("scan");
        let modified = meta.modified().expect("mtime");
        std::fs::write(path, vec![0u8; meta.len() as usize]).expect("zero");
        File::options().write(true).open(path).expect("open").set_modified(modified).expect("keep mtime");
    }
    assert_ne!(embed(None), plain, "the zeroed scans give other descriptors when read");

    // A new process on the same cache: served by source, nothing read.
    let mut second = BranchCaches::on_disk(&cfg.model, dir.path()).expect("caches");
    assert_eq!(embed(Some(&mut second)), plain, "no scan was read");
    assert_eq!((second.lidar.stats.hits, second.lidar.stats.misses), (rows.len(), 0));

    // One file changes (a new modification time): that scan alone is read again.
    let changed = &view.queries[rows[0]].lidar;
    let later = SystemTime::now() + Duration::from_secs(5);
    File::options().write(true).open(changed).expect("open").set_modified(later).expect("touch");
    let mut third = BranchCaches::on_disk(&cfg.model, dir.path()).expect("caches");
    let after = embed(Some(&mut third));
    let dim = cfg.model.head.descriptor_dim;
    assert_ne!(after[..dim], plain[..dim], "the changed scan was read (zeros)");
    assert_eq!(after[dim..], plain[dim..], "the others were served");
    assert_eq!(third.lidar.stats.misses, 1);
}

#[test]
fn no_source_without_a_scan_to_read() {
    let (_world, view) = common::tiny_train_view(3);
    let cfg = RunConfig::from_toml(TINY, "tiny.toml", &[]).expect("config");
    let lidar = cfg.model.lidar.input_config(Default::default());
    let colours = Some(cfg.model.lidar.colours);
    let with = scan_source(&view, 0, None, colours, &lidar).expect("a scan file");
    assert!(scan_source(&view, 0, Some(SensorDrop::Lidar), colours, &lidar).is_none(), "LiDAR dropped");
    // Every setting of the preparation is part of the source.
    let coarser = magvlaq_data::lidar::UtoniaInputConfig { voxel_m: lidar.voxel_m * 2.0, ..lidar };
    assert_ne!(scan_source(&view, 0, None, colours, &coarser).expect("scan"), with);
    assert_ne!(scan_source(&view, 1, None, colours, &lidar).expect("scan"), with, "another query");
}
