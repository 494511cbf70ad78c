//! The crate's error type.

/// Errors of index building, loading a localiser and localising a split.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Model(#[from] magvlaq_model::ModelError),
    #[error(transparent)]
    Data(#[from] magvlaq_data::DataError),
    #[error(transparent)]
    Retrieval(#[from] magvlaq_retrieval::RetrievalError),
    /// A file that cannot be read or holds the wrong thing (`magvlaq_io::FileError`).
    #[error(transparent)]
    File(#[from] magvlaq_io::FileError),
    /// A request or an input that cannot be served as given.
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;
