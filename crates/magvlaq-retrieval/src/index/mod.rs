//! The on-disk aerial index: descriptors of a fleet's aerial tiles, embedded once by the
//! aerial branch and searched by every ground query.
//!
//! ```text
//! INDEX/
//!   schema.json                 format, dim, metric, dtype, rows, model stamp, the files
//!                               of the current generation with sizes and sha256
//!   descriptors-000001.f32      [rows, dim] little-endian values (or .f16)
//!   tiles-000001.jsonl          one TileMeta per row
//!   hnsw-000001.usearch         the HNSW graph, when built
//! ```
//!
//! Writes are atomic at the level of the whole index: a build or an append writes the
//! next generation's files (each atomically), then replaces `schema.json` (the commit
//! point), then removes the previous generation's files. A crash at any point leaves the
//! old index or the new one, never a mix. Opening verifies every file's size and sha256
//! and the consistency of rows, tiles and graph, so damaged, truncated or mismatched
//! files are refused with the file and the reason.
//!
//! Writers lock the index (`writer.lock`, an OS file lock that a crash releases) for the
//! whole commit, and commit only if `schema.json` still holds the generation they opened:
//! a second writer waits for the first, then gets [`RetrievalError::IndexChanged`]
//! instead of committing over its rows. Readers take no lock: one that races a commit
//! (whose old generation's files are removed) opens the new generation instead.

mod files;
pub mod schema;
mod stats;
pub mod tiles;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub use files::{sha256_hex, Values};
pub use schema::{
    Dtype, FileEntry, HnswEntry, IndexFiles, ModelStamp, Schema, INDEX_FORMAT, INDEX_VERSION, SCHEMA_FILE,
};
use serde::{Deserialize, Serialize};
pub use stats::{IndexStats, StatsOptions, MAX_STATS_QUERIES};
pub use tiles::{zone_label, TileMeta};

use crate::atomic::write_atomic;
use crate::error::{Result, RetrievalError};
use crate::hnsw::{Hnsw, HnswParams};
use crate::knn::{exact_knn_rows, KnnConfig, KnnResult, Metric};
use crate::rows::{check_finite, Descriptors};
use crate::rows::{squared_norms_rows, RowData};

/// With [`HnswPolicy::Auto`], indexes of at least this many rows get an HNSW graph, and
/// [`SearchMode::Auto`] searches them approximately.
pub const APPROX_MIN_ROWS: usize = 50_000;
/// The writers' lock file inside an index folder (empty; never removed).
pub const LOCK_FILE: &str = "writer.lock";
/// How often an open is retried when writers keep committing while it reads.
const OPEN_ATTEMPTS: usize = 64;
/// The widest descriptor an index may hold (the paper's is 512 wide; a schema claiming
/// more is corrupt, and beyond it row buffers' sizes could wrap).
pub const MAX_DIM: usize = 1 << 16;

/// Whether a build or an append keeps an HNSW graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HnswPolicy {
    /// Build one once the index has [`APPROX_MIN_ROWS`] rows.
    #[default]
    Auto,
    Always,
    Never,
}

/// How a search runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SearchMode {
    /// HNSW when the index has a graph and at least [`APPROX_MIN_ROWS`] rows, else exact.
    #[default]
    Auto,
    /// Blocked matrix products over every row.
    Exact,
    /// The HNSW graph (an error when the index has none).
    Approx,
}

/// Which search answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SearchKind {
    Exact,
    Hnsw,
}

impl SearchKind {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Exact => "exact",
            Self::Hnsw => "hnsw",
        }
    }
}

/// What a new index is.
#[derive(Debug, Clone, PartialEq)]
pub struct IndexSpec {
    pub dim: usize,
    pub dtype: Dtype,
    pub model: ModelStamp,
    pub map_types: Vec<String>,
    pub hnsw: HnswPolicy,
    pub hnsw_params: HnswParams,
}

/// An opened (verified) index, held in memory.
pub struct Index {
    dir: PathBuf,
    schema: Schema,
    values: Values,
    /// `[rows]` squared norms of the stored values.
    norms: Vec<f32>,
    tiles: Vec<TileMeta>,
    ids: HashMap<String, usize>,
    hnsw: Option<Hnsw>,
    policy: HnswPolicy,
    hnsw_params: HnswParams,
}

impl std::fmt::Debug for Index {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Index")
            .field("dir", &self.dir)
            .field("rows", &self.schema.rows)
            .field("dim", &self.schema.dim)
            .field("dtype", &self.schema.dtype)
            .field("hnsw", &self.hnsw.is_some())
            .finish()
    }
}

fn corrupt(path: &Path, reason: impl Into<String>) -> RetrievalError {
    RetrievalError::IndexCorrupt { path: path.to_path_buf(), reason: reason.into() }
}

/// Progress callback: `(done, total)` rows.
pub type Progress<'a> = &'a (dyn Fn(usize, usize) + Sync);

/// The bytes of `dir/schema.json`; `None` when the folder has none.
fn read_schema_bytes(dir: &Path) -> Result<Option<Vec<u8>>> {
    let path = dir.join(SCHEMA_FILE);
    match std::fs::read(&path) {
        Ok(bytes) => Ok(Some(bytes)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(RetrievalError::Io { path, source: e }),
    }
}

impl Index {
    /// Creates an index in `dir` (created if missing; refused if it already holds an
    /// index) from `rows` (`[n, dim]` f32, L2-normalised descriptors) and one tile per row.
    pub fn create(
        dir: &Path,
        spec: IndexSpec,
        rows: &[f32],
        tiles: Vec<TileMeta>,
        progress: Progress<'_>,
    ) -> Result<Self> {
        if dir.join(SCHEMA_FILE).exists() {
            return Err(RetrievalError::IndexExists { path: dir.to_path_buf() });
        }
        if spec.dim == 0 {
            return Err(RetrievalError::ZeroDimension);
        }
        std::fs::create_dir_all(dir).map_err(|e| RetrievalError::Io { path: dir.to_path_buf(), source: e })?;
        let empty = FileEntry { name: String::new(), bytes: 0, sha256: String::new() };
        let schema = Schema {
            format: INDEX_FORMAT.to_string(),
            version: INDEX_VERSION,
            dim: spec.dim,
            metric: Metric::L2,
            dtype: spec.dtype,
            rows: 0,
            generation: 0,
            model: spec.model,
            map_types: spec.map_types,
            files: IndexFiles { descriptors: empty.clone(), tiles: empty, hnsw: None },
            generator: generator(),
        };
        let mut index = Self {
            dir: dir.to_path_buf(),
            schema,
            values: Values::from_f32(&[], spec.dim, spec.dtype),
            norms: Vec::new(),
            tiles: Vec::new(),
            ids: HashMap::new(),
            hnsw: None,
            policy: spec.hnsw,
            hnsw_params: spec.hnsw_params,
        };
        index.append(rows, tiles, progress)?;
        Ok(index)
    }

    /// Opens and verifies the index in `dir`.
    ///
    /// Readers take no lock: a writer that commits while this reads may remove the
    /// generation it is reading, and then the open is retried on the new one (a file that
    /// is missing or damaged while `schema.json` stays the same is an error at once).
    pub fn open(dir: &Path) -> Result<Self> {
        let mut attempts = 0;
        loop {
            let schema = read_schema_bytes(dir)?;
            match Self::open_once(dir, schema.as_deref()) {
                Err(e @ RetrievalError::IndexCorrupt { .. }) => {
                    attempts += 1;
                    if attempts >= OPEN_ATTEMPTS || read_schema_bytes(dir).ok().flatten() == schema {
                        return Err(e);
                    }
                }
                other => return other,
            }
        }
    }

    /// Opens the generation that `schema` (the bytes of `schema.json`, `None` when there is
    /// none) describes.
    fn open_once(dir: &Path, schema: Option<&[u8]>) -> Result<Self> {
        let schema_path = dir.join(SCHEMA_FILE);
        let Some(bytes) = schema else {
            return Err(RetrievalError::IndexCorrupt {
                path: dir.to_path_buf(),
                reason: format!("no {SCHEMA_FILE}: not a magvlaq index (build one with `magvlaq index build`)"),
            });
        };
        let text = std::str::from_utf8(bytes).map_err(|e| corrupt(&schema_path, format!("not UTF-8: {e}")))?;
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| corrupt(&schema_path, format!("not valid JSON: {e}")))?;
        let format = value.get("format").and_then(|v| v.as_str()).unwrap_or_default();
        if format != INDEX_FORMAT {
            return Err(RetrievalError::IndexMismatch {
                path: schema_path,
                reason: format!("format {format:?}, expected {INDEX_FORMAT:?}"),
            });
        }
        let version = value.get("version").and_then(|v| v.as_u64()).unwrap_or_default();
        if version != u64::from(INDEX_VERSION) {
            return Err(RetrievalError::IndexMismatch {
                path: schema_path,
                reason: format!("layout version {version}; this build reads version {INDEX_VERSION}"),
            });
        }
        let schema: Schema =
            serde_json::from_value(value).map_err(|e| corrupt(&schema_path, format!("bad schema: {e}")))?;
        if schema.dim == 0 {
            return Err(corrupt(&schema_path, "dim is 0"));
        }
        if schema.dim > MAX_DIM {
            return Err(corrupt(
                &schema_path,
                format!("dim {} exceeds the widest descriptor an index holds ({MAX_DIM})", schema.dim),
            ));
        }
        if schema.metric != Metric::L2 {
            return Err(RetrievalError::IndexMismatch {
                path: schema_path,
                reason: format!("metric {:?}; indexes are searched by squared L2", schema.metric),
            });
        }
        let values = files::read_values(dir, &schema.files.descriptors, schema.dtype, schema.rows, schema.dim)?;
        let tiles = files::read_tiles(dir, &schema.files.tiles, schema.rows)?;
        let desc_path = dir.join(&schema.files.descriptors.name);
        let norms = norms_of(&values, schema.dim).map_err(|e| corrupt(&desc_path, e.to_string()))?;
        let mut ids = HashMap::with_capacity(tiles.len());
        for (row, t) in tiles.iter().enumerate() {
            if let Some(first) = ids.insert(t.id.clone(), row) {
                return Err(corrupt(
                    &dir.join(&schema.files.tiles.name),
                    format!("tile id {:?} on rows {first} and {row}", t.id),
                ));
            }
        }
        let (hnsw, policy, hnsw_params) = match &schema.files.hnsw {
            Some(entry) => {
                let bytes = files::read_entry(dir, &entry.file)?;
                let path = dir.join(&entry.file.name);
                let graph = Hnsw::from_bytes(&bytes, schema.dim, &entry.params)
                    .map_err(|e| corrupt(&path, format!("unreadable HNSW graph: {e}")))?;
                if graph.len() != schema.rows {
                    return Err(corrupt(&path, format!("graph of {} rows, index of {}", graph.len(), schema.rows)));
                }
                (Some(graph), HnswPolicy::Always, entry.params.clone())
            }
            None => (None, HnswPolicy::Auto, HnswParams::default()),
        };
        Ok(Self { dir: dir.to_path_buf(), schema, values, norms, tiles, ids, hnsw, policy, hnsw_params })
    }

    /// Chooses whether later appends keep (or start) a graph.
    pub fn set_hnsw_policy(&mut self, policy: HnswPolicy, params: Option<HnswParams>) {
        self.policy = policy;
        if let Some(p) = params {
            self.hnsw_params = p;
        }
    }

    /// Appends rows (`[n, dim]` f32) and their tiles as a new generation, atomically.
    /// Duplicate tile ids, non-finite values and bad metadata are refused before anything
    /// is written. `n = 0` with a new graph policy (re)builds or drops the graph.
    pub fn append(&mut self, rows: &[f32], tiles: Vec<TileMeta>, progress: Progress<'_>) -> Result<()> {
        let had_graph = self.hnsw.is_some();
        let result = self.append_inner(rows, tiles, progress);
        if result.is_err() && had_graph && self.hnsw.is_none() {
            // The graph was taken to be extended; the committed generation still has it.
            if let Some(entry) = &self.schema.files.hnsw {
                let bytes = files::read_entry(&self.dir, &entry.file)?;
                self.hnsw = Some(Hnsw::from_bytes(&bytes, self.schema.dim, &entry.params)?);
            }
        }
        result
    }

    fn append_inner(&mut self, rows: &[f32], tiles: Vec<TileMeta>, progress: Progress<'_>) -> Result<()> {
        let dim = self.schema.dim;
        let d = Descriptors::new(rows, dim)?;
        if d.rows() != tiles.len() {
            return Err(RetrievalError::CountMismatch { what: "tiles", expected: d.rows(), found: tiles.len() });
        }
        check_finite("index descriptors", rows, dim)?;
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (i, t) in tiles.iter().enumerate() {
            if let Some(reason) = t.problem() {
                return Err(RetrievalError::BadConfig { reason: format!("tile row {i}: {reason}") });
            }
            if let Some(&row) = self.ids.get(&t.id) {
                return Err(RetrievalError::DuplicateTile { id: t.id.clone(), row });
            }
            if let Some(&row) = seen.get(t.id.as_str()) {
                return Err(RetrievalError::DuplicateTile { id: t.id.clone(), row: self.schema.rows + row });
            }
            seen.insert(&t.id, i);
            if t.map_types != self.schema.map_types {
                return Err(RetrievalError::BadConfig {
                    reason: format!(
                        "tile {:?} fuses map types {:?}, the index {:?}",
                        t.id, t.map_types, self.schema.map_types
                    ),
                });
            }
        }
        // The rows join the in-memory index first (the writers stream from it, with no
        // second copy) and leave it again if the new generation cannot be committed.
        let old_rows = self.schema.rows;
        let old_values = self.values.len();
        let new_part = Values::from_f32(rows, self.schema.dim, self.schema.dtype);
        let new_norms = norms_of(&new_part, dim)?;
        self.values.extend_values(&new_part);
        self.tiles.extend(tiles);
        if let Err(e) = self.commit_generation(&new_part, progress) {
            self.values.truncate(old_values);
            self.tiles.truncate(old_rows);
            return Err(e);
        }
        self.norms.extend(new_norms);
        for (i, t) in self.tiles[old_rows..].iter().enumerate() {
            self.ids.insert(t.id.clone(), old_rows + i);
        }
        let total = self.schema.rows;
        progress(total, total);
        Ok(())
    }

    /// Writes the next generation from `self.values` / `self.tiles` (which already hold
    /// `new_part`), commits it by replacing `schema.json`, and removes the previous one.
    fn commit_generation(&mut self, new_part: &Values, progress: Progress<'_>) -> Result<()> {
        let _lock = self.lock_for_writing()?;
        let dim = self.schema.dim;
        let total = self.tiles.len();
        let want_graph = match self.policy {
            HnswPolicy::Always => true,
            HnswPolicy::Never => false,
            HnswPolicy::Auto => self.hnsw.is_some() || total >= APPROX_MIN_ROWS,
        };
        let graph = match (want_graph, self.hnsw.take()) {
            (false, _) => None,
            (true, Some(mut g)) if g.params() == &self.hnsw_params => {
                g.add(row_data(new_part), dim, progress)?;
                Some(g)
            }
            (true, _) => Some(Hnsw::build(row_data(&self.values), dim, &self.hnsw_params, progress)?),
        };
        let generation = self.schema.generation + 1;
        let ext = self.schema.dtype.extension();
        let desc =
            files::write_values(&self.dir, &files::generation_name("descriptors", generation, ext), &self.values)?;
        let tiles_entry =
            files::write_tiles(&self.dir, &files::generation_name("tiles", generation, "jsonl"), &self.tiles)?;
        let hnsw_entry = match &graph {
            Some(g) => Some(HnswEntry {
                file: files::write_entry(
                    &self.dir,
                    &files::generation_name("hnsw", generation, "usearch"),
                    &g.to_bytes()?,
                )?,
                params: g.params().clone(),
            }),
            None => None,
        };
        let mut schema = self.schema.clone();
        schema.rows = total;
        schema.generation = generation;
        schema.files = IndexFiles { descriptors: desc, tiles: tiles_entry, hnsw: hnsw_entry };
        schema.generator = generator();
        write_atomic(self.dir.join(SCHEMA_FILE), &serde_json::to_vec_pretty(&schema)?)?;
        // Committed: the previous generation's files are garbage now.
        let old = std::mem::replace(&mut self.schema, schema);
        if old.generation > 0 {
            let mut stale = vec![old.files.descriptors.name, old.files.tiles.name];
            stale.extend(old.files.hnsw.map(|h| h.file.name));
            for name in stale {
                if let Err(e) = std::fs::remove_file(self.dir.join(&name)) {
                    tracing::warn!("could not remove the stale index file {name}: {e}");
                }
            }
        }
        self.hnsw = graph;
        Ok(())
    }

    /// Takes the writer lock (waiting for another writer) and checks that the committed
    /// generation is still the one this handle holds.
    fn lock_for_writing(&self) -> Result<std::fs::File> {
        let path = self.dir.join(LOCK_FILE);
        let io = |e| RetrievalError::Io { path: path.clone(), source: e };
        let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(&path).map_err(io)?;
        file.lock().map_err(io)?;
        let on_disk = match read_schema_bytes(&self.dir)? {
            Some(bytes) => serde_json::from_slice::<serde_json::Value>(&bytes)
                .ok()
                .and_then(|v| v.get("generation").and_then(|g| g.as_u64()))
                .ok_or_else(|| corrupt(&self.dir.join(SCHEMA_FILE), "no generation"))?,
            None => 0,
        };
        if on_disk != self.schema.generation {
            return Err(RetrievalError::IndexChanged {
                path: self.dir.clone(),
                expected: self.schema.generation,
                found: on_disk,
            });
        }
        Ok(file)
    }

    /// Refuses descriptors from a model other than the index's.
    pub fn require_model(&self, hash: &str) -> Result<()> {
        if hash == self.schema.model.hash {
            Ok(())
        } else {
            Err(RetrievalError::ModelMismatch {
                path: self.dir.clone(),
                expected: self.schema.model.hash.clone(),
                found: hash.to_string(),
            })
        }
    }

    /// The k nearest tiles of each query (`[q, dim]`, L2-normalised) by squared L2,
    /// and which search answered.
    pub fn search(&self, queries: Descriptors<'_>, k: usize, mode: SearchMode) -> Result<(KnnResult, SearchKind)> {
        self.search_with(queries, k, mode, None)
    }

    /// As [`search`](Self::search) with an HNSW search breadth.
    pub fn search_with(
        &self,
        queries: Descriptors<'_>,
        k: usize,
        mode: SearchMode,
        ef: Option<usize>,
    ) -> Result<(KnnResult, SearchKind)> {
        if queries.dim() != self.schema.dim {
            return Err(RetrievalError::DimMismatch {
                what: "queries",
                expected: self.schema.dim,
                found: queries.dim(),
            });
        }
        let approx = match mode {
            SearchMode::Exact => false,
            SearchMode::Approx => true,
            SearchMode::Auto => self.hnsw.is_some() && self.schema.rows >= APPROX_MIN_ROWS,
        };
        if approx {
            let g = self.hnsw.as_ref().ok_or_else(|| RetrievalError::BadConfig {
                reason: format!(
                    "index {} has no HNSW graph: search it exactly, or rebuild it with --hnsw always",
                    self.dir.display()
                ),
            })?;
            check_finite("queries", queries.data(), queries.dim())?;
            return Ok((g.search(queries, k, ef)?, SearchKind::Hnsw));
        }
        let r =
            exact_knn_rows(row_data(&self.values), self.schema.dim, &self.norms, queries, k, &KnnConfig::default())?;
        Ok((r, SearchKind::Exact))
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn len(&self) -> usize {
        self.schema.rows
    }
    pub fn is_empty(&self) -> bool {
        self.schema.rows == 0
    }
    pub fn dim(&self) -> usize {
        self.schema.dim
    }
    pub fn tiles(&self) -> &[TileMeta] {
        &self.tiles
    }
    pub fn values(&self) -> &Values {
        &self.values
    }
    pub fn has_hnsw(&self) -> bool {
        self.hnsw.is_some()
    }
    /// The row of a tile id.
    pub fn row_of(&self, id: &str) -> Option<usize> {
        self.ids.get(id).copied()
    }
}

/// The stored values as the search kernels take them.
pub fn row_data(values: &Values) -> RowData<'_> {
    match values {
        Values::F32(v) => RowData::F32(v),
        Values::F16(v) => RowData::F16(v),
        Values::I8 { q, scales, .. } => RowData::I8 { q, scales },
    }
}

fn norms_of(values: &Values, dim: usize) -> Result<Vec<f32>> {
    squared_norms_rows(row_data(values), dim)
}

fn generator() -> String {
    format!("magvlaq-retrieval {}", env!("CARGO_PKG_VERSION"))
}
