//! The training crate's errors.

use std::path::PathBuf;

/// Everything training and evaluation can fail with.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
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
    #[error("config: {0}")]
    Config(String),
    #[error("{0}")]
    Invalid(String),
    #[error("cannot resume {run}: {reason}")]
    Resume { run: PathBuf, reason: String },
}

impl TrainError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
    pub fn format(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self::Format { path: path.into(), reason: reason.to_string() }
    }
}

pub type Result<T> = std::result::Result<T, TrainError>;
