//! Building an aerial index: every tile embedded once by the aerial branch, written with
//! its metadata (`magvlaq index build`), or appended to an existing index.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magvlaq_data::imageio::read_rgb;
use magvlaq_data::tiles::parse_tile_name;
use magvlaq_data::{MapSelection, MapType, SplitView};
use magvlaq_geo::UtmZone;
use magvlaq_io::FileError;
use magvlaq_retrieval::hnsw::HnswParams;
use magvlaq_retrieval::index::{Dtype, HnswPolicy, Index, IndexSpec, TileMeta};

use super::model::TrainedModel;
use crate::error::{Error, Result};

/// Image extensions a tile folder may hold.
const TILE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// One tile to embed: where it is and its image per map type.
#[derive(Debug, Clone, PartialEq)]
pub struct TileInput {
    pub meta: TileMeta,
    /// In the model's map-type order.
    pub images: Vec<PathBuf>,
}

/// The tiles of a dataset split (ids `sequence/name`).
pub fn tiles_of_view(view: &SplitView) -> Vec<TileInput> {
    view.tiles
        .iter()
        .map(|t| TileInput {
            meta: TileMeta {
                id: format!("{}/{}", t.sequence, t.name),
                east: t.utm[0],
                north: t.utm[1],
                zone: t.zone,
                lat: t.lat,
                lon: t.lon,
                map_types: t.images.iter().map(|(m, _)| m.suffix().to_string()).collect(),
                sources: t.images.iter().map(|(_, p)| p.display().to_string()).collect(),
            },
            images: t.images.iter().map(|(_, p)| p.clone()).collect(),
        })
        .collect()
}

/// The folder of one map type inside a tile folder: `DIR/<type>/` (e.g.
/// `DIR/satellite/`), or `DIR` itself when one map type is asked for and it has no
/// such sub-folder.
fn type_folder(dir: &Path, map: MapType, types: usize) -> Result<PathBuf> {
    let sub = dir.join(map.suffix());
    if sub.is_dir() {
        Ok(sub)
    } else if types == 1 {
        Ok(dir.to_path_buf())
    } else {
        Err(Error::Invalid(format!("{}: no {} folder (needed for --maps both)", dir.display(), map.suffix())))
    }
}

/// The tiles of a folder of `<id>@<east>@<north>@<lat>@<lon>.png` images, one
/// sub-folder per map type (see [`type_folder`]). Every tile must exist in every map
/// type; names that do not parse, or whose east/north and lat/lon disagree, are errors
/// naming the file.
pub fn tiles_of_folder(dir: &Path, maps: MapSelection) -> Result<Vec<TileInput>> {
    if !dir.is_dir() {
        return Err(Error::Invalid(format!("tile folder {} does not exist", dir.display())));
    }
    let types = maps.types();
    let mut by_name: BTreeMap<String, Vec<Option<PathBuf>>> = BTreeMap::new();
    for (k, &map) in types.iter().enumerate() {
        let folder = type_folder(dir, map, types.len())?;
        let entries = std::fs::read_dir(&folder).map_err(|e| FileError::io(&folder, e))?;
        for entry in entries {
            let path = entry.map_err(|e| FileError::io(&folder, e))?.path();
            let is_image = path
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| TILE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
            if !path.is_file() || !is_image {
                continue;
            }
            let Some(stem) = path.file_stem().and_then(|s| s.to_str()).map(str::to_string) else {
                return Err(Error::Invalid(format!("{}: file name is not UTF-8", path.display())));
            };
            by_name.entry(stem).or_insert_with(|| vec![None; types.len()])[k] = Some(path);
        }
    }
    if by_name.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no tile images (*.png, *.jpg) named <id>@<east>@<north>@<lat>@<lon>",
            dir.display()
        )));
    }
    let mut out = Vec::with_capacity(by_name.len());
    for (stem, paths) in by_name {
        let mut images = Vec::with_capacity(types.len());
        for (k, p) in paths.into_iter().enumerate() {
            match p {
                Some(p) => images.push(p),
                None => {
                    return Err(Error::Invalid(format!(
                        "tile {stem}: no {} image (every tile needs one per map type)",
                        types[k].suffix()
                    )))
                }
            }
        }
        let first = &images[0];
        let name = parse_tile_name(first, None)?;
        let zone =
            UtmZone::for_latlon(name.lat, name.lon).map_err(|e| Error::Invalid(format!("{}: {e}", first.display())))?;
        // Checks that east/north are in that zone and agree with lat/lon.
        parse_tile_name(first, Some(zone))?;
        out.push(TileInput {
            meta: TileMeta {
                id: stem,
                east: name.east,
                north: name.north,
                zone,
                lat: name.lat,
                lon: name.lon,
                map_types: types.iter().map(|m| m.suffix().to_string()).collect(),
                sources: images.iter().map(|p| p.display().to_string()).collect(),
            },
            images,
        });
    }
    Ok(out)
}

/// How an index is built.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub dtype: Dtype,
    pub hnsw: HnswPolicy,
    pub hnsw_params: HnswParams,
    /// Tiles per forward pass.
    pub batch: usize,
    /// Add to the index already at the output (same model) instead of creating one.
    pub append: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self { dtype: Dtype::F32, hnsw: HnswPolicy::Auto, hnsw_params: HnswParams::default(), batch: 8, append: false }
    }
}

/// Progress of a build: `(stage, done, total)`; stages "embed" then "index".
pub type BuildProgress<'a> = &'a (dyn Fn(&str, usize, usize) + Sync);

/// Aerial descriptors `[n, D]` of `tiles`, in order.
pub fn embed_tiles(
    model: &TrainedModel,
    tiles: &[TileInput],
    batch: usize,
    progress: BuildProgress<'_>,
) -> Result<Vec<f32>> {
    if batch == 0 {
        return Err(Error::Invalid("batch must be at least 1".into()));
    }
    let cfg = &model.config;
    if let Some(t) = tiles.iter().find(|t| t.images.len() != cfg.head.map_types) {
        return Err(Error::Invalid(format!(
            "tile {}: {} map type(s) given, the model fuses {} (choose --maps accordingly)",
            t.meta.id,
            t.images.len(),
            cfg.head.map_types
        )));
    }
    let pre = cfg.aerial.preprocess();
    let mut out = Vec::with_capacity(tiles.len() * cfg.head.descriptor_dim);
    let mut done = 0;
    progress("embed", 0, tiles.len());
    for chunk in tiles.chunks(batch) {
        let mut tensors = Vec::with_capacity(cfg.head.map_types);
        for k in 0..cfg.head.map_types {
            let images = chunk.iter().map(|t| read_rgb(&t.images[k])).collect::<magvlaq_data::Result<Vec<_>>>()?;
            tensors.push(pre.batch(&images, &model.device)?);
        }
        let desc = model.model.aerial(&tensors)?;
        let rows = desc.into_data().try_to_vec::<f32>().map_err(|e| Error::Invalid(format!("readback: {e:?}")))?;
        out.extend(rows);
        done += chunk.len();
        progress("embed", done, tiles.len());
    }
    Ok(out)
}

/// Embeds `tiles` and writes them to the index at `out` (created, or appended to with
/// `opts.append`); returns the index.
pub fn build_index(
    model: &TrainedModel,
    tiles: Vec<TileInput>,
    out: &Path,
    opts: &BuildOptions,
    progress: BuildProgress<'_>,
) -> Result<Index> {
    if tiles.is_empty() {
        return Err(Error::Invalid("no tiles to index".into()));
    }
    let map_types = tiles[0].meta.map_types.clone();
    // Refuse before the (long) embedding what the index would refuse after it.
    let existing = if opts.append {
        let mut index = Index::open(out)?;
        index.require_model(&model.stamp.hash)?;
        if index.schema().map_types != map_types {
            return Err(Error::Invalid(format!(
                "index {} holds {:?} tiles, these are {:?}",
                out.display(),
                index.schema().map_types,
                map_types
            )));
        }
        if let Some(t) = tiles.iter().find(|t| index.row_of(&t.meta.id).is_some()) {
            return Err(Error::Invalid(format!("tile {} is already in the index {}", t.meta.id, out.display())));
        }
        index.set_hnsw_policy(opts.hnsw, Some(opts.hnsw_params.clone()));
        Some(index)
    } else {
        if out.join(magvlaq_retrieval::index::SCHEMA_FILE).exists() {
            return Err(Error::Invalid(format!(
                "{} already holds an index: pass --append to add tiles to it, or choose another --out",
                out.display()
            )));
        }
        None
    };
    let rows = embed_tiles(model, &tiles, opts.batch, progress)?;
    let metas: Vec<TileMeta> = tiles.into_iter().map(|t| t.meta).collect();
    let index_progress = |done: usize, total: usize| progress("index", done, total);
    let index = match existing {
        Some(mut index) => {
            index.append(&rows, metas, &index_progress)?;
            index
        }
        None => Index::create(
            out,
            IndexSpec {
                dim: model.config.head.descriptor_dim,
                dtype: opts.dtype,
                model: model.stamp.clone(),
                map_types,
                hnsw: opts.hnsw,
                hnsw_params: opts.hnsw_params.clone(),
            },
            &rows,
            metas,
            &index_progress,
        )?,
    };
    Ok(index)
}
