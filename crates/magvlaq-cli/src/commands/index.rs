//! `magvlaq index build|stats`: embed an aerial database once, inspect it.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::{bail, Context, Result};
use magvlaq_data::{DatasetConfig, DatasetKind, MapSelection, Split};
use magvlaq_localize::build::{build_index, tiles_of_folder, tiles_of_view, BuildOptions};
use magvlaq_localize::TrainedModel;
use magvlaq_model::burn::tensor::Device;
use magvlaq_retrieval::hnsw::HnswParams;
use magvlaq_retrieval::index::{Dtype, HnswPolicy, Index, StatsOptions};

use crate::ui::Ui;

/// Index subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum IndexCommand {
    /// Embed aerial tiles with a checkpoint's aerial branch into an index folder.
    Build(BuildArgs),
    /// Rows, size, extent, and the HNSW graph's recall@10 against exact search.
    Stats(StatsArgs),
}

/// Options of `magvlaq index build`.
#[derive(clap::Args, Debug)]
pub struct BuildArgs {
    /// Trained model: a run folder (its best/ model) or a model.safetensors.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A folder of <id>@<east>@<north>@<lat>@<lon>.png tiles (a sub-folder per map type:
    /// satellite/, roadmap/; or the images directly for one map type).
    #[arg(long, conflicts_with_all = ["dataset", "root"])]
    pub tiles: Option<PathBuf>,
    /// Dataset layout whose split's tiles are indexed (with --root).
    #[arg(long, requires = "root")]
    pub dataset: Option<DatasetKind>,
    #[arg(long)]
    pub root: Option<PathBuf>,
    #[arg(long, default_value = "test")]
    pub split: Split,
    #[arg(long, default_value = "satellite")]
    pub maps: MapSelection,
    #[command(flatten)]
    pub sequences: super::SequenceArgs,
    /// Index folder to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Add the tiles to the index at --out (same checkpoint) instead of creating one.
    #[arg(long)]
    pub append: bool,
    /// Store descriptors as half precision (half the size; search converts on the fly).
    #[arg(long, conflicts_with = "int8")]
    pub f16: bool,
    /// Store descriptors as int8 with one scale per row (a quarter of the size; search
    /// converts on the fly; recall@10 against f32 in the README).
    #[arg(long)]
    pub int8: bool,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
    /// HNSW graph: auto (from 50,000 rows), always or never.
    #[arg(long, default_value = "auto")]
    pub hnsw: String,
    /// HNSW connectivity M.
    #[arg(long)]
    pub hnsw_m: Option<usize>,
    /// HNSW construction breadth.
    #[arg(long)]
    pub hnsw_ef_construction: Option<usize>,
    /// HNSW default search breadth.
    #[arg(long)]
    pub hnsw_ef: Option<usize>,
    /// Tiles per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
}

/// Options of `magvlaq index stats`.
#[derive(clap::Args, Debug)]
pub struct StatsArgs {
    #[arg(long)]
    pub index: PathBuf,
    /// Probe queries for the recall of the approximate search.
    #[arg(long, default_value_t = 200)]
    pub queries: usize,
    /// HNSW search breadth to probe (default: the index's).
    #[arg(long)]
    pub ef: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Parses `--hnsw`.
pub fn parse_policy(s: &str) -> Result<HnswPolicy> {
    Ok(match s {
        "auto" => HnswPolicy::Auto,
        "always" => HnswPolicy::Always,
        "never" => HnswPolicy::Never,
        other => bail!("--hnsw {other:?}: auto, always or never"),
    })
}

/// Runs an index subcommand.
pub fn run(cmd: &IndexCommand) -> Result<()> {
    match cmd {
        IndexCommand::Build(a) => build(a),
        IndexCommand::Stats(a) => stats(a),
    }
}

fn build(a: &BuildArgs) -> Result<()> {
    let mut params = HnswParams::default();
    if let Some(m) = a.hnsw_m {
        params.connectivity = m;
    }
    if let Some(e) = a.hnsw_ef_construction {
        params.expansion_add = e;
    }
    if let Some(e) = a.hnsw_ef {
        params.expansion_search = e;
    }
    let opts = BuildOptions {
        dtype: match (a.f16, a.int8) {
            (true, _) => Dtype::F16,
            (_, true) => Dtype::I8,
            _ => Dtype::F32,
        },
        hnsw: parse_policy(&a.hnsw)?,
        hnsw_params: params,
        batch: a.batch,
        append: a.append,
    };
    let tiles = match (&a.tiles, a.dataset, &a.root) {
        (Some(dir), _, _) => {
            tiles_of_folder(dir, a.maps).with_context(|| format!("reading tiles from {}", dir.display()))?
        }
        (None, Some(kind), Some(root)) => {
            let cfg = DatasetConfig { maps: a.maps, kitti: a.sequences.kitti(), ..Default::default() };
            let view = super::open_split(kind, root, a.split, &cfg, true)?;
            tiles_of_view(&view)
        }
        _ => bail!("give the tiles: --tiles DIR, or --dataset D --root R [--split S]"),
    };
    let model = TrainedModel::load(&a.checkpoint, Some(&super::embed::resolve_weights), &Device::flex())
        .with_context(|| format!("loading the checkpoint {}", a.checkpoint.display()))?;
    let model = a.precision.apply(model);
    let ui = Ui::detect(false);
    let phase = ui.phase("index", tiles.len() as u64);
    let stage = Mutex::new(String::new());
    let progress = |name: &str, done: usize, total: usize| {
        let mut s = stage.lock().unwrap_or_else(|p| p.into_inner());
        if *s != name {
            *s = name.to_string();
            phase.note(name);
        }
        phase.set(done as u64, total as u64);
    };
    let index = build_index(&model, tiles, &a.out, &opts, &progress)
        .with_context(|| format!("building the index {}", a.out.display()))?;
    phase.finish(&format!("{} rows", index.len()));
    let s = index.schema();
    println!(
        "{} {} rows of dimension {} ({:?}{}) -> {}",
        if a.append { "index now holds" } else { "indexed" },
        s.rows,
        s.dim,
        s.dtype,
        if index.has_hnsw() { ", with HNSW" } else { "" },
        a.out.display()
    );
    Ok(())
}

fn stats(a: &StatsArgs) -> Result<()> {
    let index = Index::open(&a.index).with_context(|| format!("opening the index {}", a.index.display()))?;
    let st = index
        .stats(&StatsOptions { queries: a.queries, seed: a.seed, ef: a.ef, ..Default::default() })
        .context("probing the index")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&st)?);
        return Ok(());
    }
    println!("index        {}", a.index.display());
    println!("rows         {}", st.rows);
    println!("dim          {} ({:?})", st.dim, st.dtype);
    println!("maps         {}", st.map_types.join(", "));
    println!("generation   {}", st.generation);
    println!("model        {}", st.model_hash);
    println!("on disk      {:.1} MiB", st.bytes_on_disk as f64 / (1 << 20) as f64);
    if let Some(e) = st.extent {
        println!(
            "extent       E {:.1}..{:.1}, N {:.1}..{:.1} ({:.0} x {:.0} m)",
            e[0],
            e[2],
            e[1],
            e[3],
            e[2] - e[0],
            e[3] - e[1]
        );
    }
    match &st.approx {
        Some(ap) => {
            println!(
                "hnsw         M {}, ef_construction {}, ef {}",
                ap.params.connectivity,
                ap.params.expansion_add,
                ap.ef.unwrap_or(ap.params.expansion_search)
            );
            println!("recall@10    {:.4} against exact ({} probe queries)", ap.recall_at_10, ap.queries);
            println!(
                "latency      exact {:.3} ms/query, hnsw {:.3} ms/query",
                ap.exact_ms_per_query, ap.hnsw_ms_per_query
            );
        }
        None => println!("hnsw         none (exact search)"),
    }
    Ok(())
}
