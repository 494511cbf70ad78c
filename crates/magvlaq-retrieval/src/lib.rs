//! magvlaq-retrieval: descriptor stores, exact k-NN, Recall@K and result reports.
//!
//! - [`store`]: [`DescriptorStore`], rows of f32 descriptors (`[N, D]`) with tile ids,
//!   UTM positions and optional zones.
//! - [`knn`]: exact k-NN (squared L2 or inner product) by blocked `gemm` products and
//!   bounded per-query candidate buffers; memory `O(block * queries)`, not `O(N * queries)`.
//! - [`brute`]: the plain-loop reference search.
//! - [`recall`] and [`positives`]: cumulative Recall@K and R@1% against radius ground
//!   truth (25 m by default) from `magvlaq-geo`.
//! - [`report`], [`markdown`], [`atomic`]: JSON and Markdown results, written atomically.
//!
//! No model dependency: descriptors come in as plain `f32` rows.
//!
//! ```
//! use magvlaq_retrieval::*;
//!
//! // Three aerial tiles 20 m apart, 2-d descriptors.
//! let ids = vec!["a".to_string(), "b".to_string(), "c".to_string()];
//! let utm = vec![[500_000.0, 4_000_000.0], [500_020.0, 4_000_000.0], [500_040.0, 4_000_000.0]];
//! let store = DescriptorStore::new(2, vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8], ids, utm)?;
//! // One ground query near tile "c", both in position and in descriptor space.
//! let query = [0.5, 0.9];
//! let hits = store.search(Descriptors::new(&query, 2)?, 2, &KnnConfig::default())?;
//! assert_eq!(store.ids_of(&hits), vec![vec!["c", "b"]]);
//! let report = recall_from_positions(
//!     &hits.indices,
//!     &[[500_041.0, 4_000_000.0]],
//!     None,
//!     &store,
//!     DEFAULT_TEST_RADIUS_M,
//!     &RecallOptions::default(),
//! )?;
//! assert_eq!(report.recall_at.get("1"), Some(100.0));
//! println!("{}", markdown_table(&[NamedReport::new("demo", report)]));
//! # Ok::<(), RetrievalError>(())
//! ```

pub mod atomic;
pub mod brute;
pub mod collapse;
pub mod error;
pub mod hnsw;
pub mod hubness;
pub mod index;
pub mod knn;
pub mod markdown;
pub mod npy;
pub mod positives;
pub mod quant;
pub mod recall;
pub mod report;
pub mod rows;
pub mod store;
#[cfg(test)]
mod testutil;
mod topk;

pub use atomic::write_atomic;
pub use brute::brute_force_knn;
pub use collapse::{collapse_report, CollapseReport};
pub use error::{Result, RetrievalError};
pub use hnsw::{recall_against, Hnsw, HnswParams};
pub use hubness::{csls_penalty, search_penalised};
pub use index::{Index, IndexSpec, SearchMode};
pub use knn::{exact_knn, KnnConfig, KnnResult, Metric, ParallelStrategy, DEFAULT_BLOCK_ROWS, DEFAULT_QUERY_CHUNK};
pub use knn::{exact_knn_rows, DEFAULT_STREAM_MAX_QUERIES};
pub use markdown::{markdown_table, parse_markdown_table, MarkdownRow};
pub use positives::{
    positives_in_store, positives_within_radius, positives_within_radius_zoned, DEFAULT_TEST_RADIUS_M,
};
pub use recall::{
    compute_recall, recall_from_positions, NoPositivePolicy, RecallAt, RecallOptions, RecallReport, DEFAULT_KS,
};
pub use report::{
    report_to_json, reports_from_json, reports_to_json, write_json_report, write_markdown_report, NamedReport,
};
pub use rows::{l2_normalise_rows, squared_norms_rows, Descriptors, RowData};
pub use store::DescriptorStore;
