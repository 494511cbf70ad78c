//! `magvlaq preprocess`: exactly what the model receives for one sample, as safetensors,
//! so a user can check a pipeline against another implementation.
//!
//! Tensors (row-major, little-endian):
//! - `ground.image` f32 `[1, 3, H, W]`: the camera image after the model's preprocessing
//!   (nuScenes-AG: the six cameras side by side, then resized); absent when the camera is
//!   dropped or the sample has none.
//! - `lidar.coord` f32 `[M, 3]`, `lidar.grid_coord` i32 `[M, 3]`, `lidar.feat` f32
//!   `[M, 9]` (scaled xyz, rgb, normal): Utonia's input after voxel sampling (rotated
//!   north-up first when the config says so); absent when the LiDAR is dropped.
//! - `aerial.<map>` f32 `[1, 3, H', W']` per map type (`aerial.satellite`,
//!   `aerial.roadmap`): the nearest tile of the split, preprocessed for the aerial branch.
//! - `query.utm` f64 `[2]`: the query's east / north (m).
//! - `tiles.positive` i64 `[P]`, `tiles.negative` i64 `[Q]`: rows of the split's tiles
//!   within the positive radius and beyond the negative radius (train: 10 m / 25 m; val
//!   and test: 25 m / 25 m), `tiles.positive_utm` f64 `[P, 2]`, `tiles.nearest` i64 `[1]`.
//!
//! The metadata key `magvlaq` holds JSON: the format, the query (sequence, frame, files),
//! the tile names, the radii and the nearest tile's distance, and the preprocessing.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use magvlaq_data::lidar::features::UTONIA_IN_CHANNELS;
use magvlaq_data::{Split, SplitView};
use magvlaq_model::burn::tensor::{Device, Tensor};
use magvlaq_model::embed::{cloud_of, load_ground_raw, tile_batch};
use magvlaq_train::RunConfig;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

/// The `format` field of the metadata.
pub const PREPROCESS_FORMAT: &str = "magvlaq-preprocess-v1";
/// The safetensors metadata key holding the JSON description.
pub const META_KEY: &str = "magvlaq";

/// Options of `magvlaq preprocess`.
#[derive(Args, Debug)]
pub struct PreprocessArgs {
    /// Model preset, or a run's config.toml (its preprocessing, LiDAR input and radii).
    #[arg(long)]
    pub config: PathBuf,
    /// Config overrides, key=value (repeatable).
    #[arg(long = "set")]
    pub set: Vec<String>,
    #[command(flatten)]
    pub source: super::SplitSource,
    /// The query's row in the split (0-based, in `inspect`'s order).
    #[arg(long)]
    pub index: usize,
    /// Drop a sensor as at test time: camera or lidar.
    #[arg(long)]
    pub drop: Option<String>,
    /// Output .safetensors.
    #[arg(long)]
    pub out: PathBuf,
}

/// One named tensor: dtype, shape, little-endian bytes.
struct Named {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl Named {
    fn f32(name: &str, shape: Vec<usize>, v: &[f32]) -> Self {
        Self { name: name.into(), dtype: Dtype::F32, shape, bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
    }
    fn f64(name: &str, shape: Vec<usize>, v: &[f64]) -> Self {
        Self { name: name.into(), dtype: Dtype::F64, shape, bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
    }
    fn i32(name: &str, shape: Vec<usize>, v: &[i32]) -> Self {
        Self { name: name.into(), dtype: Dtype::I32, shape, bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
    }
    fn i64(name: &str, v: &[usize]) -> Self {
        let bytes = v.iter().flat_map(|&x| (x as i64).to_le_bytes()).collect();
        Self { name: name.into(), dtype: Dtype::I64, shape: vec![v.len()], bytes }
    }
    fn tensor(name: &str, t: Tensor<4>) -> Result<Self> {
        let shape = t.dims().to_vec();
        let v =
            t.into_data().convert::<f32>().try_to_vec::<f32>().map_err(|e| anyhow::anyhow!("reading {name}: {e:?}"))?;
        Ok(Self::f32(name, shape, &v))
    }
}

/// The positive and negative radii of `split` (the trainer's: train 10 / 25 m; the
/// evaluation's 25 m for both elsewhere).
fn radii(cfg: &RunConfig, split: Split) -> (f64, f64) {
    match split {
        Split::Train => (cfg.train.positive_radius, cfg.train.negative_radius),
        _ => (cfg.train.negative_radius, cfg.train.negative_radius),
    }
}

/// Runs `magvlaq preprocess`.
pub fn run(a: &PreprocessArgs) -> Result<()> {
    let cfg = RunConfig::load(&a.config, &a.set).with_context(|| format!("reading {}", a.config.display()))?;
    let drop = super::eval::parse_drop(a.drop.as_deref())?;
    let view = a.source.open()?;
    if a.index >= view.queries.len() {
        bail!(
            "--index {}: the {} split of {} has {} queries (0..{})",
            a.index,
            a.source.split,
            a.source.root.display(),
            view.queries.len(),
            view.queries.len()
        );
    }
    let (tensors, meta) = sample_tensors(&cfg, &view, a.index, drop)?;
    let views = tensors
        .iter()
        .map(|t| TensorView::new(t.dtype, t.shape.clone(), &t.bytes).map(|v| (t.name.as_str(), v)))
        .collect::<std::result::Result<Vec<_>, _>>()
        .context("building the tensors")?;
    let bytes = safetensors::serialize(views, Some(HashMap::from([(META_KEY.to_string(), meta.to_string())])))
        .context("serialising the tensors")?;
    magvlaq_data::atomic::write_atomic(&a.out, &bytes).with_context(|| format!("writing {}", a.out.display()))?;
    let names: Vec<String> = tensors.iter().map(|t| format!("{} {:?}", t.name, t.shape)).collect();
    println!("{} -> {}\n  {}", meta["query"]["frame"].as_str().unwrap_or("?"), a.out.display(), names.join("\n  "));
    Ok(())
}

/// The tensors and the metadata of query `q` of `view` under `cfg`.
fn sample_tensors(
    cfg: &RunConfig,
    view: &SplitView,
    q: usize,
    drop: Option<magvlaq_model::embed::SensorDrop>,
) -> Result<(Vec<Named>, serde_json::Value)> {
    let device = Device::flex();
    cfg.model.check_cameras(view.kind)?;
    let ground_pre = cfg.model.image.preprocess();
    let aerial_pre = cfg.model.aerial.preprocess();
    let lidar_cfg = cfg.model.lidar.input_config(Default::default());
    let query = &view.queries[q];
    let raw = load_ground_raw(view, q, drop, Some(cfg.model.lidar.colours))
        .with_context(|| format!("reading query {q} ({})", query.frame))?;
    let mut out = Vec::new();
    if let Some(img) = &raw.image {
        out.push(Named::tensor("ground.image", ground_pre.image(img, &device)?)?);
    }
    if let Some(cloud) = cloud_of(&raw, &lidar_cfg)? {
        let m = cloud.len();
        out.push(Named::f32("lidar.coord", vec![m, 3], &cloud.coord.concat()));
        out.push(Named::i32("lidar.grid_coord", vec![m, 3], &cloud.grid.concat()));
        out.push(Named::f32("lidar.feat", vec![m, UTONIA_IN_CHANNELS], &cloud.feat.concat()));
    }
    // The trainer's geometry: one radius index over the tiles, per UTM zone.
    let utm: Vec<[f64; 2]> = view.tiles.iter().map(|t| t.utm).collect();
    let zones: Vec<_> = view.tiles.iter().map(|t| t.zone).collect();
    let index = magvlaq_geo::RadiusIndex::new_zoned(&utm, &zones).context("indexing the tile positions")?;
    let Some(nearest) = index.nearest(query.utm, Some(query.zone)) else {
        bail!("the split has no tile in query {}'s UTM zone", query.frame);
    };
    let (nearest, nearest_m) = (nearest.row, nearest.distance_m);
    for (map, t) in view.maps.types().iter().zip(tile_batch(view, &[nearest], &aerial_pre, &device)?) {
        out.push(Named::tensor(&format!("aerial.{}", map.suffix()), t)?);
    }
    let (pos_r, neg_r) = radii(cfg, view.split);
    let rows = |r: f64| -> Result<Vec<usize>> {
        Ok(index
            .within(query.utm, Some(query.zone), r)
            .context("tiles near the query")?
            .iter()
            .map(|n| n.row)
            .collect())
    };
    let positives = rows(pos_r)?;
    // Everything beyond the negative radius (or in another zone) is a negative.
    let near: std::collections::HashSet<usize> = rows(neg_r)?.into_iter().collect();
    let negatives: Vec<usize> = (0..view.tiles.len()).filter(|i| !near.contains(i)).collect();
    out.push(Named::f64("query.utm", vec![2], &query.utm));
    out.push(Named::i64("tiles.positive", &positives));
    let pos_utm: Vec<f64> = positives.iter().flat_map(|&i| view.tiles[i].utm).collect();
    out.push(Named::f64("tiles.positive_utm", vec![positives.len(), 2], &pos_utm));
    out.push(Named::i64("tiles.negative", &negatives));
    out.push(Named::i64("tiles.nearest", &[nearest]));
    let meta = serde_json::json!({
        "format": PREPROCESS_FORMAT,
        "dataset": view.kind,
        "split": view.split.to_string(),
        "drop": drop,
        "query": {
            "index": q, "sequence": query.sequence, "frame": query.frame,
            "images": query.images, "lidar": query.lidar,
        },
        "nearest_tile": {
            "index": nearest, "name": view.tiles[nearest].name, "distance_m": nearest_m,
            "images": view.tiles[nearest].images.iter().map(|(_, p)| p).collect::<Vec<_>>(),
        },
        "positive_tiles": positives.iter().map(|&i| &view.tiles[i].name).collect::<Vec<_>>(),
        "positive_radius_m": pos_r,
        "negative_radius_m": neg_r,
        "ground_preprocess": format!("{ground_pre:?}"),
        "aerial_preprocess": format!("{aerial_pre:?}"),
        "lidar_input": format!("{lidar_cfg:?}"),
        "maps": view.maps.types().iter().map(|m| m.suffix()).collect::<Vec<_>>(),
    });
    Ok((out, meta))
}
