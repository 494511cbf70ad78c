//! One module per subcommand.

pub mod demo;
pub mod demo_ablations;
pub mod demo_baseline;
pub mod demo_job;
pub mod demo_records;
pub mod demo_reuse;
pub mod demo_table;
pub mod demo_unseen;
pub mod doctor;
pub mod embed;
pub mod eval;
pub mod index;
pub mod inspect;
pub mod localize;
pub mod preprocess;
pub mod serve;
pub mod synth;
pub mod train;
pub mod weights;
pub mod weights_fetch;

/// `--frozen-precision`, shared by the commands that run a trained model (eval, index
/// build, localize, serve).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct PrecisionArgs {
    /// The frozen encoders' dense-layer arithmetic: f32 or bf16 (operands rounded to
    /// bfloat16, sums in f32; about 2x faster where the CPU has AVX512-BF16, see
    /// `magvlaq doctor`). Default: the model config's (f32 unless trained otherwise).
    #[arg(long, value_name = "f32|bf16")]
    pub frozen_precision: Option<magvlaq_model::encoders::FrozenPrecision>,
}

impl PrecisionArgs {
    /// The model with the asked precision applied (unchanged without the option).
    pub fn apply(&self, model: magvlaq_localize::TrainedModel) -> magvlaq_localize::TrainedModel {
        match self.frozen_precision {
            Some(p) => model.with_frozen_precision(p),
            None => model,
        }
    }
}

/// The split options shared by `inspect` and `train` (the reference split by default).
#[derive(clap::Args, Debug, Clone)]
pub struct SplitArgs {
    /// Fraction of each sequence that is training (the rest is test).
    #[arg(long, default_value_t = magvlaq_data::split::DEFAULT_TRAIN_RATIO)]
    pub train_ratio: f64,
    /// Training keeps every n-th query and tile.
    #[arg(long, default_value_t = magvlaq_data::split::DEFAULT_TRAIN_DOWNSAMPLE)]
    pub train_downsample: usize,
    /// Fraction of each training part (from its end) used for validation.
    #[arg(long, default_value_t = magvlaq_data::split::DEFAULT_VAL_FRACTION)]
    pub val_fraction: f64,
    #[command(flatten)]
    pub sequences: SequenceArgs,
}

/// Which KITTI360-AG sequences a command reads: every command that opens a dataset root
/// takes these flags.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SequenceArgs {
    /// KITTI360-AG sequences to read (e.g. 0000,0003); default: the paper's seven
    /// (0000, 0003-0007, 0010) among those found, as the official code reads.
    #[arg(long, value_delimiter = ',')]
    pub sequences: Vec<String>,
    /// Read every KITTI360-AG sequence found, not only the paper's seven.
    #[arg(long, conflicts_with = "sequences")]
    pub all_sequences: bool,
}

impl SequenceArgs {
    /// The KITTI reader's options with this choice (camera and point format: defaults).
    pub fn kitti(&self) -> magvlaq_data::kitti360::KittiOptions {
        magvlaq_data::kitti360::KittiOptions {
            sequences: self.sequences.clone(),
            all_sequences: self.all_sequences,
            ..Default::default()
        }
    }
}

/// One split of a dataset root, as the commands that read a split name it.
#[derive(clap::Args, Debug, Clone)]
pub struct SplitSource {
    /// Dataset layout: kitti360-ag or nuscenes-ag.
    #[arg(long)]
    pub dataset: magvlaq_data::DatasetKind,
    /// Dataset root folder.
    #[arg(long)]
    pub root: std::path::PathBuf,
    #[arg(long, default_value = "test")]
    pub split: magvlaq_data::Split,
    /// Map types: satellite, roadmap or both.
    #[arg(long, default_value = "satellite")]
    pub maps: magvlaq_data::MapSelection,
    #[command(flatten)]
    pub sequences: SequenceArgs,
}

impl SplitSource {
    /// Opens the split (an empty one is an error), warning about left-out sequences.
    pub fn open(&self) -> anyhow::Result<magvlaq_data::SplitView> {
        let cfg = magvlaq_data::DatasetConfig { maps: self.maps, kitti: self.sequences.kitti(), ..Default::default() };
        open_split(self.dataset, &self.root, self.split, &cfg, false)
    }
}

/// Opens one split of `root` (an empty one only with `allow_empty`), naming the split and
/// root on failure, and warns once per root about sequences the choice leaves out.
pub fn open_split(
    kind: magvlaq_data::DatasetKind,
    root: &std::path::Path,
    split: magvlaq_data::Split,
    cfg: &magvlaq_data::DatasetConfig,
    allow_empty: bool,
) -> anyhow::Result<magvlaq_data::SplitView> {
    use anyhow::Context;
    let view = if allow_empty {
        magvlaq_data::SplitView::open_allow_empty(kind, root, split, cfg)
    } else {
        magvlaq_data::SplitView::open(kind, root, split, cfg)
    }
    .with_context(|| format!("opening the {split} split of {}", root.display()))?;
    magvlaq_train::data::warn_skipped(&view);
    Ok(view)
}

/// Caches of the frozen encoders' outputs for `cfg`: on disk under `dir` when one is
/// given (`--feature-cache`), else in memory.
pub fn feature_caches(
    cfg: &magvlaq_model::config::ModelConfig,
    dir: Option<&std::path::Path>,
) -> anyhow::Result<magvlaq_model::magvlaq::BranchCaches> {
    use anyhow::Context;
    match dir {
        Some(d) => magvlaq_model::magvlaq::BranchCaches::on_disk(cfg, d)
            .with_context(|| format!("opening the feature cache {}", d.display())),
        None => Ok(magvlaq_model::magvlaq::BranchCaches::in_memory(cfg)),
    }
}

impl SplitArgs {
    /// The split these flags describe.
    pub fn config(&self) -> magvlaq_data::SplitConfig {
        magvlaq_data::SplitConfig {
            train_ratio: self.train_ratio,
            train_downsample: self.train_downsample,
            val_fraction: self.val_fraction,
            ..Default::default()
        }
    }
}
