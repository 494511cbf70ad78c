//! Checkpoint round trip, config mismatch, damage and mis-fitting weights.

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::checkpoint::{load, meta_path, save};
use magvlaq_model::head::{AggregatorKind, HeadConfig, MagVlaqHead};
use magvlaq_model::ModelError;

mod common;

fn cfg(seed: u64) -> HeadConfig {
    common::small_head_config(seed)
}

fn aerial(head: &MagVlaqHead, dev: &Device) -> Vec<f32> {
    let x: Vec<f32> = (0..2 * 3 * 6).map(|i| (i as f32 * 0.37).sin()).collect();
    let t = Tensor::<3>::from_data(TensorData::new(x, [2, 3, 6]), dev);
    head.aerial(&[t]).unwrap().into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn round_trip_restores_every_weight() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let a = MagVlaqHead::new(&cfg(1), &dev).unwrap();
    save(&a, &cfg(1), &path).unwrap();
    assert!(meta_path(&path).is_file());
    // Same architecture, other initial weights: loading makes them equal.
    let mut b = MagVlaqHead::new(&cfg(2), &dev).unwrap();
    assert_ne!(aerial(&a, &dev), aerial(&b, &dev));
    load(&mut b, &cfg(1), &path).unwrap();
    assert_eq!(aerial(&a, &dev), aerial(&b, &dev));
}

/// Identical tensors give an identical file: the index identifies its model by the
/// weights' sha256, and burn wrote the header's metadata in hash-map order (two saves of
/// one model differed). Saved many times (each hash map draws its own order).
#[test]
fn the_same_weights_give_the_same_bytes() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let a = MagVlaqHead::new(&cfg(1), &dev).unwrap();
    let first = dir.path().join("first.safetensors");
    let meta = save(&a, &cfg(1), &first).unwrap();
    let bytes = std::fs::read(&first).unwrap();
    // The header's keys are in sorted order: burn writes its metadata (format, producer,
    // version) in hash-map order, which differs between processes.
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    let at = |key: &str| header.find(&format!("\"{key}\"")).unwrap_or_else(|| panic!("{key} in {header}"));
    assert!(at("format") < at("producer") && at("producer") < at("version"), "{}", &header[..120]);
    assert!(at("__metadata__") < at("format"), "{}", &header[..120]);
    for i in 0..8 {
        let path = dir.path().join(format!("again-{i}.safetensors"));
        let again = save(&a, &cfg(1), &path).unwrap();
        assert_eq!(again.weights_sha256, meta.weights_sha256, "save {i}");
        assert!(std::fs::read(&path).unwrap() == bytes, "save {i}: other bytes");
    }
    // And the canonical file still loads.
    let mut c = MagVlaqHead::new(&cfg(2), &dev).unwrap();
    load(&mut c, &cfg(1), &first).unwrap();
    assert_eq!(aerial(&a, &dev), aerial(&c, &dev));
}

#[test]
fn another_config_is_refused_with_the_differing_keys() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    save(&MagVlaqHead::new(&cfg(1), &dev).unwrap(), &cfg(1), &path).unwrap();
    let mut other = cfg(1);
    other.vlaq.dropout = 0.5;
    other.token_norm = false;
    let mut m = MagVlaqHead::new(&other, &dev).unwrap();
    let e = load(&mut m, &other, &path).unwrap_err().to_string();
    assert!(e.contains("another config") && e.contains("vlaq.dropout") && e.contains("token_norm"), "{e}");
}

#[test]
fn another_seed_alone_loads() {
    // The seed only draws the initial weights, which the checkpoint replaces.
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let a = MagVlaqHead::new(&cfg(1), &dev).unwrap();
    save(&a, &cfg(1), &path).unwrap();
    let mut b = MagVlaqHead::new(&cfg(7), &dev).unwrap();
    assert_ne!(aerial(&a, &dev), aerial(&b, &dev), "another seed, other initial weights");
    load(&mut b, &cfg(7), &path).expect("a config differing in the seed alone");
    assert_eq!(aerial(&a, &dev), aerial(&b, &dev));
    // Anything else still counts, and the message does not blame the seed.
    let other = HeadConfig { token_norm: false, ..cfg(7) };
    let e = load(&mut MagVlaqHead::new(&other, &dev).unwrap(), &other, &path).unwrap_err().to_string();
    assert!(e.contains("token_norm") && !e.contains("seed"), "{e}");
}

#[test]
fn damaged_and_misfitting_checkpoints_are_refused() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    save(&MagVlaqHead::new(&cfg(1), &dev).unwrap(), &cfg(1), &path).unwrap();
    // Weights that do not fit the module (a GeM head has no VLAQ, DeltaQ or fusion).
    let mut gem = MagVlaqHead::new(&HeadConfig { aggregator: AggregatorKind::Gem, ..cfg(1) }, &dev).unwrap();
    let e = load(&mut gem, &cfg(1), &path).unwrap_err();
    assert!(matches!(e, ModelError::Weights { .. }), "{e}");
    // A flipped byte.
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x55;
    std::fs::write(&path, bytes).unwrap();
    let mut m = MagVlaqHead::new(&cfg(1), &dev).unwrap();
    assert!(matches!(load(&mut m, &cfg(1), &path), Err(ModelError::Checksum { .. })));
    // No metadata.
    std::fs::remove_file(meta_path(&path)).unwrap();
    assert!(load(&mut m, &cfg(1), &path).unwrap_err().to_string().contains("model.json"));
}

#[test]
fn a_checkpoint_from_before_a_new_key_loads_at_its_default() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let a = MagVlaqHead::new(&cfg(1), &dev).unwrap();
    save(&a, &cfg(1), &path).unwrap();
    // An older build wrote no `modality_balance` (and so another config hash).
    let meta = meta_path(&path);
    let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
    json["config"].as_object_mut().unwrap().remove("modality_balance").expect("the key is written today");
    json["config_hash"] = serde_json::Value::String("0".repeat(64));
    std::fs::write(&meta, serde_json::to_vec(&json).unwrap()).unwrap();
    let mut b = MagVlaqHead::new(&cfg(2), &dev).unwrap();
    load(&mut b, &cfg(1), &path).expect("the new key at its default is the old behaviour");
    assert_eq!(aerial(&a, &dev), aerial(&b, &dev));
    // Asked with the new key on, it is another model: refused, naming the key.
    let on = HeadConfig { modality_balance: true, ..cfg(1) };
    let mut c = MagVlaqHead::new(&on, &dev).unwrap();
    let e = load(&mut c, &on, &path).unwrap_err().to_string();
    assert!(e.contains("modality_balance"), "{e}");
}

#[test]
fn input_statistics_travel_with_the_weights() {
    use magvlaq_model::head::InputNorm;
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let on = HeadConfig { standardise_inputs: true, ..cfg(1) };
    let mut a = MagVlaqHead::new(&on, &dev).unwrap();
    a.aerial_input = vec![InputNorm::identity(6, &dev)
        .with_stats(&[0.5, -1.0, 2.0, 0.0, 0.1, 3.0], &[2.0, 1.0, 0.5, 1.0, 1.0, 4.0])
        .unwrap()];
    let plain = MagVlaqHead::new(&on, &dev).unwrap();
    assert_ne!(aerial(&a, &dev), aerial(&plain, &dev), "the statistics change the descriptor");
    save(&a, &on, &path).unwrap();
    let mut b = MagVlaqHead::new(&HeadConfig { standardise_inputs: true, ..cfg(2) }, &dev).unwrap();
    load(&mut b, &on, &path).unwrap();
    assert_eq!(aerial(&a, &dev), aerial(&b, &dev), "loaded statistics give the same descriptor");
    assert!(!b.aerial_input[0].mean.is_require_grad(), "loaded statistics stay frozen");
}

/// A model whose head sits at `head`, as in [`magvlaq_model::magvlaq::MagVlaq`], so
/// its parameter paths are the saved model's.
#[derive(burn::module::Module, Debug)]
struct WithHead {
    head: MagVlaqHead,
}

/// `bytes` (a safetensors file) with each tensor name's prefix `from` replaced by `to`.
fn renamed(bytes: &[u8], from: &str, to: &str) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let header: serde_json::Map<String, serde_json::Value> = header
        .into_iter()
        .map(|(k, v)| (k.strip_prefix(from).map(|rest| format!("{to}{rest}")).unwrap_or(k), v))
        .collect();
    let mut text = serde_json::to_vec(&header).unwrap();
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// Checkpoints from before the aggregator enum (`head.vlaq.*`, `head.gem.*`) load
/// under today's names (`head.aggregator.Vlaq.*`, `head.aggregator.Gem.*`).
#[test]
fn a_checkpoint_with_the_old_aggregator_names_loads() {
    let dev = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    for (kind, old, new) in [
        (AggregatorKind::OdecVlaq, "head.vlaq.", "head.aggregator.Vlaq."),
        (AggregatorKind::Gem, "head.gem.", "head.aggregator.Gem."),
    ] {
        let config = |seed| HeadConfig { aggregator: kind, ..cfg(seed) };
        let path = dir.path().join(format!("{kind:?}.safetensors"));
        let a = WithHead { head: MagVlaqHead::new(&config(1), &dev).unwrap() };
        save(&a, &config(1), &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let old_bytes = renamed(&bytes, new, old);
        assert_ne!(old_bytes, bytes, "{kind:?}: the file names {new}*");
        std::fs::write(&path, &old_bytes).unwrap();
        let meta = meta_path(&path);
        let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
        json["weights_sha256"] = serde_json::Value::String(magvlaq_model::weights::import_onnx::sha256_hex(&old_bytes));
        std::fs::write(&meta, serde_json::to_vec(&json).unwrap()).unwrap();
        let mut b = WithHead { head: MagVlaqHead::new(&config(2), &dev).unwrap() };
        assert_ne!(aerial(&a.head, &dev), aerial(&b.head, &dev));
        load(&mut b, &config(1), &path).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
        assert_eq!(aerial(&a.head, &dev), aerial(&b.head, &dev), "{kind:?}");
    }
}
