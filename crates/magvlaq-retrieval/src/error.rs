//! The crate's error type.

use std::path::PathBuf;

use magvlaq_geo::GeoError;
use thiserror::Error;

/// Everything that can go wrong in descriptor stores, search, metrics and reports.
#[derive(Debug, Error)]
pub enum RetrievalError {
    /// A descriptor dimension of zero.
    #[error("descriptor dimension must be positive, got 0")]
    ZeroDimension,
    /// A flat row-major buffer whose length is not `rows * dim`.
    #[error("{what}: buffer of {len} floats is not a whole number of rows of dimension {dim}")]
    RaggedBuffer { what: &'static str, len: usize, dim: usize },
    /// Two per-row collections that must have one entry per row disagree.
    #[error("{what}: expected {expected} entries (one per row), found {found}")]
    CountMismatch { what: &'static str, expected: usize, found: usize },
    /// A NaN or infinite value.
    #[error("{what}: row {row}, column {col} is not finite ({value})")]
    NotFinite { what: &'static str, row: usize, col: usize, value: f64 },
    /// A row so large that its squared norm overflows f32.
    #[error("{what}: row {row} has a squared norm that overflows f32")]
    NormOverflow { what: &'static str, row: usize },
    /// Queries and database of different descriptor dimensions.
    #[error("dimension mismatch: database has {expected}, {what} has {found}")]
    DimMismatch { what: &'static str, expected: usize, found: usize },
    /// A neighbour count of zero.
    #[error("k must be at least 1")]
    ZeroK,
    /// A search configuration that cannot work (block of zero rows, zero threads ...).
    #[error("bad search configuration: {reason}")]
    BadConfig { reason: String },
    /// A row appended with a zone to a store without zones, or the reverse.
    #[error("zone mismatch: the store {store} zones but the row {row}")]
    ZoneMismatch { store: &'static str, row: &'static str },
    /// A predicted or positive row index outside the database.
    #[error("{what}: query {query} refers to database row {index}, but the database has {database} rows")]
    IndexOutOfRange { what: &'static str, query: usize, index: usize, database: usize },
    /// A Recall@K list that is empty or contains K = 0.
    #[error("bad K list: {reason}")]
    BadKList { reason: String },
    /// No query is left to average over (no queries, or all excluded).
    #[error("no query to evaluate ({queries} queries, {excluded} excluded for lacking a positive)")]
    NothingToEvaluate { queries: usize, excluded: usize },
    /// A radius that is not positive and finite.
    #[error("radius must be positive and finite, got {radius}")]
    BadRadius { radius: f64 },
    /// The HNSW library failed (`op`: create, reserve, add, search, save).
    #[error("HNSW {op}: {reason}")]
    Hnsw { op: &'static str, reason: String },
    /// A serialised HNSW graph that is truncated, garbage or not the expected graph.
    #[error("bad HNSW graph bytes: {reason}")]
    HnswBytes { reason: String },
    /// An error from the geographic layer (radius ground truth).
    #[error(transparent)]
    Geo(#[from] GeoError),
    /// A Markdown results table that cannot be parsed.
    #[error("markdown table, line {line}: {reason}")]
    Markdown { line: usize, reason: String },
    /// JSON (de)serialisation.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    /// File system errors, with the path involved.
    #[error("{path}: not a 2-D little-endian float32 .npy file: {reason}")]
    Npy { path: PathBuf, reason: String },
    /// An index file that is missing, truncated, damaged (checksum) or inconsistent.
    #[error("index {path}: {reason}")]
    IndexCorrupt { path: PathBuf, reason: String },
    /// An index written by another format version, dimension or metric than expected.
    #[error("index {path}: {reason}")]
    IndexMismatch { path: PathBuf, reason: String },
    /// A new index aimed at a folder that already holds one.
    #[error("index {path} already exists (append to it, or choose another folder)")]
    IndexExists { path: PathBuf },
    /// Another writer committed a generation after this handle opened the index: its
    /// rows would be lost if this one committed on top.
    #[error(
        "index {path} changed while this job was writing (generation {found} on disk, {expected} when opened): \
         another writer appended; reopen the index and run again"
    )]
    IndexChanged { path: PathBuf, expected: u64, found: u64 },
    /// Descriptors from another model than the index's.
    #[error(
        "index {path} was built with model {expected}, the checkpoint is model {found}: \
         rebuild the index with this checkpoint (magvlaq index build) or use the index's checkpoint"
    )]
    ModelMismatch { path: PathBuf, expected: String, found: String },
    /// A tile id already in the index, or twice in one batch.
    #[error("tile {id:?} is already in the index (row {row})")]
    DuplicateTile { id: String, row: usize },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Result alias of the crate.
pub type Result<T, E = RetrievalError> = std::result::Result<T, E>;
