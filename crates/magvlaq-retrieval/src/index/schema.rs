//! `schema.json`: what an index holds and how to check it. It is the index's commit
//! point: written last (atomically) by every build or append, it names the files of the
//! current generation with their sizes and sha256.

use serde::{Deserialize, Serialize};

use crate::hnsw::HnswParams;
use crate::knn::Metric;

/// The `format` field of every magvlaq index.
pub const INDEX_FORMAT: &str = "magvlaq-index";
/// The layout version this build reads and writes.
pub const INDEX_VERSION: u32 = 1;
/// The schema file inside an index folder.
pub const SCHEMA_FILE: &str = "schema.json";

/// How descriptor values are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    /// Little-endian float32.
    #[default]
    F32,
    /// Little-endian IEEE half precision; searched after conversion to f32 block by block.
    F16,
    /// Signed bytes with one little-endian f32 scale per row ([`crate::quant`]): the file
    /// holds every row's `dim` bytes, then the `rows` scales. Searched after conversion.
    I8,
}

impl Dtype {
    /// Bytes per value.
    pub fn bytes(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 => 2,
            Self::I8 => 1,
        }
    }

    /// Bytes of the descriptor file of `rows` rows of `dim` values (None on overflow).
    pub fn file_bytes(self, rows: usize, dim: usize) -> Option<u64> {
        let values = (rows as u64).checked_mul(dim as u64)?.checked_mul(self.bytes() as u64)?;
        match self {
            Self::I8 => values.checked_add((rows as u64).checked_mul(4)?),
            _ => Some(values),
        }
    }

    /// File extension of the descriptor file.
    pub fn extension(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::I8 => "i8",
        }
    }
}

/// The model whose aerial branch made the descriptors.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelStamp {
    /// Identity of the weights (the checkpoint's weights sha256); a checkpoint with
    /// another hash makes descriptors in another space.
    pub hash: String,
    /// Hash of the model config the weights belong to.
    pub config_hash: String,
    /// Where the checkpoint was read from (informative only).
    pub source: String,
}

/// One file of the current generation.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Name inside the index folder.
    pub name: String,
    pub bytes: u64,
    /// Lower-case hex sha256 of the whole file.
    pub sha256: String,
}

/// The approximate-search graph of the current generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HnswEntry {
    #[serde(flatten)]
    pub file: FileEntry,
    pub params: HnswParams,
}

/// The files of one generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexFiles {
    /// `[rows, dim]` descriptor values, row-major, no header.
    pub descriptors: FileEntry,
    /// One JSON [`TileMeta`](super::TileMeta) per line, row order.
    pub tiles: FileEntry,
    /// The HNSW graph over the rows, when built.
    pub hnsw: Option<HnswEntry>,
}

/// The content of `schema.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Schema {
    pub format: String,
    pub version: u32,
    pub dim: usize,
    /// Squared L2 on L2-normalised descriptors (the evaluation protocol's metric).
    pub metric: Metric,
    pub dtype: Dtype,
    pub rows: usize,
    /// Incremented by every write; names the files (`descriptors-000003.f32` ...).
    pub generation: u64,
    pub model: ModelStamp,
    /// Map types the model fused per tile (e.g. `["satellite"]`).
    pub map_types: Vec<String>,
    pub files: IndexFiles,
    /// The program that wrote this generation.
    pub generator: String,
}
