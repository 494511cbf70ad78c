//! Every file of an on-disk index: one file of a small index replaced by the input, then
//! `Index::open`, exact and HNSW search and the statistics probe.

use std::path::PathBuf;

use magvlaq_geo::{Hemisphere, UtmZone};
use magvlaq_retrieval::hnsw::HnswParams;
use magvlaq_retrieval::index::{sha256_hex, Dtype, HnswPolicy, Index, IndexSpec, ModelStamp, StatsOptions, TileMeta};
use magvlaq_retrieval::{l2_normalise_rows, Descriptors, SearchMode};

use super::{select, setup, with_selector};
use crate::{FuzzError, Outcome, Target};

/// Descriptor width and rows of the fuzzed index.
const DIM: usize = 4;
const ROWS: usize = 12;
/// Probe queries of the statistics call.
const STATS_QUERIES: usize = 4;

pub struct IndexFiles {
    dir: tempfile::TempDir,
    files: Vec<(PathBuf, Vec<u8>)>,
    /// Which of `files` is `schema.json`.
    schema: usize,
    query: Vec<f32>,
}

impl IndexFiles {
    pub fn new() -> Result<Self, FuzzError> {
        let err = setup("index");
        let dir = super::scratch_dir().map_err(|e| err(e.to_string()))?;
        let mut rows: Vec<f32> = (0..ROWS * DIM).map(|i| ((i * 7919) % 23) as f32 - 11.0).collect();
        l2_normalise_rows(&mut rows, DIM);
        let tiles = (0..ROWS)
            .map(|i| TileMeta {
                id: format!("seq/tile_{i:03}"),
                east: 690_000.0 + 20.0 * i as f64,
                north: 5_335_000.0,
                zone: UtmZone { number: 32, hemisphere: Hemisphere::North },
                lat: 48.1,
                lon: 11.5,
                map_types: vec!["satellite".into()],
                sources: vec![format!("satellite/tile_{i:03}.png")],
            })
            .collect();
        let spec = IndexSpec {
            dim: DIM,
            dtype: Dtype::F32,
            model: ModelStamp { hash: "fuzz".into(), config_hash: "fuzz".into(), source: "fuzz".into() },
            map_types: vec!["satellite".into()],
            hnsw: HnswPolicy::Always,
            hnsw_params: HnswParams::default(),
        };
        Index::create(dir.path(), spec, &rows, tiles, &|_, _| {}).map_err(|e| err(e.to_string()))?;
        let mut files = Vec::new();
        let entries = std::fs::read_dir(dir.path()).map_err(|e| err(e.to_string()))?;
        for e in entries.flatten() {
            let p = e.path();
            if p.is_file() && !p.file_name().is_some_and(|n| n.to_string_lossy().ends_with(".lock")) {
                let b = std::fs::read(&p).map_err(|e| err(format!("{}: {e}", p.display())))?;
                files.push((p, b));
            }
        }
        files.sort();
        let schema = files
            .iter()
            .position(|(p, _)| p.file_name().is_some_and(|n| n == "schema.json"))
            .ok_or_else(|| err("the index has no schema.json".into()))?;
        let query = rows[..DIM].to_vec();
        Ok(Self { dir, files, schema, query })
    }
}

impl Target for IndexFiles {
    fn name(&self) -> &'static str {
        "index"
    }

    /// Every file as it is, once plain and once with the checksum refreshed.
    fn seeds(&self) -> Vec<Vec<u8>> {
        let n = self.files.len();
        self.files.iter().enumerate().flat_map(|(i, (_, b))| [with_selector(i, b), with_selector(n + i, b)]).collect()
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        // Selector: which file; with the top bit set, `schema.json` is rewritten with the
        // new file's size and sha256, as someone who edits a file and fixes its checksum
        // would (otherwise nearly every change stops at the checksum).
        let (sel, rest) = select(input, 2 * self.files.len());
        let (fix_checksum, sel) = (sel >= self.files.len(), sel % self.files.len());
        let (path, original) = &self.files[sel];
        std::fs::write(path, rest).map_err(|e| format!("writing {}: {e}", path.display()))?;
        if fix_checksum {
            self.refresh_checksum(path, rest)?;
        }
        let opened = Index::open(self.dir.path());
        let outcome = match opened {
            Ok(index) => {
                if let Ok(q) = Descriptors::new(&self.query, DIM) {
                    for mode in [SearchMode::Exact, SearchMode::Approx] {
                        let _ = index.search(q, 5, mode);
                    }
                }
                let _ = index.stats(&StatsOptions { queries: STATS_QUERIES, ..StatsOptions::default() });
                Outcome::Accepted
            }
            Err(_) => Outcome::Refused,
        };
        std::fs::write(path, original).map_err(|e| format!("restoring {}: {e}", path.display()))?;
        if fix_checksum {
            let (schema, bytes) = &self.files[self.schema];
            std::fs::write(schema, bytes).map_err(|e| format!("restoring {}: {e}", schema.display()))?;
        }
        Ok(outcome)
    }
}

impl IndexFiles {
    /// Points `schema.json`'s entry for `path` at `bytes` (size and sha256).
    fn refresh_checksum(&self, path: &std::path::Path, bytes: &[u8]) -> Result<(), String> {
        let (schema_path, schema_bytes) = &self.files[self.schema];
        if path == schema_path.as_path() {
            return Ok(());
        }
        let Ok(mut schema) = serde_json::from_slice::<serde_json::Value>(schema_bytes) else { return Ok(()) };
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if let Some(files) = schema.get_mut("files").and_then(|f| f.as_object_mut()) {
            for entry in files.values_mut() {
                if entry.get("name").and_then(|n| n.as_str()) == Some(name.as_str()) {
                    entry["bytes"] = bytes.len().into();
                    entry["sha256"] = sha256_hex(bytes).into();
                }
            }
        }
        let text = serde_json::to_vec(&schema).map_err(|e| e.to_string())?;
        std::fs::write(schema_path, text).map_err(|e| format!("writing {}: {e}", schema_path.display()))
    }
}
