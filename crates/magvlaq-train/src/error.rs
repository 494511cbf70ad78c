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
    /// A file that cannot be read or holds the wrong thing (`magvlaq_io::FileError`).
    #[error(transparent)]
    File(#[from] magvlaq_io::FileError),
    #[error("config: {0}")]
    Config(String),
    #[error("{0}")]
    Invalid(String),
    #[error("cannot resume {run}: {reason}")]
    Resume { run: PathBuf, reason: String },
}

pub type Result<T> = std::result::Result<T, TrainError>;
