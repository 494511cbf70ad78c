//! The crate's error type.

use std::path::PathBuf;

/// Errors of index building, loading a localiser and localising a split.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Model(#[from] magvlaq_model::ModelError),
    #[error(transparent)]
    Data(#[from] magvlaq_data::DataError),
    #[error(transparent)]
    Retrieval(#[from] magvlaq_retrieval::RetrievalError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {reason}")]
    Format { path: PathBuf, reason: String },
    /// A request or an input that cannot be served as given.
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
    pub fn format(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self::Format { path: path.into(), reason: reason.to_string() }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
