//! Every random weight is drawn from the model's seed, never from burn's process-wide
//! generator: two models built at the same time on two threads with the same seed are
//! equal parameter for parameter (random DINOv2 and Utonia, BoQ, LoRA, both adapters), and
//! another seed changes every one of those parts.

use std::path::PathBuf;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use magvlaq_model::config::ModelConfig;
use magvlaq_model::magvlaq::MagVlaq;

/// Every float parameter's values, in visiting order.
struct Values(Vec<Vec<f32>>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
    }
}

fn values<M: Module>(m: &M) -> Vec<Vec<f32>> {
    let mut v = Values(Vec::new());
    m.visit(&mut v);
    v.0
}

fn config(seed: u64, extra: &[&str]) -> ModelConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml");
    let mut o: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    o.push(format!("head.seed={seed}"));
    ModelConfig::load(&path, &o).unwrap()
}

fn build(cfg: &ModelConfig) -> MagVlaq {
    MagVlaq::new(cfg, None, &Device::flex()).unwrap()
}

/// The same config built on two threads at once gives the same parameters.
fn same_on_two_threads(cfg: &ModelConfig) -> Vec<Vec<f32>> {
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| values(&build(cfg)));
        let b = s.spawn(|| values(&build(cfg)));
        (a.join().unwrap(), b.join().unwrap())
    });
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "parameter {i} differs between two builds of one seed");
    }
    a
}

/// Fewer values than this, varying but fixed by the config: Utonia's RoPE frequencies.
const CONSTANT_TABLE: usize = 16;

/// Parameters drawn at random: those whose values vary, not LayerNorm's constant ones,
/// zero-initialised ones or short fixed tables.
fn random_parts(v: &[Vec<f32>]) -> Vec<usize> {
    (0..v.len()).filter(|&i| v[i].len() >= CONSTANT_TABLE && v[i].iter().any(|x| *x != v[i][0])).collect()
}

#[test]
fn one_seed_one_model_across_threads_and_another_seed_another() {
    let cases: [&[&str]; 4] = [
        &[],
        &["head.aggregator=\"boq\"", "head.modality_balance=false"],
        &["image.adapt={ Lora = { rank = 4, alpha = 8.0, blocks = [10, 11] } }"],
        &[
            "image.adapt={ Adapter = { kind = \"MultiConv\", bottleneck = 8, blocks = [11] } }",
            "aerial.adapt={ Adapter = { kind = \"Mlp\", bottleneck = 8, blocks = [11] } }",
        ],
    ];
    for extra in cases {
        let a = same_on_two_threads(&config(3, extra));
        let b = values(&build(&config(4, extra)));
        assert_eq!(a.len(), b.len());
        let random = random_parts(&a);
        assert!(random.len() > a.len() / 3, "{extra:?}: {} of {} parameters random", random.len(), a.len());
        for i in random {
            assert_ne!(a[i], b[i], "{extra:?}: parameter {i} ignores the seed");
        }
    }
}
