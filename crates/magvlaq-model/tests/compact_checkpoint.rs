//! Compact checkpoints: the frozen tensors of a branch loaded from pretrained weights are
//! left out, with the file's sha256; loading rebuilds them from the weights cache and
//! gives the saved model back bit for bit. A checkpoint that needs the pretrained files
//! cannot be loaded without them, nor with another file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::store::ModuleSnapshot;
use burn::tensor::Device;
use magvlaq_model::checkpoint::{self, meta_path, save, save_trained, CHECKPOINT_FORMAT, FULL_CHECKPOINT_FORMAT};
use magvlaq_model::config::ModelConfig;
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_model::weights::fetch::get_weights_in;
use magvlaq_model::weights::import_onnx::sha256_file;
use magvlaq_model::ModelError;

/// The tiny preset with the shipped Utonia weights, its last stage trainable.
fn config() -> ModelConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml");
    ModelConfig::load(&path, &["lidar.weights=\"utonia-tiny-synth\"".into(), "lidar.adapt={ last_stages = 1 }".into()])
        .unwrap()
}

/// Every tensor of `m` by module path, as bytes.
fn tensors<M: ModuleSnapshot>(m: &M) -> BTreeMap<String, Vec<u8>> {
    m.collect(None, None, false).into_iter().map(|t| (t.name.clone(), t.to_bytes().unwrap().to_vec())).collect()
}

fn file_tensors(p: &Path) -> Vec<String> {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.names().into_iter().map(String::from).collect()
}

#[test]
fn a_compact_checkpoint_rebuilds_the_model_from_the_weights_cache() {
    // The model that trains: on an autodiff device, trainable parameters say so.
    let dev = Device::flex().autodiff();
    let cache = tempfile::tempdir().unwrap();
    let resolve = |name: &str| get_weights_in(name, cache.path(), None, &mut |_| {});
    let cfg = config();
    // Off it, nothing looks trainable: refused rather than leaving out a trainable block.
    let plain = MagVlaq::new(&cfg, Some(&resolve), &Device::flex()).unwrap();
    let probe = MagVlaq::pretrained_probe(&cfg, &resolve, &Device::flex()).unwrap().unwrap();
    assert!(matches!(plain.pretrained_parts(&probe, &cfg, &resolve), Err(ModelError::Input(_))));
    let a = MagVlaq::new(&cfg, Some(&resolve), &dev).unwrap();
    let probe = MagVlaq::pretrained_probe(&cfg, &resolve, &dev).unwrap().expect("a branch names weights");
    let parts = a.pretrained_parts(&probe, &cfg, &resolve).unwrap();
    assert_eq!(parts.len(), 1, "only the LiDAR branch names weights: {parts:?}");
    let part = &parts[0];
    assert_eq!(part.weights, "utonia-tiny-synth");
    assert_eq!(part.sha256, sha256_file(&resolve("utonia-tiny-synth").unwrap()).unwrap());
    assert!(part.tensors.iter().all(|t| t.starts_with("lidar.")), "{:?}", part.tensors);
    // The trainable last stage and the head are kept.
    let trainable: Vec<String> = magvlaq_model::params::param_paths(&a)
        .into_iter()
        .filter(|p| p.require_grad && p.path.starts_with("lidar."))
        .map(|p| p.path)
        .collect();
    assert!(!trainable.is_empty());
    assert!(trainable.iter().all(|t| !part.tensors.contains(t)), "a trainable tensor left out");

    let dir = tempfile::tempdir().unwrap();
    let (compact, full) = (dir.path().join("compact.safetensors"), dir.path().join("full.safetensors"));
    let meta = save_trained(&a, &cfg, &compact, &parts).unwrap();
    assert_eq!(meta.format, CHECKPOINT_FORMAT);
    assert_eq!(save(&a, &cfg, &full).unwrap().format, FULL_CHECKPOINT_FORMAT);
    let (in_compact, in_full) = (file_tensors(&compact), file_tensors(&full));
    assert_eq!(in_compact.len() + part.tensors.len(), in_full.len());
    assert!(part.tensors.iter().all(|t| !in_compact.contains(t)));
    let (size_c, size_f) = (std::fs::metadata(&compact).unwrap().len(), std::fs::metadata(&full).unwrap().len());
    assert!(size_c < size_f, "{size_c} vs {size_f} bytes");

    // Loaded with the cache: every tensor as saved (another seed's build is overwritten
    // where the checkpoint has the tensor and equal where it left it out).
    let b = MagVlaq::from_checkpoint(&cfg, &compact, Some(&resolve), &dev).unwrap();
    assert_eq!(tensors(&b), tensors(&a));
    // The full checkpoint needs no cache.
    let c = MagVlaq::from_checkpoint(&cfg, &full, None, &dev).unwrap();
    assert_eq!(tensors(&c), tensors(&a));

    // Without a resolver: refused, naming the weights (and the plain loader refuses too).
    match MagVlaq::from_checkpoint(&cfg, &compact, None, &dev) {
        Err(ModelError::NeedsPretrained { checkpoint, weights }) => {
            assert_eq!(checkpoint, compact);
            assert_eq!(weights, ["utonia-tiny-synth"]);
        }
        other => panic!("{:?}", other.err()),
    }
    let mut m = MagVlaq::new(&cfg, None, &dev).unwrap();
    assert!(matches!(checkpoint::load(&mut m, &cfg, &compact), Err(ModelError::NeedsPretrained { .. })));

    // Another file under the same name: refused, naming both digests.
    let other = dir.path().join("other.safetensors");
    let mut bytes = std::fs::read(resolve("utonia-tiny-synth").unwrap()).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&other, bytes).unwrap();
    let wrong = |_: &str| Ok(other.clone());
    match MagVlaq::from_checkpoint(&cfg, &compact, Some(&wrong), &dev) {
        Err(e @ ModelError::PretrainedMismatch { .. }) => {
            assert!(e.to_string().contains(&part.sha256) && e.to_string().contains("other.safetensors"), "{e}")
        }
        other => panic!("{:?}", other.err()),
    }
    // The metadata lists the parts (what a reader of model.json sees).
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(meta_path(&compact)).unwrap()).unwrap();
    assert_eq!(json["pretrained"][0]["weights"], "utonia-tiny-synth");
}

/// A frozen tensor that a build from the file does not reproduce (here: every one, the
/// model was built with random weights) is kept, not left out.
#[test]
fn tensors_the_file_does_not_reproduce_are_kept() {
    let dev = Device::flex().autodiff();
    let cache = tempfile::tempdir().unwrap();
    let resolve = |name: &str| get_weights_in(name, cache.path(), None, &mut |_| {});
    let cfg = config();
    let random = MagVlaq::new(&cfg, None, &dev).unwrap();
    let probe = MagVlaq::pretrained_probe(&cfg, &resolve, &dev).unwrap().expect("a branch names weights");
    let parts = random.pretrained_parts(&probe, &cfg, &resolve).unwrap();
    let left_out: usize = parts.iter().map(|p| p.tensors.len()).sum();
    // Computed buffers (the RoPE frequencies) are the same in every build; weights drawn
    // at random are not.
    let frozen = magvlaq_model::params::param_paths(&random)
        .into_iter()
        .filter(|p| !p.require_grad && p.path.starts_with("lidar."))
        .count();
    assert!(left_out < frozen / 2, "{left_out} of {frozen} frozen LiDAR tensors left out");
    let with_file = MagVlaq::new(&cfg, Some(&resolve), &dev).unwrap();
    let all: usize = with_file.pretrained_parts(&probe, &cfg, &resolve).unwrap().iter().map(|p| p.tensors.len()).sum();
    assert_eq!(all, frozen, "built from the file, every frozen LiDAR tensor is reproducible");
}
