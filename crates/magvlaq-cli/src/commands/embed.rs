//! `magvlaq embed`: descriptors of a dataset split (ground or aerial side) as `.npy`, with
//! ids, UTM positions and zones in a JSON file beside it, so any tool can evaluate them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use magvlaq_data::{DatasetKind, Split};
use magvlaq_model::burn::tensor::Device;
use magvlaq_model::config::ModelConfig;
use magvlaq_model::embed::{embed_split, EmbedOptions, Side};
use magvlaq_model::magvlaq::MagVlaq;
use serde::Serialize;

use crate::ui::Ui;

/// Options of `magvlaq embed`.
#[derive(Args, Debug)]
pub struct EmbedArgs {
    /// Model preset (TOML), e.g. configs/demo.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Override config keys: --set head.vlaq.dropout=0.1 (repeatable).
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// Trained weights: model.safetensors (with model.json beside it), a run folder (its
    /// best model) or a folder holding model.safetensors. Without one the
    /// encoders use the pretrained weights the config names and the head is untrained.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[command(flatten)]
    pub source: super::SplitSource,
    /// ground (queries) or aerial (tiles).
    #[arg(long)]
    pub side: String,
    /// Drop a sensor at test time: camera or lidar.
    #[arg(long)]
    pub drop: Option<String>,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Output .npy ([N, D] float32); ids go to the same name with .ids.json.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Serialize)]
struct Rows<'a> {
    side: Side,
    split: Split,
    dataset: DatasetKind,
    ids: &'a [String],
    utm: &'a [[f64; 2]],
    zones: &'a [magvlaq_geo::UtmZone],
}

/// The JSON path beside a descriptor file.
pub fn ids_path(npy: &Path) -> PathBuf {
    npy.with_extension("ids.json")
}

/// Resolves a config's `weights` entry: a name `magvlaq weights get` knows, or a path.
///
/// Each weight is reported once per process (its first resolution's lines: found,
/// verified, converted or up to date): a demo resolves the same weights for every model
/// it builds, and thirty "up to date" lines said nothing new.
pub fn resolve_weights(name: &str) -> magvlaq_model::Result<PathBuf> {
    static RESOLVED: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let first = !RESOLVED.lock().is_ok_and(|r| r.iter().any(|n| n == name));
    let path = super::weights_fetch::fetch_or_path(name, &mut |line| {
        if first {
            tracing::info!("{line}");
        }
    })?;
    if let Ok(mut r) = RESOLVED.lock() {
        if !r.iter().any(|n| n == name) {
            r.push(name.to_string());
        }
    }
    Ok(path)
}

/// Loads a model as configured, with a checkpoint when given.
pub fn load_model(cfg: &ModelConfig, checkpoint: Option<&Path>, device: &Device) -> Result<MagVlaq> {
    match checkpoint {
        Some(k) => {
            let weights = magvlaq_model::checkpoint::resolve(k)?;
            MagVlaq::from_checkpoint(cfg, &weights, Some(&resolve_weights), device)
                .with_context(|| format!("loading the checkpoint {}", weights.display()))
        }
        None => {
            tracing::warn!("no --checkpoint: the head is untrained (random); descriptors are a baseline only");
            MagVlaq::new(cfg, Some(&resolve_weights), device).context("building the model")
        }
    }
}

/// Runs `magvlaq embed`.
pub fn run(args: &EmbedArgs) -> Result<()> {
    let cfg =
        ModelConfig::load(&args.config, &args.set).with_context(|| format!("reading {}", args.config.display()))?;
    let side = match args.side.as_str() {
        "ground" => Side::Ground,
        "aerial" => Side::Aerial,
        other => anyhow::bail!("--side {other:?}: ground or aerial"),
    };
    let drop = super::eval::parse_drop(args.drop.as_deref())?;
    let view = args.source.open()?;
    let device = Device::flex();
    let model = load_model(&cfg, args.checkpoint.as_deref(), &device)?;
    let n = if side == Side::Ground { view.queries.len() } else { view.tiles.len() };
    let ui = Ui::detect(false);
    let phase = ui.phase(&format!("embed {}", args.side), n as u64);
    let opts = EmbedOptions { batch: args.batch, drop, ..Default::default() };
    let emb = embed_split(&model, &cfg, &view, side, &opts, &device, &|done, _| phase.set(done as u64, n as u64))
        .context("embedding the split")?;
    phase.finish(&format!("{} descriptors", emb.ids.len()));
    magvlaq_retrieval::npy::write_npy(&args.out, &emb.data, emb.ids.len(), emb.dim)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let rows = Rows {
        side,
        split: args.source.split,
        dataset: args.source.dataset,
        ids: &emb.ids,
        utm: &emb.utm,
        zones: &emb.zones,
    };
    let ids = ids_path(&args.out);
    magvlaq_data::atomic::write_atomic(&ids, &serde_json::to_vec_pretty(&rows)?)
        .with_context(|| format!("writing {}", ids.display()))?;
    println!("{} descriptors of dimension {} -> {} (+ {})", emb.ids.len(), emb.dim, args.out.display(), ids.display());
    Ok(())
}
